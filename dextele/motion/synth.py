"""Procedural human upper-body + hand motion: the bundled training corpus of DexTele.

A kinematic model with anthropometric segment lengths (fractions of body height after Winter,
*Biomechanics and Motor Control of Human Movement*, and of hand length after Buchholz et al. 1992) is driven
by smooth randomised joint trajectories within human ranges of motion. A clip is a sequence of gesture
primitives — rest, reaching, waving, pointing, pinching, power grasps, two-handed and sign-like gestures and
uniformly random postures within the ranges of motion —
each a few keyframes joined by minimum-jerk interpolation, plus slow random drift and, for waves, an
oscillation. Optional camera-like noise (white noise on every point, detection dropouts of the hands).

Joint vector of one side (27 values, [rad]); the same values on both sides give mirror-image postures:

==  =================================================================================================
0   arm elevation (0 = hanging down, pi/2 = horizontal)
1   plane of elevation (0 = forward, +pi/2 = sideways away from the body, < 0 across the body)
2   humeral internal rotation
3   elbow flexion (0 = straight)
4   forearm pronation (0 = thumb up with the elbow bent, + = palm down)
5   wrist flexion (+ = towards the palm)      6  wrist deviation (+ = towards the thumb)
7   thumb CMC azimuth in the palm plane        8  thumb CMC palmar elevation (opposition)
9   thumb MCP flexion                          10 thumb IP flexion
11+4i..14+4i  finger i (index, middle, ring, pinky): MCP flexion, MCP abduction, PIP flexion, DIP flexion
==  =================================================================================================
"""

from __future__ import annotations

import numpy as np

from dextele.geometry import axis_angle_to_matrix, matrix_to_quat, rot_x, rot_y, rot_z
from dextele.motion.format import Motion
from dextele.motion.skeleton import arm_quats

N_JOINTS = 27
_D = np.deg2rad
#: human ranges of motion [rad] per joint of the side vector (lower, upper)
ROM = np.array([
    [_D(0), _D(160)], [_D(-40), _D(120)], [_D(-50), _D(75)], [_D(3), _D(145)],
    [_D(-80), _D(90)], [_D(-60), _D(70)], [_D(-30), _D(20)],
    [0.25, 1.25], [0.0, 1.15], [0.0, 1.0], [-0.2, 1.4],
    *([[-0.35, 1.6], [-0.25, 0.35], [0.0, 1.9], [-0.1, 1.4]] * 4),
])
#: segment lengths as fractions of body height (Winter): upper arm, forearm, hand, shoulder breadth
BODY_RATIOS = {"upper_arm": 0.186, "forearm": 0.146, "hand": 0.108, "shoulders": 0.259}
#: finger bones as fractions of hand length (Buchholz et al. 1992): metacarpal/proximal, middle, distal
_PHALANX = {"thumb": (0.251, 0.196, 0.158), "index": (0.265, 0.143, 0.097),
            "middle": (0.277, 0.170, 0.108), "ring": (0.259, 0.165, 0.107), "pinky": (0.206, 0.117, 0.093)}
#: MCP joints (and the thumb's CMC) in the hand frame, fractions of hand length (x along, y towards index)
_KNUCKLE = {"thumb": (0.10, 0.09, 0.03), "index": (0.42, 0.11, 0.0), "middle": (0.44, 0.0, 0.0),
            "ring": (0.41, -0.10, 0.0), "pinky": (0.37, -0.20, 0.0)}
_REST_ABDUCTION = {"index": 0.08, "middle": 0.0, "ring": -0.08, "pinky": -0.18}
_SPREAD_GAIN = {"index": 1.0, "middle": 0.0, "ring": -1.0, "pinky": -1.5}
PRIMITIVES = ("rest", "reach", "wave", "point", "pinch", "power_grasp", "two_handed", "sign", "random")


# ---------------------------------------------------------------------------------------------------
# The body model
# ---------------------------------------------------------------------------------------------------
class Body:
    """Segment lengths [m] of one person.

    Args:
        height: Body height [m].
        rng: Varies each segment by a few per cent around the anthropometric ratio when given.
    """

    def __init__(self, height: float = 1.75, rng: np.random.Generator | None = None):
        jitter = (lambda: 1 + 0.03 * rng.standard_normal()) if rng is not None else (lambda: 1.0)
        self.height = float(height)
        self.upper_arm = BODY_RATIOS["upper_arm"] * height * jitter()
        self.forearm = BODY_RATIOS["forearm"] * height * jitter()
        self.hand = BODY_RATIOS["hand"] * height * jitter()
        self.shoulders = BODY_RATIOS["shoulders"] * height * jitter()

    def as_json(self) -> dict:
        """Lengths [m] as a JSON-ready dict."""
        return {k: round(getattr(self, k), 4) for k in ("height", "upper_arm", "forearm", "hand", "shoulders")}


def forward(body: Body, side: str, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points and frames of one side from joint angles.

    Args:
        body: Segment lengths.
        side: ``left`` or ``right``.
        theta: [T, 27] joint vectors (see the module docstring) [rad].

    Returns:
        arm_pos [T, 3, 3], arm_quat [T, 3, 4] and hand_pos [T, 21, 3] in the torso frame.
    """
    s = 1.0 if side == "left" else -1.0
    th = np.asarray(theta, dtype=float)
    T = th.shape[0]
    el, az, tw, elbow, pron, wflex, wdev = th[:, :7].T
    # Upper arm: swing the hanging arm to direction d, then twist about d.
    d = np.stack([np.cos(az) * np.sin(el), s * np.sin(az) * np.sin(el), -np.cos(el)], axis=-1)
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(down, d)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(n > 1e-9, axis / np.maximum(n, 1e-12), np.array([0.0, 1.0, 0.0]))
    R_rest = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])  # columns: down, right, back
    R_upper = axis_angle_to_matrix(axis, el) @ R_rest @ rot_x(s * tw)
    R_fore = R_upper @ rot_y(elbow)
    R_hand = R_fore @ rot_x(s * pron - np.pi / 2) @ rot_y(-s * wflex) @ rot_z(wdev)

    shoulder = np.tile([0.0, s * body.shoulders / 2, 0.0], (T, 1))
    elbow_p = shoulder + body.upper_arm * R_upper[:, :, 0]
    wrist = elbow_p + body.forearm * R_fore[:, :, 0]
    local = hand_points_local(body.hand, side, th[:, 7:])
    hand = wrist[:, None] + np.einsum("tij,tpj->tpi", R_hand, local)
    arm_pos = np.stack([shoulder, elbow_p, wrist], axis=1)
    quat = matrix_to_quat(np.stack([R_upper, R_fore, R_hand], axis=1))
    return arm_pos, quat, hand


def hand_points_local(hand_length: float, side: str, h: np.ndarray) -> np.ndarray:
    """The 21 hand points in the hand frame.

    Args:
        hand_length: Wrist to middle fingertip [m].
        side: ``left`` or ``right`` (the palm is −z for the right hand, +z for the left).
        h: [T, 20] hand part of the joint vector (indices 7.. of the side vector) [rad].

    Returns:
        [T, 21, 3] points [m] (wrist at the origin).
    """
    palmar = 1.0 if side == "left" else -1.0
    T = h.shape[0]
    out = np.zeros((T, 21, 3))
    pal = np.array([0.0, 0.0, palmar])
    # Thumb: metacarpal direction from azimuth/elevation, phalanges bend towards the palm and little finger.
    beta, eps, t_mcp, t_ip = h[:, 0], h[:, 1], h[:, 2], h[:, 3]
    d1 = (np.cos(eps)[:, None] * np.stack([np.cos(beta), np.sin(beta), np.zeros(T)], -1)
          + np.sin(eps)[:, None] * pal)
    v = np.array([0.3, -0.6, 0.75 * palmar]) / np.linalg.norm([0.3, -0.6, 0.75])
    nb = v - np.sum(v * d1, -1, keepdims=True) * d1
    nb /= np.linalg.norm(nb, axis=-1, keepdims=True)
    lm, lp, ld = (hand_length * r for r in _PHALANX["thumb"])
    base = hand_length * np.array(_KNUCKLE["thumb"]) * [1, 1, palmar]
    out[:, 1] = base
    out[:, 2] = out[:, 1] + lm * d1
    a2 = t_mcp[:, None]
    a3 = (t_mcp + t_ip)[:, None]
    out[:, 3] = out[:, 2] + lp * (np.cos(a2) * d1 + np.sin(a2) * nb)
    out[:, 4] = out[:, 3] + ld * (np.cos(a3) * d1 + np.sin(a3) * nb)
    for i, finger in enumerate(("index", "middle", "ring", "pinky")):
        mcp, abd, pip, dip = h[:, 4 + 4 * i: 8 + 4 * i].T
        ab = _REST_ABDUCTION[finger] + abd * _SPREAD_GAIN[finger]
        flat = np.stack([np.cos(ab), np.sin(ab), np.zeros(T)], -1)
        k = 5 + 4 * i
        out[:, k] = hand_length * np.array(_KNUCKLE[finger])
        angle = np.zeros(T)
        for j, (length, flex) in enumerate(zip(_PHALANX[finger], (mcp, pip, dip))):
            angle = angle + flex
            step = np.cos(angle)[:, None] * flat + np.sin(angle)[:, None] * pal
            out[:, k + 1 + j] = out[:, k + j] + hand_length * length * step
    return out


# ---------------------------------------------------------------------------------------------------
# Postures
# ---------------------------------------------------------------------------------------------------
def _u(rng, lo, hi):
    return rng.uniform(lo, hi)


def hand_shape(kind: str, rng: np.random.Generator, body: Body | None = None, side: str = "right") -> np.ndarray:
    """A hand posture [20] (indices 7.. of the side vector) of a named kind.

    Args:
        kind: ``open``, ``relaxed``, ``fist``, ``cylinder`` (power grasp), ``point``, ``pinch``, ``sign``
            or ``random``.
        rng: Random generator.
        body: For ``pinch``: the hand whose thumb tip is placed on the index tip.
        side: For ``pinch``.
    """
    h = np.zeros(20)
    lo, hi = ROM[7:, 0], ROM[7:, 1]

    def fingers(curls, spread):
        for i, c in enumerate(curls):
            h[4 + 4 * i: 8 + 4 * i] = [c * 1.45, spread, c * 1.75, c * 1.2]
        h[4:] += rng.normal(0, 0.05, 16)

    if kind == "open":
        fingers(rng.uniform(-0.1, 0.15, 4), _u(rng, 0.05, 0.35))
        h[:4] = [_u(rng, 0.7, 1.15), _u(rng, 0.05, 0.4), _u(rng, 0, 0.25), _u(rng, -0.1, 0.25)]
    elif kind == "relaxed":
        fingers(rng.uniform(0.2, 0.45, 4) + np.linspace(0, 0.1, 4), _u(rng, 0.0, 0.15))
        h[:4] = [_u(rng, 0.5, 0.8), _u(rng, 0.2, 0.5), _u(rng, 0.1, 0.4), _u(rng, 0.1, 0.4)]
    elif kind == "fist":
        fingers(rng.uniform(0.85, 1.05, 4), _u(rng, -0.1, 0.05))
        h[:4] = [_u(rng, 0.3, 0.5), _u(rng, 0.7, 1.0), _u(rng, 0.5, 0.9), _u(rng, 0.3, 0.8)]
    elif kind == "cylinder":
        fingers(rng.uniform(0.5, 0.75, 4), _u(rng, -0.05, 0.1))
        h[:4] = [_u(rng, 0.4, 0.7), _u(rng, 0.6, 1.0), _u(rng, 0.2, 0.5), _u(rng, 0.2, 0.5)]
    elif kind == "point":
        fingers([_u(rng, -0.05, 0.1)] + list(rng.uniform(0.85, 1.05, 3)), _u(rng, -0.05, 0.1))
        h[:4] = [_u(rng, 0.3, 0.5), _u(rng, 0.6, 0.9), _u(rng, 0.4, 0.8), _u(rng, 0.3, 0.7)]
    elif kind == "pinch":
        fingers([_u(rng, 0.3, 0.55)] + list(rng.uniform(0.05, 0.9, 3)), _u(rng, 0.0, 0.2))
        h[:4] = _solve_pinch(h, body or Body(), side)
    elif kind == "sign":
        fingers(rng.choice([0.0, 0.5, 1.0], 4) + rng.normal(0, 0.1, 4), _u(rng, -0.1, 0.35))
        h[:4] = rng.uniform(lo[:4], hi[:4])
    elif kind == "random":
        h = rng.uniform(lo, hi)
    else:
        raise ValueError(f"unknown hand shape {kind!r}")
    return np.clip(h, lo, hi)


def _solve_pinch(h: np.ndarray, body: Body, side: str) -> np.ndarray:
    """Thumb angles [4] that bring the thumb tip closest to the index tip (grid search over the thumb ROM)."""
    grids = [np.linspace(ROM[7 + j, 0], ROM[7 + j, 1], 9) for j in range(4)]
    cand = np.stack(np.meshgrid(*grids, indexing="ij"), -1).reshape(-1, 4)
    hh = np.tile(h, (len(cand), 1))
    hh[:, :4] = cand
    pts = hand_points_local(body.hand, side, hh)
    best = np.argmin(np.linalg.norm(pts[:, 4] - pts[:, 8], axis=-1))
    return cand[best]


def arm_posture(kind: str, rng: np.random.Generator) -> np.ndarray:
    """An arm posture [7] (indices 0..6 of the side vector) for a gesture kind."""
    ranges = {
        "rest": [(0, 20), (0, 30), (0, 30), (10, 70), (0, 60), (-15, 15), (-10, 10)],
        "reach": [(30, 135), (-30, 100), (-30, 45), (3, 60), (-40, 90), (-40, 40), (-20, 15)],
        "wave": [(70, 135), (40, 95), (-30, 10), (70, 120), (70, 90), (-20, 20), (-10, 10)],
        "point": [(55, 115), (-25, 70), (-20, 30), (3, 35), (50, 90), (-20, 10), (-10, 10)],
        "front": [(20, 75), (-25, 45), (0, 50), (55, 120), (-10, 90), (-40, 40), (-20, 15)],
        "two_handed": [(25, 70), (-35, 5), (20, 60), (50, 110), (-20, 80), (-30, 30), (-15, 15)],
        "sign": [(10, 85), (-40, 45), (-20, 70), (65, 140), (-60, 90), (-50, 50), (-25, 15)],
        "random": [(0, 160), (-40, 120), (-50, 75), (3, 145), (-80, 90), (-60, 70), (-30, 20)],
    }[kind]
    return np.clip(np.deg2rad([rng.uniform(lo, hi) for lo, hi in ranges]), ROM[:7, 0], ROM[:7, 1])


def _primitive(kind: str, rng: np.random.Generator, body: Body, side: str, duration: float):
    """Keyframes of one gesture: list of (time from start [s], joint vector [27]) and oscillations."""
    keys, osc = [], []

    def pose(arm_kind, hand_kind):
        return np.concatenate([arm_posture(arm_kind, rng), hand_shape(hand_kind, rng, body, side)])

    if kind == "rest":
        keys = [(duration * 0.5, pose("rest", rng.choice(["relaxed", "open"])))]
    elif kind == "reach":
        approach = pose("reach", "open")
        grasp = approach.copy()
        grasp[7:] = hand_shape(str(rng.choice(["cylinder", "fist", "pinch"])), rng, body, side)
        keys = [(duration * 0.45, approach), (duration * 0.75, grasp)]
    elif kind == "wave":
        p = pose("wave", "open")
        keys = [(duration * 0.2, p), (duration * 0.9, p)]
        freq = rng.uniform(1.2, 2.5)
        joint = int(rng.choice([1, 2]))
        osc = [(duration * 0.2, duration * 0.9, joint, _D(rng.uniform(12, 25)), freq)]
    elif kind == "point":
        keys = [(duration * 0.4, pose("point", "point")), (duration * 0.8, pose("point", "point"))]
    elif kind == "pinch":
        start = pose("front", "open")
        pinch = start.copy()
        pinch[7:] = hand_shape("pinch", rng, body, side)
        keys = [(duration * 0.3, start), (duration * 0.7, pinch)]
    elif kind == "power_grasp":
        start = pose("front", "open")
        grip = start.copy()
        grip[7:] = hand_shape(str(rng.choice(["cylinder", "fist"])), rng, body, side)
        keys = [(duration * 0.3, start), (duration * 0.65, grip), (duration * 0.9, grip)]
    elif kind == "two_handed":
        p = pose("two_handed", str(rng.choice(["open", "cylinder", "relaxed"])))
        q = p.copy()
        q[1] += _D(rng.uniform(5, 25))
        keys = [(duration * 0.3, p), (duration * 0.7, q)]
        if rng.random() < 0.5:
            osc = [(duration * 0.3, duration * 0.9, 1, _D(rng.uniform(8, 15)), rng.uniform(1.5, 3.0))]
    elif kind == "sign":
        n = max(2, int(duration / rng.uniform(0.35, 0.6)))
        arm = arm_posture("sign", rng)
        for k in range(n):
            step = np.clip(arm + rng.normal(0, _D(12), 7), ROM[:7, 0], ROM[:7, 1])
            keys.append((duration * (k + 1) / (n + 1), np.concatenate([step, hand_shape("sign", rng)])))
    elif kind == "random":
        keys = [(duration * 0.5, np.concatenate([arm_posture("random", rng), hand_shape("random", rng)]))]
    else:
        raise ValueError(f"unknown primitive {kind!r}")
    return keys, osc


def _min_jerk_interp(t: np.ndarray, key_t: np.ndarray, key_v: np.ndarray) -> np.ndarray:
    """[T, D] values at times ``t``: keyframes joined by minimum-jerk blends (held before/after the ends)."""
    idx = np.clip(np.searchsorted(key_t, t, side="right") - 1, 0, len(key_t) - 1)
    nxt = np.minimum(idx + 1, len(key_t) - 1)
    span = np.where(nxt > idx, key_t[nxt] - key_t[idx], 1.0)
    u = np.clip((t - key_t[idx]) / span, 0, 1)
    w = (10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5)[:, None]
    return key_v[idx] * (1 - w) + key_v[nxt] * w


def synthesize(seconds: float = 10.0, fps: float = 30.0, seed: int = 0, noise: float = 0.0,
               dropout: float = 0.0, height: float | None = None,
               primitives: tuple[str, ...] | list[str] = PRIMITIVES) -> Motion:
    """A random human upper-body + hand clip (deterministic per seed).

    Args:
        seconds: Clip length [s].
        fps: Frame rate [Hz].
        seed: Random seed; the same arguments give the same clip.
        noise: Standard deviation [m] of white noise added to every point (a camera estimator's jitter);
            orientations are then recomputed from the noisy points.
        dropout: Probability per frame that a hand detection gap (1–15 frames, NaN) starts.
        height: Body height [m]; default drawn uniformly from 1.50–1.95 m.
        primitives: Gesture kinds to draw from (see :data:`PRIMITIVES`; ``random`` is a posture drawn
            uniformly from the ranges of motion).

    Returns:
        The clip; ``meta`` records the generator, its arguments, the body and the gesture timeline.
    """
    if seconds <= 0 or fps <= 0:
        raise ValueError(f"synthesize: seconds {seconds} and fps {fps}; expected both > 0")
    rng = np.random.default_rng(seed)
    body = Body(rng.uniform(1.50, 1.95) if height is None else height, rng)
    T = max(1, int(round(seconds * fps)))
    t = np.arange(T) / fps

    keys = {"left": [(0.0, _start_pose(rng, body, "left"))], "right": [(0.0, _start_pose(rng, body, "right"))]}
    osc = {"left": [], "right": []}
    timeline = []
    t0 = 0.0
    while t0 < seconds:
        kind = str(rng.choice(list(primitives)))
        duration = rng.uniform(1.2, 3.0) if kind != "sign" else rng.uniform(1.5, 3.5)
        if kind == "two_handed":
            k, o = _primitive(kind, rng, body, "left", duration)
            per_side = {"left": (k, o), "right": (k, o)}
            timeline.append({"t": round(t0, 3), "left": kind, "right": kind})
        else:
            active = str(rng.choice(["left", "right", "right"]))  # right-hand dominant
            other = "left" if active == "right" else "right"
            second = str(rng.choice(["rest", kind])) if kind in ("sign", "pinch", "power_grasp") else "rest"
            per_side = {active: _primitive(kind, rng, body, active, duration),
                        other: _primitive(second, rng, body, other, duration)}
            timeline.append({"t": round(t0, 3), active: kind, other: second})
        for side, (k, o) in per_side.items():
            keys[side] += [(t0 + dt, v) for dt, v in k]
            osc[side] += [(t0 + a, t0 + b, j, amp, f) for a, b, j, amp, f in o]
        t0 += duration

    arrays = {}
    for side in ("left", "right"):
        kt = np.array([k[0] for k in keys[side]])
        kv = np.stack([k[1] for k in keys[side]])
        theta = _min_jerk_interp(t, kt, kv)
        for a, b, j, amp, f in osc[side]:
            env = np.clip(np.minimum(t - a, b - t) / 0.25, 0, 1)
            theta[:, j] += amp * env * np.sin(2 * np.pi * f * (t - a))
        theta += _drift(rng, t)
        theta = np.clip(theta, ROM[:, 0], ROM[:, 1])
        arm_pos, quat, hand = forward(body, side, theta)
        arrays[side] = [arm_pos, quat, hand]

    if noise > 0 or dropout > 0:
        for side in ("left", "right"):
            arm_pos, _, hand = arrays[side]
            if noise > 0:
                arm_pos = arm_pos + rng.normal(0, noise, arm_pos.shape)
                hand = hand + rng.normal(0, noise, hand.shape)
            if dropout > 0:
                hand = hand.copy()
                for start in np.flatnonzero(rng.random(T) < dropout):
                    hand[start:start + rng.integers(1, 16)] = np.nan
            quat = arm_quats(arm_pos, hand)
            lost = np.isnan(quat).any(axis=(1, 2))
            if lost.any():  # hand missing: keep the hand orientation of the arm's noisy forward model
                quat[lost, 2] = arrays[side][1][lost, 2]
            arrays[side] = [arm_pos, quat, hand]

    meta = {
        "source": "dextele.motion.synth",
        "generator": {"seconds": seconds, "fps": fps, "seed": seed, "noise": noise, "dropout": dropout,
                      "height": height, "primitives": list(primitives)},
        "body": body.as_json(),
        "timeline": timeline,
    }
    return Motion(fps=fps, meta=meta,
                  left_arm_pos=arrays["left"][0], left_arm_quat=arrays["left"][1], left_hand_pos=arrays["left"][2],
                  right_arm_pos=arrays["right"][0], right_arm_quat=arrays["right"][1],
                  right_hand_pos=arrays["right"][2])


def _start_pose(rng: np.random.Generator, body: Body, side: str) -> np.ndarray:
    return np.concatenate([arm_posture("rest", rng), hand_shape("relaxed", rng, body, side)])


def _drift(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """[T, 27] slow smooth perturbations (three sinusoids of 0.1–0.6 Hz per joint, a few degrees)."""
    amp = np.concatenate([np.full(7, _D(4)), np.full(20, _D(3))])
    out = np.zeros((len(t), N_JOINTS))
    for _ in range(3):
        f = rng.uniform(0.1, 0.6, N_JOINTS)
        ph = rng.uniform(0, 2 * np.pi, N_JOINTS)
        out += amp / 3 * rng.uniform(0.5, 1.5, N_JOINTS) * np.sin(2 * np.pi * f * t[:, None] + ph)
    return out

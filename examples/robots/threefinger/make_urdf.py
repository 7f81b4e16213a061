"""Write ``threefinger.urdf``: two 6-DOF arms with a three-finger hand each (thumb, index, middle).

This robot is an example written for DexTele from the docs alone, not a model of a product: the numbers below
are the example's own. Run from anywhere::

    python examples/robots/threefinger/make_urdf.py           # rewrite threefinger.urdf
    python examples/robots/threefinger/make_urdf.py --check   # exit 1 when the committed file is stale

Frames. Robot root ``torso`` at the floor of the torso, x forward, y left, z up. With every joint at 0 the arms
hang straight down and each flange frame is aligned with the root. Each hand's base link frame *is* the hand
frame of ``robot.yaml`` (x wrist -> middle knuckle, y little-finger side -> index side, z = x cross y): the
right palm faces -z of its base, the left palm +z (the left hand is the right one mirrored in z).

Hand (per side): a palm box 10 cm long, 8 cm wide, 3 cm thick whose face lies in the base's xy plane; index and
middle finger at its far end (2 cm either side of the centre line), each two phalanges (5 + 4 cm) whose outer
joint follows the inner one (URDF ``<mimic>``); a thumb on the palm face 6 cm from the wrist, pointing out of
the palm when open, closing towards the fingers (4.5 + 3.5 cm). Three actuators: thumb, index, middle.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from dextele.geometry import matrix_to_rpy
from dextele.robot.parts.urdf import Joint, Limit, Mimic, UrdfBuilder, box, rod, sphere

HERE = Path(__file__).resolve().parent
URDF = HERE / "threefinger.urdf"
SIDES = ("left", "right")
PREFIX = {"left": "l_", "right": "r_"}

SHOULDER_Y, SHOULDER_Z = 0.20, 0.45       # [m] shoulder joint centres in the root frame
UPPER_ARM, FOREARM, FLANGE = 0.28, 0.25, 0.04
ARM_JOINTS = [  # (name, axis, lower, upper [rad], the next joint's offset from this one along the arm [m])
    ("sh_pitch", (0, 1, 0), -3.0, 1.0, 0.0),
    ("sh_roll", (1, 0, 0), -1.6, 1.6, 0.0),
    ("sh_yaw", (0, 0, 1), -2.6, 2.6, -UPPER_ARM),
    ("elbow", (0, 1, 0), -2.6, 0.0, 0.0),
    ("wr_yaw", (0, 0, 1), -2.8, 2.8, -FOREARM),
    ("wr_pitch", (0, 1, 0), -1.6, 1.6, 0.0),
]
ARM_VELOCITY = 3.0          # [rad/s]
FINGER_STROKE_S = 0.8       # [s] a full finger stroke; each hand joint's velocity limit is its range over it

PALM = (0.10, 0.08, 0.03)   # length (x), width (y), thickness (z) [m]
FINGERS = {  # knuckle (x, y, z) in the right base frame [m], phalanx lengths [m], rod radius [m], range [rad]
    "index": ((0.10, 0.02, 0.012), (0.05, 0.04), 0.009, (0.0, 1.6)),
    "middle": ((0.10, -0.02, 0.012), (0.05, 0.04), 0.009, (0.0, 1.6)),
}
THUMB = ((0.06, 0.0, -0.006), (0.045, 0.035), 0.0095, (0.0, 1.2))


def _mirror(v, side: str) -> tuple[float, float, float]:
    """A right-hand point in the ``side`` hand's base frame (the left hand is mirrored in z)."""
    return (v[0], v[1], v[2] if side == "right" else -v[2])


def _axis(v, side: str) -> tuple[float, float, float]:
    """A right-hand joint axis for the ``side`` hand: mirroring in z turns an axis into minus its mirror image."""
    return v if side == "right" else (-v[0], -v[1], v[2])


def hand_mount_rpy() -> tuple[float, float, float]:
    """The hand base at the flange: fingers down (-z), index side forward (+x) with the arm hanging."""
    R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])   # columns: base x, y, z in the flange
    return tuple(float(round(a, 9)) for a in matrix_to_rpy(R))


def _add_hand(b: UrdfBuilder, side: str, flange: str) -> None:
    p = PREFIX[side]
    skin, dark = "finger_grey", "palm_dark"
    base = f"{p}hand_base"
    length, width, thick = PALM
    b.link(base, [box(PALM, _mirror((length / 2, 0.0, thick / 2), side), material=dark)], mass=0.3)
    b.joint(Joint(f"{p}hand_mount", "fixed", flange, base, (0.0, 0.0, -FLANGE), hand_mount_rpy()))
    closing = (0.0, 1.0, 0.0)        # right hand: a positive angle turns a finger from +x towards -z
    for finger, (knuckle, (l1, l2), radius, (lo, hi)) in FINGERS.items():
        _add_finger(b, side, finger, base, knuckle, (l1, 0.0, 0.0), l2, radius, closing, (lo, hi), skin)
    # the thumb points out of the palm (-z) and closes towards the fingers (+x): about -y for the right hand
    knuckle, (l1, l2), radius, (lo, hi) = THUMB
    _add_finger(b, side, "thumb", base, knuckle, (0.0, 0.0, -l1), l2, radius, (0.0, -1.0, 0.0), (lo, hi), skin)


def _add_finger(b: UrdfBuilder, side: str, finger: str, base: str, knuckle, first, l2: float, radius: float,
                axis, limits, material: str) -> None:
    """Two phalanges along ``first`` (the proximal one's vector in the right base frame) and the tip; the
    distal joint mimics the proximal one 1:1."""
    p = PREFIX[side]
    lo, hi = limits
    limit = Limit(lo, hi, effort=2.0, velocity=round((hi - lo) / FINGER_STROKE_S, 4))
    d = np.asarray(first, dtype=float)
    second = tuple(float(v) for v in d / np.linalg.norm(d) * l2)
    prox, dist, tip = f"{p}{finger}_prox", f"{p}{finger}_dist", f"{p}{finger}_tip"
    b.link(prox, rod((0, 0, 0), _mirror(first, side), radius, material=material), mass=0.015)
    b.link(dist, rod((0, 0, 0), _mirror(second, side), radius * 0.9, material=material), mass=0.01)
    b.link(tip)
    b.joint(Joint(f"{p}{finger}_j1", "revolute", base, prox, _mirror(knuckle, side), axis=_axis(axis, side),
                  limit=limit))
    b.joint(Joint(f"{p}{finger}_j2", "revolute", prox, dist, _mirror(first, side), axis=_axis(axis, side),
                  limit=limit, mimic=Mimic(f"{p}{finger}_j1", 1.0, 0.0)))
    b.joint(Joint(f"{p}{finger}_tip_joint", "fixed", dist, tip, _mirror(second, side)))


def build() -> str:
    """The URDF text."""
    b = UrdfBuilder("threefinger", comment=(
        "DexTele example robot: two 6-DOF arms, a three-finger hand on each (thumb, index, middle).\n"
        "Generated by examples/robots/threefinger/make_urdf.py; the numbers are the example's own."))
    b.material("palm_dark", (0.25, 0.25, 0.28, 1.0))
    b.material("finger_grey", (0.78, 0.78, 0.80, 1.0))
    b.material("body", (0.55, 0.6, 0.68, 1.0))
    b.link("torso", [box((0.2, 0.3, SHOULDER_Z + 0.05), (0.0, 0.0, (SHOULDER_Z + 0.05) / 2), material="body")],
           mass=20.0)
    for side in SIDES:
        p, y = PREFIX[side], SHOULDER_Y if side == "left" else -SHOULDER_Y
        parent, xyz = "torso", (0.0, y, SHOULDER_Z)
        for name, axis, lo, hi, offset in ARM_JOINTS:
            link = f"{p}{name}_link"
            segment = {"sh_yaw": -UPPER_ARM, "wr_yaw": -FOREARM, "wr_pitch": -FLANGE}.get(name, 0.0)
            shapes = rod((0, 0, 0), (0, 0, segment), 0.035, material="body") if segment else [sphere(0.04, material="body")]
            b.link(link, shapes, mass=1.0)
            b.joint(Joint(f"{p}{name}", "revolute", parent, link, xyz, axis=axis,
                          limit=Limit(lo, hi, effort=50.0, velocity=ARM_VELOCITY)))
            parent, xyz = link, (0.0, 0.0, offset)
        _add_hand(b, side, parent)
    return b.to_string()


def main(argv: list[str]) -> int:
    text = build()
    if "--check" in argv:
        if not URDF.is_file() or URDF.read_text() != text:
            print(f"{URDF} is stale; run python {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    URDF.write_text(text)
    print(f"wrote {URDF}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

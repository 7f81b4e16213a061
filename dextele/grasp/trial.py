"""One grasp trial: the operator closes the hand on an object, the policy takes over at first contact, the
wrist lifts, the hand holds.

Timeline (defaults of :class:`TrialConfig`): the operator's retargeted command ramps from the open
pre-shape to a grasp posture over ``close_s``; that posture is drawn per trial and by itself squeezes too
hard or too softly (it knows nothing of the object). At first contact (a gripping finger reads more than
``contact_g``) the scene camera's image goes to the VLM backend, which returns the target force; the policy
runs from then on, every ``control_dt``. At ``lift_start_s`` the wrist rises ``lift_m`` over ``lift_s``,
then holds still for ``hold_s``.

Success: the object rose with the hand and moved less than ``slip_mm`` relative to the hand from the start
of the lift to the end of the hold, and no finger's true force exceeded the object's damage force in any
2 ms physics step (or, with ``damage_window_s`` set longer, averaged over any window of that length; the
plain 2 ms maximum is always reported as ``spike_force_g``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Optional

import numpy as np

from dextele.grasp.objects import Catalog, GraspObject
from dextele.grasp.hand import GraspHand, grasp_hand
from dextele.grasp.policy import GraspPolicy
from dextele.grasp.safety import SafetyFilter
from dextele.grasp.sim import TIMESTEP_S, HandSim, Placement

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrialConfig:
    """Timing, success criteria and the operator model (times [s], lengths [m] unless named).

    Attributes:
        control_dt: Control period (40 Hz: the real hand's polling rate, ~40 Hz for two hands).
        close_s: Duration of the operator's closing ramp.
        lift_start_s: When the wrist starts to rise.
        lift_s: Duration of the lift.
        lift_m: Lift height.
        hold_s: Hold after the lift: N of the success criterion.
        slip_mm: X of the success criterion: largest object motion relative to the hand [mm].
        contact_g: First-contact threshold on any gripping finger's reading [g].
        damage_window_s: The damage check compares the true reading averaged over a sliding window of
            this length with the damage force (see :func:`windowed_peak`); the default, one physics
            step, is the plain maximum.
        fallback_target_g: Conservative target when the VLM fails [g].
        closure: Range of the operator's grasp posture, as a fraction of each finger's range.
        closure_jitter: Per-finger deviation from the common closure (fraction of range).
        dropout: Probability per cycle that a reading comes back NaN (sensor drop-out tests).
    """

    control_dt: float = 0.025
    close_s: float = 0.8
    lift_start_s: float = 1.3
    lift_s: float = 0.5
    lift_m: float = 0.05
    hold_s: float = 1.5
    slip_mm: float = 10.0
    contact_g: float = 25.0
    damage_window_s: float = 0.002
    fallback_target_g: float = 50.0
    closure: tuple[float, float] = (0.3, 0.7)
    closure_jitter: float = 0.05
    dropout: float = 0.0

    @property
    def duration_s(self) -> float:
        """Whole trial [s]."""
        return self.lift_start_s + self.lift_s + self.hold_s


@dataclass(frozen=True)
class TrialSetup:
    """What one trial's randomisation drew, and the hand it is for."""

    object_id: str
    placement: Placement
    operator_posture: np.ndarray        # [A] rad
    noise_seed: int
    force_noise_g: float
    angle_noise_rad: float
    hand: GraspHand


def sample_setup(catalog: Catalog, object_id: str, seed: int, config: TrialConfig = TrialConfig(),
                 angle_noise_rad: float = 0.0005, hand: Optional[GraspHand] = None) -> TrialSetup:
    """Draw one trial: object pose, mass, friction, the operator's posture and the sensor-noise seed.

    The posture closes each gripping actuator to a fraction ``config.closure`` (with per-finger jitter) of
    its range; each other actuator is at the hand's pre-shape +- 0.1 rad. ``hand`` defaults to
    :func:`~dextele.grasp.hand.grasp_hand`."""
    rng = np.random.default_rng(seed)
    obj = catalog.get(object_id)
    r = catalog.randomisation
    placement = Placement(dx=rng.uniform(-1, 1) * r.position_mm / 1000, dy=rng.uniform(-1, 1) * r.position_mm / 1000,
                          yaw=np.deg2rad(rng.uniform(-1, 1) * r.yaw_deg),
                          mass=obj.mass * rng.uniform(1 - r.mass_rel, 1 + r.mass_rel),
                          friction=obj.friction * rng.uniform(1 - r.friction_rel, 1 + r.friction_rel))
    hand = hand if hand is not None else grasp_hand()
    lo, hi = hand.limits.T
    c = rng.uniform(*config.closure) + rng.uniform(-1, 1, hand.n) * config.closure_jitter
    posture = lo + np.clip(c, 0, 1) * (hi - lo)
    for i in np.flatnonzero(~hand.grip):
        posture[i] = np.clip(hand.preshape[i] + rng.uniform(-0.1, 0.1), lo[i], hi[i])
    return TrialSetup(catalog.id_of(object_id), placement, posture, int(rng.integers(2**31)),
                      r.sensor_noise_g, angle_noise_rad, hand)


def operator_command(setup: TrialSetup, t: float, config: TrialConfig) -> np.ndarray:
    """[A] the operator's retargeted command at time ``t`` [s]: a smooth ramp from the open hand to the
    grasp posture (the non-gripping actuators at the posture's values throughout)."""
    s = min(max(t / config.close_s, 0.0), 1.0)
    s = s * s * (3 - 2 * s)
    start = setup.hand.open_pose(setup.operator_posture)
    return start + (setup.operator_posture - start) * s


def windowed_peak(force: np.ndarray, n: int) -> np.ndarray:
    """Largest mean of ``n`` consecutive samples, per column.

    Args:
        force: [T, F] readings, one row per physics step [g].
        n: Window length in samples.

    Returns:
        [F] the largest sliding-window mean [g] (the plain maximum when ``n == 1``).
    """
    n = min(n, len(force))
    c = np.concatenate([np.zeros((1, force.shape[1])), np.cumsum(force, axis=0)])
    return ((c[n:] - c[:-n]) / n).max(axis=0)


def peak_grip_force(forces: np.ndarray, grip: np.ndarray, config: TrialConfig) -> float:
    """The damage criterion's force [g]: the largest mean over ``damage_window_s`` of any gripping finger's
    (``grip`` [A] bool) true force, from the readings [steps, A] of every physics step."""
    return float(windowed_peak(forces[:, grip], max(1, int(round(config.damage_window_s / TIMESTEP_S)))).max())


def lift_outcome(sim: HandSim, start_in_hand: np.ndarray | None, config: TrialConfig) -> tuple[float, bool]:
    """``(slip [mm], lifted)`` after a lift: how far the object moved relative to the hand since it was at
    ``start_in_hand`` (inf when None: the lift never began), and whether it rose with the hand (within the
    slip allowance of the lift height). Secure is ``lifted and slip < config.slip_mm``."""
    slip = float(np.linalg.norm(sim.object_in_hand() - start_in_hand) * 1000) if start_in_hand is not None \
        else float("inf")
    return slip, bool(sim.object_height() > config.lift_m - config.slip_mm / 1000)


def lift_height(t: float, config: TrialConfig) -> float:
    """Wrist height command [m] at time ``t`` [s]."""
    s = min(max((t - config.lift_start_s) / config.lift_s, 0.0), 1.0)
    return config.lift_m * s * s * (3 - 2 * s)


@dataclass
class TrialResult:
    """What one trial did (forces [g], times [s]).

    ``trace`` holds per-cycle arrays when recorded: ``t`` [K], ``prior``/``command``/``theta2`` [K, A] [rad],
    ``force`` (measured) / ``force_true`` [K, A] [g]. ``peak_force_g`` is the largest ``damage_window_s`` mean
    of a gripping finger's true reading (what the damage check uses), ``spike_force_g`` its largest 2 ms
    value (the same with the default window).
    """

    object_id: str
    policy: str
    seed: int
    target_g: Optional[float]
    vlm_category: str
    vlm_fallback: bool
    contact_time_s: Optional[float]
    lifted: bool
    slip_mm: float
    peak_force_g: float
    spike_force_g: float
    damaged: bool
    secure: bool
    success: bool
    dev_pct: float
    osc_pct: float
    engaged: list[str]
    step_ms: list[float] = field(default_factory=list)
    safety_holds: int = 0
    vlm_backend: str = ""
    trace: dict[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-ready result without the trace and per-step timings."""
        out = {k: v for k, v in asdict(self).items() if k not in ("trace", "step_ms")}
        out["step_ms_p50"] = float(np.percentile(self.step_ms, 50)) if self.step_ms else None
        return out


def run_trial(setup: TrialSetup, obj: GraspObject, policy: GraspPolicy, backend, config: TrialConfig = TrialConfig(),
              record: bool = False) -> TrialResult:
    """Simulate one trial.

    Args:
        setup: The randomised draw (:func:`sample_setup`).
        obj: The catalog object of ``setup.object_id``.
        policy: The grasp policy (constructed for ``setup.hand.spec(config.control_dt)``).
        backend: A :class:`dextele.vlm.base.VLMBackend`.
        config: Timing and criteria.
        record: Keep the per-cycle trace.
    """
    from dextele.vlm.base import GraspContext
    from dextele.vlm.fallback import ask_with_fallback

    hand = policy.hand
    grip = setup.hand.grip
    sim = HandSim(obj, setup.placement, setup.force_noise_g, setup.angle_noise_rad, seed=setup.noise_seed,
                  hand=setup.hand)
    sim.reset(setup.hand.open_pose(setup.operator_posture))
    safety = SafetyFilter(hand, source=f"grasp policy {policy.name!r}")
    safety.reset(sim.command)
    drop_rng = np.random.default_rng(setup.noise_seed + 1)
    n_sub = int(round(config.control_dt / TIMESTEP_S))
    n_cycles = int(round(config.duration_s / config.control_dt))
    lift_cycle = int(round(config.lift_start_s / config.control_dt))
    hold_cycle = int(round((config.lift_start_s + config.lift_s) / config.control_dt))
    keys = ("prior", "command", "theta2", "force", "force_true")
    trace = {k: np.zeros((n_cycles, hand.n)) for k in keys}
    contact_k: Optional[int] = None
    target = None
    estimate = None
    step_ms: list[float] = []
    forces_2ms = []
    engaged_count = np.zeros(hand.n)
    p_lift = None
    for k in range(n_cycles):
        t = k * config.control_dt
        prior = operator_command(setup, t, config)
        theta2, force = sim.read()
        if config.dropout and drop_rng.random() < config.dropout:
            force = np.full(hand.n, np.nan)
        if contact_k is None and np.nanmax(np.where(grip, force, -np.inf)) > config.contact_g:
            contact_k = k
            lo, hi = 10.0, safety.max_force_g
            context = GraspContext(object_hint=obj.label, force_range_g=(lo, hi),
                                   fallback_force_g=config.fallback_target_g)
            estimate = ask_with_fallback(backend, sim.render(), context)
            target = safety.clamp_target(estimate.force_g)
            policy.reset(hand.target(target))
        if contact_k is not None and np.all(np.isfinite(force)):
            start = time.perf_counter()
            proposal = policy.step(prior, theta2, force)
            step_ms.append((time.perf_counter() - start) * 1000)
        elif contact_k is not None:
            proposal = None          # bad reading: the safety filter holds the last safe command
        else:
            proposal = prior
        command = safety.filter(proposal, theta2, force)
        if k == lift_cycle:
            p_lift = sim.object_in_hand()
        forces_2ms.append(sim.step(command, lift_height(t, config), n_sub))
        if k >= hold_cycle:
            engaged_count += sim.contacts()
        for key, val in zip(keys, (prior, command, theta2, force, sim.true_force())):
            trace[key][k] = val
    slip_mm, lifted = lift_outcome(sim, p_lift, config)
    f_2ms = np.concatenate(forces_2ms)
    peak_force = peak_grip_force(f_2ms, grip, config)
    spike_force = float(f_2ms[:, grip].max())
    damaged = peak_force > obj.damage_force_g
    secure = bool(lifted and slip_mm < config.slip_mm)
    window = trace["force_true"][hold_cycle:]
    engaged = grip & (engaged_count >= 0.5 * len(window))
    if target is not None and engaged.any():
        f = window[:, engaged]
        dev = float(np.mean(np.abs(f.mean(axis=0) - target)) / target * 100)
        osc = float(np.mean(f.std(axis=0)) / target * 100)
    else:
        dev = osc = float("nan")
    sim.close()
    result = TrialResult(
        object_id=setup.object_id, policy=policy.name, seed=setup.noise_seed, target_g=target,
        vlm_category=estimate.category if estimate else "", vlm_fallback=bool(estimate and estimate.fallback),
        contact_time_s=contact_k * config.control_dt if contact_k is not None else None, lifted=bool(lifted),
        slip_mm=slip_mm, peak_force_g=peak_force, spike_force_g=spike_force, damaged=bool(damaged), secure=secure,
        success=bool(secure and not damaged), dev_pct=dev, osc_pct=osc,
        engaged=[a for a, e in zip(hand.actuators, engaged) if e], step_ms=step_ms, safety_holds=safety.holds,
        vlm_backend=getattr(backend, "name", ""))
    if record:
        trace["t"] = np.arange(n_cycles) * config.control_dt
        result.trace = trace
    return result

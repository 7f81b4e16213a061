"""One hand of the robot under the grasp policy, and the verdict on what it did with its object.

:class:`HandGrasp` is the per-hand grasp logic of the live loop and of the scripted scene trials
(:mod:`dextele.grasp.scripted`), on a hand of :class:`dextele.grasp.robot_scene.RobotGraspScene`:

* Before contact the operator's retargeted hand command passes through (clipped into the limits).
* **First contact**: a gripping finger reads more than ``contact_g`` (as in ``dextele grasp sim``) while
  the operator is closing the hand (the gripping fingers' mean command at least
  :data:`ENGAGE_MIN_CLOSE_RAD` past the hand's pre-shape: a finger brushing the object on the way in,
  the hand still open, is not a grasp). The hand's grasp camera image goes to the VLM backend, the
  target force it names (clamped by the safety filter) resets the policy, and from then on the policy's
  command replaces the operator's.
* **Release**: the operator opens the hand (the mean command of the gripping fingers, once closed past
  :data:`RELEASE_MIN_CLOSE_RAD`, falls below :data:`RELEASE_FRACTION` of the most it was while engaged);
  from then on the hand only opens (each gripping finger's command is the smaller of the operator's and
  the previous one) until the operator's command is open past it, and a later contact engages the policy
  anew once every gripping finger has read below the contact threshold again.
* Every command, the operator's or the policy's, goes through :class:`dextele.grasp.safety.SafetyFilter`.
  A policy that returns a non-finite command is held by the filter, which logs it once, naming the policy
  (:attr:`GraspVerdict.policy_nan` counts such commands).

:class:`GraspVerdict` judges each engagement as ``dextele grasp sim`` judges a trial: from the moment the
hand starts to rise (:data:`LIFT_START_M` above where it was at first contact) to the last moment it is at
the top of its rise, the object must rise with the hand (to within ``slip_mm`` of the hand's rise, which
must be :data:`LIFT_MIN_M` at least) and move less than ``slip_mm`` relative to the hand (*held*); no
gripping finger's true force may exceed the object's damage force in any physics step (*damaged*). After a
release the object is *placed* when it stands upright on its table again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from dextele.grasp.trial import TrialConfig, peak_grip_force

RELEASE_FRACTION = 0.5
RELEASE_MIN_CLOSE_RAD = 0.2   # [rad] the operator must have closed this far (gripping-finger mean) to release
ENGAGE_MIN_CLOSE_RAD = 0.05   # [rad] ... and this far past the pre-shape for a contact to engage the policy
LIFT_START_M = 0.005     # [m] hand rise that starts the lift
LIFT_MIN_M = 0.02        # [m] smallest hand rise that counts as a lift
PLACED_TILT_DEG = 20.0   # [deg] an object standing within this tilt of vertical, ...
PLACED_HEIGHT_M = 0.01   # [m] ... and within this height of its resting height, is placed


@dataclass
class GraspVerdict:
    """What one hand did with its object (forces [g], lengths [mm] where named)."""

    side: str
    object_id: str
    engaged: bool = False
    first_contact_frame: Optional[int] = None
    target_force_g: float = float("nan")
    vlm_category: str = ""
    vlm_fallback: bool = False
    lifted: bool = False
    lift_m: float = 0.0
    slip_mm: float = float("nan")
    slip_limit_mm: float = float("nan")
    peak_true_force_g: float = 0.0
    damage_force_g: float = float("nan")
    damaged: bool = False
    held: bool = False
    released: bool = False
    placed: Optional[bool] = None
    policy_nan: int = 0
    events: list = field(default_factory=list)

    @property
    def verdict(self) -> str:
        """``"no contact"``, ``"damaged"``, ``"held"``, ``"not lifted"`` or ``"slipped"``."""
        if not self.engaged:
            return "no contact"
        if self.damaged:
            return "damaged"
        if self.held:
            return "held"
        return "not lifted" if not self.lifted and self.lift_m < LIFT_MIN_M else "slipped"

    @property
    def success(self) -> bool:
        """Held and not damaged."""
        return bool(self.held and not self.damaged)

    def summary(self) -> dict:
        """JSON-ready fields (NaN as None)."""
        def clean(v):
            return None if isinstance(v, float) and not np.isfinite(v) else v

        out = {k: clean(v) for k, v in self.__dict__.items()}
        out["events"] = [{k: clean(v) for k, v in e.items()} for e in self.events]
        out.update(verdict=self.verdict, success=self.success)
        out["slip_mm"] = clean(round(self.slip_mm, 2)) if np.isfinite(self.slip_mm) else None
        out["peak_true_force_g"] = round(self.peak_true_force_g, 1)
        out["lift_m"] = round(self.lift_m, 4)
        return out


class HandGrasp:
    """The grasp policy on one hand of a :class:`~dextele.grasp.robot_scene.RobotGraspScene`.

    Args:
        scene: The scene.
        side: Which hand.
        policy: A :class:`~dextele.grasp.policy.GraspPolicy` built for the hand's :class:`HandSpec` at the
            loop's control period.
        vlm: A :class:`~dextele.vlm.base.VLMBackend` (asked once per engagement).
        config: Contact threshold, slip limit and damage window (:class:`~dextele.grasp.trial.TrialConfig`).
        object_id: Catalog id of the hand's object (for the verdict).
    """

    def __init__(self, scene, side: str, policy, vlm, config: TrialConfig = TrialConfig(), object_id: str = ""):
        from dextele.grasp.safety import SafetyFilter

        self.scene, self.side, self.policy, self.vlm, self.config = scene, side, policy, vlm, config
        self.hand = policy.hand
        self.safety = SafetyFilter(self.hand, source=f"grasp policy {getattr(policy, 'name', type(policy).__name__)!r}")
        obj = scene.hands[side].obj
        self._open_grip = float(scene.hands[side].hand.preshape[self.hand.grip].mean())
        self.verdict = GraspVerdict(side=side, object_id=object_id, slip_limit_mm=config.slip_mm,
                                    damage_force_g=float(obj.damage_force_g) if obj is not None else float("nan"))
        self.reset()

    def reset(self) -> None:
        """Before the first frame: disengaged, the filter starting from the hand's measured angles."""
        self.safety.reset(self.scene.angles(self.side))
        self.engaged = False
        self._armed = True          # a contact may engage the policy (False after a release, until the readings drop)
        self._peak_grip = 0.0       # most the operator closed (gripping-finger mean [rad]) while engaged
        self._opening: Optional[np.ndarray] = None   # [A] after a release: the command may only open from here
        self._last = self.hand.clip(self.scene.angles(self.side))
        self._lift: Optional[dict] = None
        self._forces: list[np.ndarray] = []
        self._frame = 0             # the latest frame commanded (the frame an engagement is judged at)

    # ---- per frame --------------------------------------------------------------------------------
    def command(self, prior: np.ndarray, frame: int) -> np.ndarray:
        """[A] the hand command [rad] for this frame from the operator's ``prior`` [A] [rad]."""
        from dextele.vlm.base import GraspContext
        from dextele.vlm.fallback import ask_with_fallback

        prior = self.hand.clip(np.asarray(prior, dtype=float))
        theta2, force = self.scene.read(self.side)
        v = self.verdict
        self._frame = frame
        gripping = self.hand.grip
        grip = float(prior[gripping].mean())
        touching = bool(np.nanmax(np.where(gripping, force, -np.inf)) > self.config.contact_g)
        if self.engaged:
            self._peak_grip = max(self._peak_grip, grip)
            if self._peak_grip >= RELEASE_MIN_CLOSE_RAD and grip < RELEASE_FRACTION * self._peak_grip:
                self._finish_engagement()
                self.engaged, self._armed = False, False
                self._opening = self._last.copy()
                v.released = True
                v.events.append({"frame": frame, "side": self.side, "event": "release"})
        elif not touching:
            self._armed = True
        closing = grip - self._open_grip >= ENGAGE_MIN_CLOSE_RAD
        if not self.engaged and self._armed and touching and closing and self.scene.hands[self.side].obj is not None:
            context = GraspContext(object_hint=self.scene.hands[self.side].obj.label,
                                   force_range_g=(10.0, self.safety.max_force_g),
                                   fallback_force_g=self.config.fallback_target_g)
            estimate = ask_with_fallback(self.vlm, self.scene.render_hand(self.side), context)
            target = self.safety.clamp_target(estimate.force_g)
            self.policy.reset(self.hand.target(target))
            self.engaged, self._peak_grip, self._opening = True, grip, None
            if not v.engaged:
                v.engaged, v.first_contact_frame = True, frame
                v.target_force_g, v.vlm_category, v.vlm_fallback = target, estimate.category, bool(estimate.fallback)
            v.events.append({"frame": frame, "side": self.side, "event": "first_contact", "target_force_g": target,
                             "vlm_category": estimate.category, "vlm_fallback": bool(estimate.fallback)})
            self._lift = {"z0": self.scene.hand_pose(self.side)[0][2], "start": None, "top": -np.inf}
        if self.engaged and np.all(np.isfinite(theta2)) and np.all(np.isfinite(force)):
            proposal = np.asarray(self.policy.step(prior, theta2, force), dtype=float)
        elif self.engaged:
            proposal = None          # a bad reading: the filter holds the last safe command
        elif self._opening is not None:
            proposal = np.where(gripping, np.minimum(prior, self._opening), prior)
            self._opening = proposal
        else:
            proposal = prior
        self._last = self.safety.filter(proposal, theta2, force)
        v.policy_nan = self.safety.bad_commands
        return self._last

    def observe(self, true_forces: np.ndarray) -> None:
        """After the physics steps of a frame: ``true_forces`` [steps, A] [g] and the object's motion."""
        self._forces.append(true_forces)
        if not self.engaged or self._lift is None:
            return
        lift = self._lift
        rise = self.scene.hand_pose(self.side)[0][2] - lift["z0"]
        if lift["start"] is None and rise > LIFT_START_M:
            lift["start"] = self.scene.object_in_hand(self.side)
        if lift["start"] is not None and rise >= lift["top"] - 0.002:
            # at (or back at) the top of the rise: the judging moment moves here
            lift["top"] = max(lift["top"], rise)
            lift["judge"] = (rise, self.scene.object_height(self.side),
                             float(np.linalg.norm(self.scene.object_in_hand(self.side) - lift["start"]) * 1000))

    def _finish_engagement(self) -> None:
        """Judge the engagement that ends now (a release, or the end of the session)."""
        v, lift = self.verdict, self._lift
        if lift is None or "judge" not in lift:
            return
        rise, height, slip = lift["judge"]
        lifted = bool(rise >= LIFT_MIN_M and height > rise - self.config.slip_mm / 1000)
        held = bool(lifted and slip < self.config.slip_mm)
        v.events.append({"frame": self._frame, "side": self.side, "event": "lift", "rise_m": float(rise),
                         "object_rise_m": float(height), "slip_mm": slip, "held": held})
        # the verdict keeps the best engagement of the session: held, else lifted, else the highest rise
        if (held, lifted, rise) > (v.held, v.lifted, v.lift_m):
            v.lift_m, v.lifted, v.slip_mm, v.held = float(rise), lifted, slip, held
        self._lift = None

    def finish(self) -> GraspVerdict:
        """The verdict at the end of the session."""
        if self.engaged:
            self._finish_engagement()
        v = self.verdict
        forces = np.concatenate(self._forces) if self._forces else np.zeros((1, self.hand.n))
        v.peak_true_force_g = peak_grip_force(forces, self.hand.grip, self.config)
        v.damaged = bool(v.engaged and v.peak_true_force_g > v.damage_force_g)
        if v.released and self.scene.hands[self.side].obj is not None:
            v.placed = bool(self.scene.object_tilt_deg(self.side) < PLACED_TILT_DEG
                            and abs(self.scene.object_height(self.side)) < PLACED_HEIGHT_M)
        return v

"""The robot end of the live loop: the grasp policy on a simulated hand, the robot scene, the session video.

* :class:`GraspStage` (with ``--grasp-policy``): the operator's retargeted right-hand command goes through
  the grasp policy onto a physically simulated Inspire hand with a catalog object in front of it
  (:class:`dextele.grasp.sim.HandSim`, the same scene as ``dextele grasp sim``). Before the first contact
  the command passes through unchanged; at first contact the VLM backend is asked for the target force
  from a rendered image, the policy is reset with it, and from then on every frame's command is the
  policy's, checked by :class:`dextele.grasp.safety.SafetyFilter`. The hand's measured angles and force
  readings go into the packet (``q_measured``, ``hand_force``). When the session ends the grasp gets the
  verdict of ``dextele grasp sim`` (:mod:`dextele.grasp.trial`): the hand keeps the operator's last
  command under the policy while the wrist lifts ``lift_m`` over ``lift_s`` and holds for ``hold_s``
  (:class:`~dextele.grasp.trial.TrialConfig`), then *held* = the object rose with the hand and slipped
  less than ``slip_mm`` relative to it, *damaged* = a gripping finger's true force exceeded the object's
  damage force in any physics step of the session or the lift (:attr:`GraspStage.verdict`).
* :class:`RobotSceneStage`: the whole robot in MuJoCo (:class:`dextele.capture.scene.RobotScene`) posed
  at the command each frame; with ``--video-out`` it also renders a frame (and the grasp camera next to
  it) and the video is written when the run ends.

The arms are posed kinematically (position-controlled robot arms, tracking assumed); only the grasping
hand is simulated dynamically, because that is where the force control acts.
"""

from __future__ import annotations


import numpy as np

from dextele.capture.pipeline import Packet, Stage
from dextele.errors import InputError


class GraspSetupError(InputError):
    """The robot, object or policy cannot form a grasp session."""


def inspire_actuator_indices(robot, side: str = "right") -> np.ndarray:
    """Indices into ``q`` [N] of the robot's ``side`` hand joints, in the Inspire actuator order.

    Raises:
        GraspSetupError: the robot has no Inspire hand on that side.
    """
    from dextele.robot.parts import inspire_hand as ih

    names = robot.descriptor.actuated_joints
    hand = set(robot.descriptor.hand_joints(side))
    out = []
    for joint in ih.actuated_joints(side):
        match = [i for i, n in enumerate(names) if n in hand and (n == joint or n.endswith("_" + joint) or n.endswith(joint))]
        if len(match) != 1:
            raise GraspSetupError(
                f"robot {robot.name}: hands.{side}.joints: no joint matching the Inspire actuator {joint!r} "
                f"(got {sorted(hand) or 'no hand'}); grasp policies drive an Inspire hand")
        out.append(match[0])
    return np.asarray(out)


class GraspStage(Stage):
    """``q_retarget`` -> ``q_command`` with the right hand under the grasp policy on a simulated hand.

    Args:
        robot: The robot (needs an Inspire right hand).
        policy_name: Grasp policy (kind ``grasp_policy``).
        vlm_name: VLM backend (kind ``vlm_backend``; None: the registry default).
        object_name: Catalog object (None: the catalog's first).
        fps: Frame rate of the loop [1/s]; the hand is simulated for ``1 / fps`` per frame.
        render_wh: Size of the grasp camera frames kept for the video (None: no frames).
    """

    name = "grasp"

    def __init__(self, robot, policy_name: str, vlm_name: str | None, object_name: str | None, fps: float,
                 render_wh: tuple[int, int] | None = None):
        from dextele.grasp.objects import load_catalog
        from dextele.plugins import default, get_registry

        self.robot = robot
        self.index = inspire_actuator_indices(robot, "right")
        registry = get_registry()
        self.policy_cls = registry.get("grasp_policy", policy_name).value
        self.policy_name = policy_name
        self.vlm_name = vlm_name or default("vlm_backend")
        self.vlm_cls = registry.get("vlm_backend", self.vlm_name).value
        catalog = load_catalog()
        self.obj = catalog.get(object_name or catalog.names()[0])
        self.fps = float(fps)
        self.render_wh = render_wh
        self.events: dict = {}

    def open(self) -> None:
        from dextele.grasp import sim as hand_sim
        from dextele.grasp.safety import SafetyFilter

        self.sim = hand_sim.HandSim(self.obj)
        self.steps_per_frame = max(1, int(round(1.0 / (self.fps * hand_sim.TIMESTEP_S))))
        self.hand = hand_sim.hand_spec(dt=1.0 / self.fps)
        self.policy = self.policy_cls(self.hand)
        self.safety = SafetyFilter(self.hand)
        self.safety.reset(np.zeros(6))
        self.vlm = self.vlm_cls()
        self.engaged = False
        self.true_forces: list[np.ndarray] = []  # [steps, 6] true finger forces of every physics step [g]
        self.last_prior = np.zeros(6)
        self.verdict: dict = {}

    def process(self, packet: Packet) -> Packet:
        from dextele.grasp.policy import target_vector
        from dextele.vlm.base import GraspContext
        from dextele.vlm.fallback import ask_with_fallback

        q = packet.data["q_retarget"].copy()
        prior = self.hand.clip(q[self.index])
        theta2, force = self.sim.read()
        if not self.engaged and self.sim.contacts().any():
            estimate = ask_with_fallback(self.vlm, self.sim.render(), GraspContext(object_hint=self.obj.label))
            target = self.safety.clamp_target(estimate.force_g)
            self.policy.reset(target_vector(target))
            self.engaged = True
            self.events = {"first_contact_frame": packet.index, "vlm_category": estimate.category,
                           "target_force_g": target, "vlm_fallback": estimate.fallback}
        command = self.policy.step(prior, theta2, force) if self.engaged else prior
        command = self.safety.filter(command, theta2, force)
        self.last_prior = prior
        self.true_forces.append(self.sim.step(command, 0.0, self.steps_per_frame))
        q[self.index] = command
        measured = q.copy()
        theta2, force = self.sim.read()
        measured[self.index] = theta2
        packet.data.update(q_command=q, q_measured=measured, hand_force=force)
        if self.render_wh is not None:
            packet.data["grasp_image"] = self.sim.render(*self.render_wh)
        return packet

    def close(self) -> None:
        try:
            self.verdict = self.lift_test()
        finally:
            self.sim.close()

    def lift_test(self) -> dict:
        """Lift and hold after the session, and judge the grasp as ``dextele grasp sim`` does.

        Returns:
            ``{"verdict": "held" | "slipped" | "damaged" | "no contact", "held", "lifted", "slip_mm",
            "slip_limit_mm", "damaged", "peak_true_force_g", "damage_force_g", "success"}`` (forces [g]).
        """
        from dextele.grasp.policy import GRIP
        from dextele.grasp.trial import TrialConfig, lift_height, lift_outcome, peak_grip_force

        config = TrialConfig()
        lifted, slip_mm = False, float("nan")
        if self.engaged:
            start = self.sim.object_in_hand()
            dt = 1.0 / self.fps
            for k in range(int(round((config.lift_s + config.hold_s) * self.fps))):
                theta2, force = self.sim.read()
                finite = np.all(np.isfinite(theta2)) and np.all(np.isfinite(force))
                proposal = self.policy.step(self.last_prior, theta2, force) if finite else None
                command = self.safety.filter(proposal, theta2, force)
                lift = lift_height(config.lift_start_s + (k + 1) * dt, config)
                self.true_forces.append(self.sim.step(command, lift, self.steps_per_frame))
            slip_mm, lifted = lift_outcome(self.sim, start, config)
        peak = peak_grip_force(np.concatenate(self.true_forces) if self.true_forces else np.zeros((1, len(GRIP))),
                               config)
        damaged = peak > self.obj.damage_force_g
        held = bool(lifted and slip_mm < config.slip_mm)
        verdict = "no contact" if not self.engaged else "damaged" if damaged else "held" if held else "slipped"
        return {"verdict": verdict, "held": held, "lifted": lifted, "slip_mm": slip_mm,
                "slip_limit_mm": config.slip_mm, "damaged": bool(damaged), "peak_true_force_g": peak,
                "damage_force_g": float(self.obj.damage_force_g), "success": bool(held and not damaged)}


class RobotSceneStage(Stage):
    """Poses the robot in MuJoCo at ``q_command`` (or ``q_retarget``); renders frames for a video.

    Args:
        robot: The robot.
        video_out: Video file written by :meth:`finish` (None: no rendering).
        fps: Frame rate of the video [1/s].
        width, height: Frame size [px].
    """

    name = "robot"

    def __init__(self, robot, video_out: str | None, fps: float, width: int = 320, height: int = 240):
        self.robot, self.video_out, self.fps = robot, video_out, float(fps)
        self.width, self.height = width, height
        self.frames: list[np.ndarray] = []

    def open(self) -> None:
        from dextele.capture.scene import RobotScene

        self.scene = RobotScene(self.robot, width=self.width, height=self.height)

    def process(self, packet: Packet) -> Packet:
        q = packet.data.get("q_command", packet.data["q_retarget"])
        self.scene.set_q(q)
        if self.video_out:
            image = self.scene.render()
            extra = packet.data.pop("grasp_image", None)
            if extra is not None:
                image = np.concatenate([image, extra], axis=1)
            self.frames.append(image)
        return packet

    def close(self) -> None:
        self.scene.close()

    def finish(self) -> None:
        """Write the video (atomically) when one was asked for."""
        if self.video_out and self.frames:
            write_video(self.video_out, self.frames, self.fps)


def write_video(path, frames: list[np.ndarray], fps: float) -> None:
    """Write RGB frames [H, W, 3] uint8 atomically as ``.mp4`` or ``.gif`` (the writer of ``dextele render``)."""
    from dextele.capture.render import video_writer
    from dextele.io import atomic_path

    with atomic_path(path) as tmp, video_writer(tmp, fps) as writer:
        for frame in frames:
            writer.append_data(frame)


def make_robot_stages(robot, fps: float, grasp_policy: str | None, vlm: str | None, object_name: str | None,
                      video_out: str | None) -> list[Stage]:
    """The stages after retargeting: the grasp stage (with a policy) and the robot scene."""
    stages: list[Stage] = []
    if grasp_policy:
        stages.append(GraspStage(robot, grasp_policy, vlm, object_name, fps,
                                 render_wh=(320, 240) if video_out else None))
    stages.append(RobotSceneStage(robot, video_out, fps))
    return stages

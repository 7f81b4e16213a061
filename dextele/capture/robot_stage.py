"""The robot end of the live loop: both of the robot's own hands grasp in one MuJoCo scene; the session video.

* :class:`GraspStage` (with ``--grasp-policy``): the whole robot in MuJoCo with a table and a catalog object
  in front of each hand (:class:`dextele.grasp.robot_scene.RobotGraspScene`). The arms' joints are position
  servos tracking the limited command; each hand runs :class:`dextele.grasp.hand_control.HandGrasp`: the
  operator's hand command passes through until a finger reads contact, then the VLM backend is asked for
  the target force from that hand's camera image and the grasp policy drives the hand, under
  :class:`dextele.grasp.safety.SafetyFilter`, until the operator opens the hand. The measured joints, each
  hand's readings and the grasp events go into the packet (``q_measured``, ``hands``, ``events``,
  ``hand_force`` = the right hand's readings). When the session ends each hand gets its verdict
  (:class:`~dextele.grasp.hand_control.GraspVerdict`: held, slipped, damaged, placed), judged on what the
  operator did: a lift with the object in the hand.
* :class:`RobotSceneStage`: with ``--video-out`` (or a recording) a frame of the scene per packet
  (``scene_image``): the grasp scene as simulated when a policy runs, else the robot posed at the command
  in a kinematic :class:`dextele.capture.scene.RobotScene`; the video is written when the run ends.

The objects stand where :func:`dextele.grasp.robot_scene.plan_grasp` puts them for each hand, within the
arm's reach; the scripted session (``dextele teleop --scripted``, :mod:`dextele.grasp.scripted`) reaches
exactly there, an operator has to.
"""

from __future__ import annotations


import numpy as np

from dextele.capture.pipeline import Packet, Stage
from dextele.grasp.robot_scene import SIDES, grasp_hands, hand_actuator_indices


class GraspStage(Stage):
    """``q_retarget`` -> ``q_command``: the robot's hands under the grasp policy, in the robot's own scene.

    Args:
        robot: The robot (its robot.yaml declares both hands and a ``hand_model``).
        policy_name: Grasp policy (kind ``grasp_policy``).
        vlm_name: VLM backend (kind ``vlm_backend``; None: the registry default).
        object_name: Catalog object in front of each grasping hand (None: the catalog's first).
        fps: Frame rate of the loop [1/s]; the scene is simulated for ``1 / fps`` per frame.
        sides: The hands that grasp (each gets a table and a copy of the object).
        render: Put a frame of the scene in every packet (``scene_image``).
    """

    name = "grasp"

    def __init__(self, robot, policy_name: str, vlm_name: str | None, object_name: str | None, fps: float,
                 sides=SIDES, render: bool = False):
        from dextele.grasp.objects import load_catalog
        from dextele.plugins import get_registry

        self.robot = robot
        self.sides = tuple(s for s in SIDES if s in sides)
        self.grasp_hands = grasp_hands(robot)
        self.index = {side: hand_actuator_indices(h) for side, h in self.grasp_hands.items()}
        self.registry = get_registry()
        self.registry.plugin_class("grasp_policy", policy_name)   # an unknown or unfit policy fails here
        self.policy_name = policy_name
        self.vlm_name = vlm_name
        self.catalog = load_catalog()
        self.obj = self.catalog.get(object_name or self.catalog.names()[0])
        self.fps = float(fps)
        self.render = render
        self.verdicts: dict[str, dict] = {}

    def open(self) -> None:
        from dextele.grasp.hand_control import HandGrasp
        from dextele.grasp.robot_scene import RobotGraspScene, physics_steps
        from dextele.vlm.config import make_backend

        self.scene = RobotGraspScene(self.robot, {side: self.obj for side in self.sides})
        self.scene.frame_camera()
        self.steps_per_frame = physics_steps(self.fps)
        vlm = make_backend(self.vlm_name)
        object_id = self.catalog.id_of(self.obj.label)
        self.hands = {side: HandGrasp(self.scene, side, self.registry.create(
            "grasp_policy", self.policy_name, hand=self.grasp_hands[side].spec(dt=1.0 / self.fps)), vlm,
            object_id=object_id)
            for side in self.sides}
        self._events_seen = {side: 0 for side in self.sides}
        self.verdicts = {}

    def process(self, packet: Packet) -> Packet:
        q = packet.data["q_retarget"].copy()
        for side, hand in self.hands.items():
            q[self.index[side]] = hand.command(q[self.index[side]], packet.index)
        forces = self.scene.step(q, self.steps_per_frame)
        hands, events = {}, []
        for side, hand in self.hands.items():
            hand.observe(forces[side])
            theta, force = self.scene.read(side)
            hands[side] = {"force": force, "theta": theta, "command": q[self.index[side]].copy(),
                           "contact": self.scene.contacts(side), "engaged": hand.engaged,
                           "target_force_g": hand.verdict.target_force_g}
            new = hand.verdict.events[self._events_seen[side]:]
            events += new
            self._events_seen[side] = len(hand.verdict.events)
        packet.data.update(q_command=q, q_measured=self.scene.q(), hands=hands, events=events)
        if "right" in hands:
            packet.data["hand_force"] = hands["right"]["force"]
        if self.render:
            packet.data["scene_image"] = self.scene.render()
        return packet

    def close(self) -> None:
        try:
            self.verdicts = {side: hand.finish().summary() for side, hand in self.hands.items()}
        finally:
            self.scene.close()

    def report(self) -> dict:
        """The session's grasp: object, policy and each hand's verdict."""
        return {"object": self.obj.label, "policy": self.policy_name, "hands": self.verdicts}


class RobotSceneStage(Stage):
    """Poses the robot in MuJoCo at ``q_command`` (or ``q_retarget``); renders frames for a video.

    Args:
        robot: The robot.
        video_out: Video file written by :meth:`finish` (None: no video).
        fps: Frame rate of the video [1/s].
        width, height: Frame size [px].
        posed_by_grasp: A :class:`GraspStage` before this one simulates and renders the scene
            (``scene_image``); this stage only keeps its frames.
        render: Put a frame in every packet (``scene_image``) even without a video (a recording needs it).
    """

    name = "robot"

    def __init__(self, robot, video_out: str | None, fps: float, width: int = 320, height: int = 240,
                 posed_by_grasp: bool = False, render: bool = False):
        self.robot, self.video_out, self.fps = robot, video_out, float(fps)
        self.width, self.height = width, height
        self.posed_by_grasp, self.render = posed_by_grasp, render
        self.frames: list[np.ndarray] = []

    def open(self) -> None:
        from dextele.capture.scene import RobotScene

        self.scene = None if self.posed_by_grasp else RobotScene(self.robot, width=self.width, height=self.height)

    def process(self, packet: Packet) -> Packet:
        if self.scene is not None:
            self.scene.set_q(packet.data.get("q_command", packet.data["q_retarget"]))
            if self.video_out or self.render:
                packet.data["scene_image"] = self.scene.render()
        if self.video_out and "scene_image" in packet.data:
            self.frames.append(packet.data["scene_image"])
        return packet

    def close(self) -> None:
        if self.scene is not None:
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
                      video_out: str | None, sides=SIDES, render: bool = False) -> list[Stage]:
    """The stages after retargeting: the grasp stage (with a policy) and the robot scene.

    ``sides`` are the hands that grasp; ``render`` puts a scene frame in every packet (for a recording).
    """
    stages: list[Stage] = []
    render = bool(render or video_out)
    if grasp_policy:
        stages.append(GraspStage(robot, grasp_policy, vlm, object_name, fps, sides=sides, render=render))
    stages.append(RobotSceneStage(robot, video_out, fps, posed_by_grasp=bool(grasp_policy), render=render))
    return stages

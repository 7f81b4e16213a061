"""The scene camera of a recorded session: the robot posed at the command, rendered every frame."""

from __future__ import annotations

import numpy as np

from dextele.capture.pipeline import Packet, Stage


class SceneCameraStage(Stage):
    """Adds ``data["scene_image"]`` [H, W, 3] uint8: the robot in MuJoCo at ``q_command`` (or ``q_retarget``),
    seen by :class:`dextele.capture.scene.RobotScene`'s default camera (the view of ``teleop --video-out``).

    A packet that already carries a ``scene_image`` (a robot stage that renders one) passes unchanged.

    Args:
        robot: The robot.
        width, height: Frame size [px] (even, for the yuv420p video).
    """

    name = "camera"

    def __init__(self, robot, width: int = 320, height: int = 240):
        self.robot, self.width, self.height = robot, width, height

    def open(self) -> None:
        from dextele.capture.scene import RobotScene

        self.scene = RobotScene(self.robot, width=self.width, height=self.height)

    def process(self, packet: Packet) -> Packet:
        data = packet.data
        if "scene_image" not in data:
            self.scene.set_q(np.asarray(data.get("q_command", data["q_retarget"])))
            data["scene_image"] = self.scene.render()
        return packet

    def close(self) -> None:
        self.scene.close()

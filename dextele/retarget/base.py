"""The retargeting method contract shared by SAG-GCN and the baselines (``--method``)."""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import numpy as np

from dextele.robot import Robot


class Retargeter(abc.ABC):
    """Maps human motion onto a robot's actuated joints.

    Subclasses implement :meth:`retarget` (a whole clip) and :meth:`step` (one frame, for live use) and
    are registered through the ``dextele_retarget_methods`` hook. The framework builds every method with
    ``get_registry().create("retarget_method", name, robot=..., checkpoint=..., **options)`` (through
    :func:`dextele.retarget.api.make_retargeter`), which calls :meth:`from_options`: the constructor receives
    the robot positionally, ``checkpoint=`` only when the method sets :attr:`uses_checkpoint`, and the
    method's own keyword options, which it validates itself (raising
    :class:`~dextele.errors.RetargetError` that names an unknown one).

    Attributes:
        name: The name users select the method by (``--method``).
        uses_checkpoint: True for a learned method: its constructor takes ``checkpoint`` (a model file;
            None: the one the robot ships for the method in its ``robot.yaml`` ``checkpoints:``, if any).
        lag: Frames between the frame :meth:`step` is given and the frame its command is for (0: the same
            frame). A method that looks ahead (SAG-GCN's ``lookahead``) returns a row of NaN ("no command
            yet": a limiter holds) for the first ``lag`` frames of a stream, then the command of frame
            ``t - lag`` at each step; :meth:`flush` gives the last ``lag`` frames' commands at its end.
        looks_ahead: True for a method that takes the option ``lookahead`` (frames; its :attr:`lag`), which
            ``eval --lookahead`` and ``teleop --lookahead`` set.
    """

    name: str = ""
    uses_checkpoint: ClassVar[bool] = False
    looks_ahead: ClassVar[bool] = False
    lag: int = 0

    def __init__(self, robot: Robot, **options):
        self.robot = robot
        self.options = options

    @classmethod
    def from_options(cls, *, robot: Robot, checkpoint: Any = None, **options: Any) -> "Retargeter":
        """The options contract of a retargeting method: what :meth:`dextele.plugins.Registry.create` passes.

        Args:
            robot: The :class:`~dextele.robot.Robot` to retarget onto; the method returns joint angles [rad]
                in its ``descriptor.actuated_joints`` order.
            checkpoint: A model checkpoint file (``dextele train``), or what the method documents (the learned
                methods take ``False`` for "untrained"); None: the method's default. Given to the constructor
                as ``checkpoint=`` only when :attr:`uses_checkpoint` is set (and it is not None).
            **options: The method's own keyword options (e.g. ``ik``'s ``restarts``), passed on as they are.

        Returns:
            ``cls(robot, **options)`` (with ``checkpoint=`` for a learned method).

        Raises:
            PluginError: ``robot`` is not a :class:`~dextele.robot.Robot`.
            RetargetError: an option the method does not have (the method's own check).
        """
        from dextele.errors import PluginError

        if not isinstance(robot, Robot):
            raise PluginError(f"retarget method {cls.name!r}: option robot: {type(robot).__name__}; expected a "
                              f"dextele.robot.Robot")
        if cls.uses_checkpoint and checkpoint is not None:
            options["checkpoint"] = checkpoint
        return cls(robot, **options)

    @abc.abstractmethod
    def retarget(self, motion) -> np.ndarray:
        """Retarget a whole clip offline.

        Args:
            motion: A :class:`dextele.motion.Motion`.

        Returns:
            q [T, N] in the robot's :attr:`~dextele.robot.RobotDescriptor.actuated_joints` order,
            within the joint limits.
        """

    @abc.abstractmethod
    def step(self, frame) -> np.ndarray:
        """Retarget one frame in a live stream (warm-started from the previous call).

        Args:
            frame: A one-frame :class:`dextele.motion.Motion` (T = 1).

        Returns:
            q [N].
        """

    def flush(self) -> np.ndarray:
        """The commands [k, N] of the frames a stream's last :meth:`step` calls are still waiting on (``k =
        lag``, or fewer in a shorter stream), in order, at its end; the default (``lag`` 0): none."""
        return np.empty((0, len(self.robot.joint_names)))

    def warm_up(self) -> None:
        """Do now the one-time set-up that the first :meth:`step` would otherwise pay for (tracing a network,
        loading compiled code), leaving no streaming state behind. The live loop calls it before its source
        starts, so that the set-up does not stall the first frames of a session (and drop those behind them).
        The default does nothing."""

    def reset(self) -> None:
        """Forget streaming state (the next :meth:`step` starts cold)."""


def lag_of(method) -> int:
    """The :attr:`Retargeter.lag` of any streaming method (0 for one that does not say: a third party's
    object with ``step`` and ``reset`` only)."""
    return int(getattr(method, "lag", 0) or 0)

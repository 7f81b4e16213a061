"""The Python API: what a script needs to retarget human motion onto a robot, in one import.

Every name here is also an attribute of the package (``import dextele; dextele.load_robot("yumi")``), loaded
on first use so that ``import dextele`` stays light::

    import dextele

    robot = dextele.load_robot("yumi")                    # a registered name, or a robot folder
    motion = dextele.load_motion(dextele.SAMPLE_MOTION)   # any format `dextele motion convert` reads
    rt = dextele.make_retargeter("sag-gcn", robot)        # motion limiter on
    for t in range(motion.T):                             # live: one frame at a time
        q_t = rt.step(motion.frame(t))                    # [N] command, in robot.joint_names order
    traj = dextele.retarget_motion(motion, robot, "sag-gcn")   # offline: a whole clip + its metrics
    traj.save("traj.npz")

The command line is built on the same functions (``dextele retarget`` is :func:`retarget_motion` plus a
print-out), so a script and the CLI give the same trajectories.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dextele.motion.format import Motion, save_motion
from dextele.robot import Robot, load_robot
from dextele.retarget.api import make_retargeter, trainable_methods
from dextele.trajectory import Trajectory, load_trajectory

SAMPLE_MOTION = Path(__file__).resolve().parent / "data" / "sample_motion.npz"
"""The bundled 5 s synthetic clip (``dextele motion synth --seconds 5 --fps 30 --seed 11``), motion v1."""

__all__ = ["SAMPLE_MOTION", "Motion", "Robot", "Trajectory", "evaluate", "load_motion", "load_robot",
           "load_trajectory", "make_retargeter", "retarget_motion", "save_motion", "synthesize",
           "trainable_methods"]


def load_motion(path: os.PathLike | str, condition: bool = True) -> Motion:
    """One human motion clip from a file of any readable format.

    Args:
        path: A DexTele motion v1 ``.npz``, or a file :func:`dextele.motion.readers.read_any` reads
            (MediaPipe landmarks ``.npz``, BVH, Sign HDF5 with one clip, hand-joint and DexYCB pickles).
        condition: Input-condition a motion v1 clip (palm-frame flips, outlier keypoints, short gaps;
            :func:`dextele.motion.conditioning.condition_motion`), as every command does; the readers of
            other layouts condition what they convert.

    Raises:
        MotionError: the file is missing, malformed, or holds more than one clip (then read it with
            ``dextele.motion.readers.read_any``, which returns ``{name: Motion}``).
    """
    from dextele.errors import MotionError
    from dextele.retarget.runner import load_clips

    clips = load_clips([path], condition=condition)
    if len(clips) != 1:
        raise MotionError(f"{path}: holds {len(clips)} clips; expected one (dextele.motion.readers.read_any "
                          f"returns them all)")
    return clips[0][1]


def synthesize(seconds: float = 10.0, fps: float = 30.0, seed: int = 0, **options) -> Motion:
    """A synthetic human clip (``dextele motion synth``): reaching, waving, grasping, both arms and hands."""
    from dextele.motion.synth import synthesize as _synthesize

    return _synthesize(seconds=seconds, fps=fps, seed=seed, **options)


def evaluate(motion: Motion, robot: Robot, q: np.ndarray, unlimited: np.ndarray | None = None) -> dict:
    """The paper's metrics of a trajectory against the human clip, and the motion-safety figures.

    Args:
        motion: The human clip (T frames).
        robot: The robot ``q`` commands.
        q: [T, N] joint commands, in ``robot.joint_names`` order.
        unlimited: [T, N] the method's output before the motion limiter (``rt.last_unlimited`` after an
            offline ``retarget``), for the safety figures of the raw output; None: those are of ``q``.

    Returns:
        ``{"mpjpe": m, "quat": rad, "ve": m/s, "ae": m/s², "finger": {finger: rad}, "frames": T,
        "safety": {...}}`` (docs/formats.md, "Retargeted trajectory"; docs/retargeting.md, "Motion limiter").
    """
    from dextele.retarget.runner import trajectory_metrics

    return trajectory_metrics(motion, robot, np.asarray(q, dtype=float), unlimited)


def retarget_motion(motion: Motion, robot: Robot | str, method: str | None = None, stream: bool = False,
                    limit: bool = True, checkpoint: os.PathLike | str | None = None, **options) -> Trajectory:
    """Retarget a clip onto a robot and score it: what ``dextele retarget`` writes.

    Args:
        motion: The human clip.
        robot: A :class:`Robot` or a registered name / robot folder.
        method: Registered retargeting method (``sag-gcn``, ``ik``, ``nlo``, a plugin's; None: registry.yaml's
            ``defaults.retarget_method``).
        stream: Frame by frame with ``step()`` (the live path) instead of the offline ``retarget()``.
        limit: The motion limiter (on by default; off is for research only).
        checkpoint: Model checkpoint of a learned method (None: the one the robot ships in its ``robot.yaml``
            ``checkpoints:``, if any).
        options: The method's own options.

    Returns:
        The :class:`Trajectory` (``q`` [T, N], ``metrics`` as :func:`evaluate`), ready to ``save``.
    """
    from dextele.plugins import default
    from dextele.retarget.runner import run_method

    method = method or default("retarget_method")
    robot = load_robot(robot) if isinstance(robot, (str, os.PathLike)) else robot
    rt = make_retargeter(method, robot, checkpoint, limit=limit, **options)
    q, unlimited = run_method(rt, motion, stream)
    return Trajectory(robot=robot.name, method=method, fps=float(motion.fps), joint_names=list(robot.joint_names),
                      q=q, metrics=evaluate(motion, robot, q, unlimited))

"""The retargeted trajectory file (docs/formats.md, "Retargeted trajectory"): ``robot`` (str), ``method`` (str), ``fps``,
``joint_names`` [N] (actuated joints), ``q`` [T, N] [rad | m] in that order, ``metrics`` (JSON string).

One reader (:func:`load_trajectory`, strict: each problem is one line naming the file and the key) and one
writer (:meth:`Trajectory.save`, atomic) serve every command that produces or consumes trajectories.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dextele.errors import InputError
from dextele.io import atomic_savez, loads_json, read_npz


class TrajectoryError(InputError):
    """A trajectory file does not meet its format (docs/formats.md, "Retargeted trajectory")."""


@dataclass
class Trajectory:
    """A retargeted trajectory.

    Attributes:
        robot: Robot name.
        method: Retargeting method.
        fps: Frame rate [Hz].
        joint_names: [N] actuated joints, the columns of ``q``.
        q: [T, N] joint values [rad | m].
        metrics: Metrics stored with it.
        extra: Further arrays stored beside the contract's keys (e.g. a teleop session's timings).
    """

    robot: str
    method: str
    fps: float
    joint_names: list[str]
    q: np.ndarray
    metrics: dict = field(default_factory=dict)
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def T(self) -> int:
        """Number of frames."""
        return int(self.q.shape[0])

    def save(self, path: os.PathLike | str) -> None:
        """Write the trajectory file atomically."""
        atomic_savez(path, robot=np.array(self.robot), method=np.array(self.method), fps=np.array(float(self.fps)),
                     joint_names=np.array(self.joint_names), q=np.asarray(self.q, dtype=float),
                     metrics=np.array(json.dumps(_json_safe(self.metrics), allow_nan=False)), **self.extra)


def load_trajectory(path: os.PathLike | str) -> Trajectory:
    """Read and check a trajectory file.

    Raises:
        TrajectoryError: one line naming the file, the field and the problem.
    """
    path = Path(path)
    data = read_npz(path, TrajectoryError, "a trajectory file with robot, method, fps, joint_names, q, metrics")
    if not data:
        raise TrajectoryError(f"{path}: not an .npz archive; expected a trajectory file")
    for key in ("robot", "fps", "joint_names", "q"):
        if key not in data:
            raise TrajectoryError(f"{path}: {key}: missing; expected keys robot, method, fps, joint_names, q, metrics "
                                  f"(found {', '.join(sorted(data)) or 'none'})")

    def text(key: str, default: str | None = None) -> str:
        if key not in data:
            return default
        value = data[key]
        if value.ndim != 0 or value.dtype.kind not in "US":
            raise TrajectoryError(f"{path}: {key}: expected a string, got an array of shape {value.shape} "
                                  f"and dtype {value.dtype}")
        return str(value)

    fps = data["fps"]
    if fps.ndim != 0 or fps.dtype.kind not in "iuf" or not np.isfinite(fps) or float(fps) <= 0:
        raise TrajectoryError(f"{path}: fps: {fps!r} is not a positive number; expected frames per second")
    names = data["joint_names"]
    if names.ndim != 1 or names.dtype.kind not in "US" or len(names) == 0:
        raise TrajectoryError(f"{path}: joint_names: expected a non-empty [N] string array, got shape {names.shape} "
                              f"and dtype {names.dtype}")
    q = data["q"]
    if q.dtype.kind not in "iuf" or q.ndim != 2 or q.shape[1] != len(names) or q.shape[0] == 0:
        raise TrajectoryError(f"{path}: q: shape {q.shape} (dtype {q.dtype}); expected a numeric [T, {len(names)}] "
                              f"array with T >= 1, one column per joint_names entry")
    bad = ~np.isfinite(q)
    if bad.any():
        t, j = np.argwhere(bad)[0]
        raise TrajectoryError(f"{path}: q: non-finite value {q[t, j]} at frame {t}, joint {names[j]!r}; "
                              f"expected finite joint values")
    metrics_text = text("metrics", "{}")
    metrics = loads_json(metrics_text, TrajectoryError, f"{path}: metrics") if metrics_text else {}
    return Trajectory(robot=text("robot"), method=text("method", "") or "", fps=float(fps),
                      joint_names=[str(n) for n in names], q=q.astype(float), metrics=metrics)


def _json_safe(value):
    """``value`` with NaN/inf (a metric with no valid frame) as None, so the JSON is standard."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value

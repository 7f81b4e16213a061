"""DexTele: dual-arm dexterous teleoperation.

Public entry points:

* The Python API (:mod:`dextele.api`, its names also attributes of this package, loaded on first use):
  ``load_robot``, ``load_motion``, ``make_retargeter``, ``retarget_motion``, ``evaluate``, ``Trajectory``...
* :data:`hookimpl` -- decorator for plugin hook implementations (plugins never import pluggy).
* :func:`dextele.plugins.get_registry` -- every loaded robot, grasp policy and VLM backend.
"""

import os
import sys

import pluggy

from dextele.errors import DexTeleError

__version__ = "0.1.0"

# MuJoCo (simulation, rendering) picks its OpenGL backend when first imported; on a Linux machine without a
# display only offscreen EGL works, so make that the default before anything imports mujoco.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

hookimpl = pluggy.HookimplMarker("dextele")
"""Marker for plugin hook implementations: ``@dextele.hookimpl``."""

_API = ("SAMPLE_MOTION", "Motion", "Robot", "Trajectory", "evaluate", "load_motion", "load_robot", "load_trajectory",
        "make_retargeter", "retarget_motion", "save_motion", "synthesize", "trainable_methods")

__all__ = ["DexTeleError", "__version__", "hookimpl", *_API]


def __getattr__(name: str):
    """The Python API's names, imported on first use (``import dextele`` loads no torch or Pinocchio)."""
    if name in _API:
        from dextele import api

        return getattr(api, name)
    raise AttributeError(f"module 'dextele' has no attribute {name!r}")

"""Every extension point of DexTele, one hook each.

Built-in plugins (listed in ``registry.yaml``) and third-party packages (entry-point group ``dextele``)
implement these hooks with :data:`dextele.hookimpl`. The framework calls each implementation once, when
the plugin registry is built, and records which plugin contributed what, so that
``dextele plugins`` can show the origin of every robot, policy, backend and method.

All hooks return a mapping or a sequence; an implementation that has nothing to add returns an empty one
(or does not implement the hook at all). Where a hook returns classes, a ``"module:qualname"`` string may
stand for the class: it is imported only when that plugin is used, which keeps ``dextele plugins`` and
``dextele robots list`` from importing heavy dependencies.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import pluggy

hookspec = pluggy.HookspecMarker("dextele")


# --------------------------------------------------------------------------------------------------
# Robots
# --------------------------------------------------------------------------------------------------
@hookspec
def dextele_robot_dirs() -> Sequence[Path]:
    """Robot folders this plugin provides.

    Returns:
        Folders, each holding a ``robot.yaml`` (and the URDF it names). The robot's name is the
        descriptor's ``name`` field. Two robots with the same name are an error naming both origins.
    """


# --------------------------------------------------------------------------------------------------
# Grasp policies
# --------------------------------------------------------------------------------------------------
@hookspec
def dextele_grasp_policies() -> Mapping[str, type]:
    """Grasp policies this plugin provides.

    Returns:
        ``{name: cls}`` where ``cls`` subclasses :class:`dextele.grasp.policy.GraspPolicy`
        (``reset(target_force)`` and ``step(theta1_prior, theta2, force) -> theta1``).
    """


# --------------------------------------------------------------------------------------------------
# VLM backends
# --------------------------------------------------------------------------------------------------
@hookspec
def dextele_vlm_backends() -> Mapping[str, type]:
    """Vision-language backends this plugin provides.

    Returns:
        ``{name: cls}`` where ``cls`` subclasses :class:`dextele.vlm.base.VLMBackend`
        (``ask(image, context) -> ForceEstimate``).
    """


# --------------------------------------------------------------------------------------------------
# Retargeting methods
# --------------------------------------------------------------------------------------------------
@hookspec
def dextele_retarget_methods() -> Mapping[str, type]:
    """Retargeting methods this plugin provides (``dextele retarget --method NAME``).

    Returns:
        ``{name: cls}`` where ``cls`` subclasses :class:`dextele.retarget.base.Retargeter`.
    """


# --------------------------------------------------------------------------------------------------
# Motion readers
# --------------------------------------------------------------------------------------------------
@hookspec
def dextele_motion_readers() -> Mapping[str, type]:
    """Readers of human-motion file formats this plugin provides (``--from NAME``, and found by extension).

    Returns:
        ``{name: cls}`` where ``cls`` subclasses :class:`dextele.motion.readers.MotionReader`: a class
        attribute ``suffixes`` (the file extensions it reads, lower case with the dot), optionally
        ``claims(path) -> bool`` (a cheap look at the file, for extensions several readers share), and
        ``read(path, fps=None, side="right") -> {clip name: Motion}`` (DexTele motion v1 in the torso frame,
        metres, NaN for a missing part-frame).
    """

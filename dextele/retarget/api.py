"""Building retargeters from the plugin registry: what the CLI, teleop, benchmarks and the Python API use."""

from __future__ import annotations

import warnings

import numpy as np


def make_retargeter(method: str, robot, checkpoint=None, limit: bool = True, start: np.ndarray | None = None,
                    **options):
    """An instance of the registered retargeting method ``method`` for ``robot``.

    Args:
        method: Registered method name (``sag-gcn``, ``ik``, ``nlo`` or a third party's).
        robot: The :class:`~dextele.robot.Robot`.
        checkpoint: Model checkpoint, given to a learned method only (one with
            :attr:`~dextele.retarget.base.Retargeter.uses_checkpoint`; None: the method's default).
        limit: Follow the method with the motion limiter (:mod:`dextele.retarget.limiter`), so every command
            respects the joints' position, velocity and acceleration limits. ``False`` is for research
            only: the commands may then be ones a real robot cannot follow.
        start: With ``limit``, the robot's command [N] before the first streaming ``step`` (e.g. its
            neutral pose); None: the first command is taken as it is.
        options: The method's own options, passed to its constructor.

    Returns:
        A :class:`~dextele.retarget.base.Retargeter` (a
        :class:`~dextele.retarget.limiter.LimitedRetargeter` with ``limit``).
    """
    from dextele.plugins import get_registry
    from dextele.retarget.limiter import LimitedRetargeter

    rt = get_registry().create("retarget_method", method, robot=robot, checkpoint=checkpoint, **options)
    if not limit:
        warnings.warn(f"{method}: the motion limiter is off (research only): commands may exceed {robot.name}'s "
                      f"joint velocity and acceleration limits", stacklevel=2)
        return rt
    return LimitedRetargeter(rt, start=start)


def trainable_methods() -> dict[str, type]:
    """Registered methods that ``dextele train`` can train: ``{name: class}`` of the
    :class:`~dextele.retarget.latent.LatentRetargeter` subclasses."""
    from dextele.plugins import get_registry
    from dextele.retarget.latent import LatentRetargeter

    reg = get_registry()
    out = {}
    for name in reg.names("retarget_method"):
        cls = reg.get("retarget_method", name).value
        if isinstance(cls, type) and issubclass(cls, LatentRetargeter):
            out[name] = cls
    return out


def trainable_method(name: str) -> type:
    """The class of the trainable method ``name`` (:func:`trainable_methods`); InputError otherwise."""
    from dextele.errors import InputError

    methods = trainable_methods()
    if name not in methods:
        raise InputError(f"--method: {name!r} is not a trainable method; expected one of {', '.join(methods)}")
    return methods[name]


def looks_ahead(name: str) -> bool:
    """Whether the registered method ``name`` takes the ``lookahead`` option
    (:attr:`~dextele.retarget.base.Retargeter.looks_ahead`)."""
    from dextele.plugins import get_registry

    return bool(getattr(get_registry().get("retarget_method", name).value, "looks_ahead", False))

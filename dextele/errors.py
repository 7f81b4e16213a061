"""The exception hierarchy. Every error DexTele raises on purpose derives from :class:`DexTeleError`.

Subclasses of :class:`InputError` mean "the user gave us something wrong" (a file, a field, a value);
the CLI prints them as one line and exits with status 2.
"""


class DexTeleError(Exception):
    """Root of all DexTele errors."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type name when the message is empty (for the
    one-line errors that wrap a library's exception)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class InputError(DexTeleError):
    """Bad user input: a file, field or value that does not meet its contract (CLI exit status 2)."""


class PluginError(InputError):
    """A plugin could not be loaded, or two plugins claim the same name."""


class DescriptorError(InputError):
    """A robot descriptor (``robot.yaml``) is invalid or disagrees with its URDF."""


class KinematicsError(DexTeleError):
    """A kinematic model could not be built or evaluated."""


class MotionError(InputError):
    """A human motion file does not meet the DexTele motion v1 contract."""


class RetargetError(DexTeleError):
    """Retargeting failed (model, checkpoint, optimisation)."""


class CheckpointError(InputError):
    """A checkpoint is unreadable or belongs to another robot or model."""


class GraspError(DexTeleError):
    """Grasp simulation or control failed."""


class VLMError(DexTeleError):
    """A vision-language backend failed or returned an unusable reply."""


class MissingExtraError(DexTeleError):
    """An optional dependency is not installed; the message names the extra to install."""


def require(module: str, extra: str):
    """Import an optional dependency or raise a :class:`MissingExtraError` naming the extra.

    Args:
        module: Importable module name, e.g. ``"mujoco"``.
        extra: The ``dextele[...]`` extra that provides it, e.g. ``"grasp"``.

    Returns:
        The imported module.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"{module} is not installed; install it with: pip install 'dextele[{extra}]'"
        ) from exc

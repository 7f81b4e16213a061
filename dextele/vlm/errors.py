"""Errors of the VLM subsystem.

:class:`VLMError` (a backend failed or its reply is unusable) is what callers catch to fall back to a safe
target; :class:`VLMInputError` is bad configuration or input (an unknown option, a missing image file) and
makes the CLI exit with status 2. :class:`APIKeyError` is both: a key that cannot be sent is bad input (exit
status 2), and a grasp that asks for a force falls back instead of stopping.
"""

from dextele.errors import InputError, VLMError


class VLMInputError(InputError):
    """Bad VLM configuration or input: an option, an image file, a catalog file."""


class APIKeyError(VLMInputError, VLMError):
    """The API key's environment variable holds a value that cannot be a key; the message never shows it."""


__all__ = ["APIKeyError", "VLMError", "VLMInputError"]

"""The VLM backend contract: an RGB image and the grasp context in, an object category and a target force out."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from dextele.vlm.errors import VLMInputError


@dataclass(frozen=True)
class GraspContext:
    """What the caller knows when it asks for a target force.

    Attributes:
        object_hint: A label for the object when the caller knows it (the simulator placed it; a user
            passed ``--object``), else None.
        force_range_g: (min, max) grip force the hand can apply [g]; replies are clamped into it.
        fallback_force_g: Conservative target used when the backend fails [g].
        extra: Free-form context (e.g. the task) passed into the prompt.
    """

    object_hint: Optional[str] = None
    force_range_g: tuple[float, float] = (10.0, 1000.0)
    fallback_force_g: float = 50.0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ForceEstimate:
    """A backend's answer.

    Attributes:
        category: Object category, e.g. ``"water bottle"``.
        force_g: Target grip force [g], within the context's range.
        confidence: 0..1, as reported by the backend (1.0 for the catalog).
        raw: The backend's raw reply text (never the API key).
        latency_s: Wall time of the call [s].
        fallback: True when this is the configured safe target because the backend failed.
        note: Why a fallback or clamp happened (empty otherwise).
    """

    category: str
    force_g: float
    confidence: float = 1.0
    raw: str = ""
    latency_s: float = 0.0
    fallback: bool = False
    note: str = ""

    def as_json(self) -> dict[str, Any]:
        """JSON-ready dict of every field."""
        return {
            "category": self.category, "force_g": self.force_g, "confidence": self.confidence,
            "raw": self.raw, "latency_s": self.latency_s, "fallback": self.fallback, "note": self.note,
        }


class BackendOptions(BaseModel):
    """Options of a backend; subclasses add fields. Unknown keys are an error (a typo never passes)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hidden_values: ClassVar[frozenset[str]] = frozenset()
    """Options whose bad values are not echoed in errors (a key pasted where its variable's NAME belongs)."""


class VLMBackend(abc.ABC):
    """A vision-language backend.

    Subclasses implement :meth:`ask` and are registered through the ``dextele_vlm_backends`` hook. The
    framework builds every backend with ``get_registry().create("vlm_backend", name, **options)`` (through
    :func:`dextele.vlm.config.make_backend`, which merges the options from ``registry.yaml``, environment
    variables and CLI flags), which calls :meth:`from_options`. A subclass declares its options as a
    :class:`BackendOptions` subclass in ``Options``; the constructor validates them into ``self.options``.

    Attributes:
        name: The name users select the backend by.
        does_vision: False for backends that never look at the image (the catalog).
        Options: The pydantic model of the keyword options.
    """

    name: str = ""
    does_vision: ClassVar[bool] = True
    Options: ClassVar[type[BackendOptions]] = BackendOptions

    def __init__(self, **options: Any):
        """Validate ``options`` against :attr:`Options` into ``self.options``.

        Raises:
            VLMInputError: an unknown option or a value of the wrong type, naming the option.
        """
        self.options = self.check_options(**options)

    @classmethod
    def from_options(cls, **options: Any) -> "VLMBackend":
        """The options contract of a VLM backend: what :meth:`dextele.plugins.Registry.create` passes.

        Args:
            **options: The backend's own options, the fields of its :attr:`Options` model (e.g.
                ``base_url``, ``model``, ``timeout_s`` [s]); none is required by the framework.

        Returns:
            ``cls(**options)``.

        Raises:
            VLMInputError: an option :attr:`Options` does not have or a value of the wrong type, naming the
                backend, the option and its options.
        """
        cls.check_options(**options)
        return cls(**options)

    @classmethod
    def check_options(cls, **options: Any) -> BackendOptions:
        """Validate ``options`` against :attr:`Options`.

        Returns:
            The validated options.

        Raises:
            VLMInputError: an unknown option or a value of the wrong type, naming the option and value.
        """
        try:
            return cls.Options(**options)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(part) for part in first["loc"]) or "(options)"
            value = "(value hidden)" if where in cls.Options.hidden_values else repr(first.get("input"))
            known = ", ".join(cls.Options.model_fields) or "(none)"
            raise VLMInputError(
                f"vlm backend {cls.name!r}: option {where}: {value}: {first['msg']}; its options: {known}"
            ) from None

    @abc.abstractmethod
    def ask(self, image: np.ndarray, context: GraspContext) -> ForceEstimate:
        """Name the object in ``image`` and give a target grip force.

        Args:
            image: [H, W, 3] uint8 RGB.
            context: What the caller knows.

        Returns:
            The estimate.

        Raises:
            VLMError: the backend failed or its reply is unusable (the caller falls back).
        """

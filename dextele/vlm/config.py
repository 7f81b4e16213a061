"""Choosing a backend and its options: CLI flags > environment > ``registry.yaml`` > the backend's defaults.

* The backend name: the ``name`` argument (``--backend``), else ``DEXTELE_VLM_BACKEND``, else
  ``defaults.vlm_backend`` in ``registry.yaml``.
* Each option ``opt`` of that backend's :attr:`~dextele.vlm.base.VLMBackend.Options`: a keyword override
  (a CLI flag; None means "not given"), else ``DEXTELE_VLM_<OPT>`` (``DEXTELE_VLM_BASE_URL``,
  ``DEXTELE_VLM_MODEL``, ``DEXTELE_VLM_API_KEY_ENV``, ``DEXTELE_VLM_TIMEOUT_S``, ``DEXTELE_VLM_RETRIES``,
  ...), else ``vlm.backends.<name>.<opt>`` in ``registry.yaml``, else the default in ``Options``.

Environment variables only set options the chosen backend has (``DEXTELE_VLM_MODEL`` does not trouble
the catalog); a flag or registry entry the backend does not have is an error naming it.
"""

from __future__ import annotations

import json
import os
import typing
from typing import Any, Optional

from dextele.errors import PluginError
from dextele.plugins import default, get_registry, read_registry
from dextele.vlm.base import VLMBackend
from dextele.vlm.errors import VLMInputError

BACKEND_ENV = "DEXTELE_VLM_BACKEND"
OPTION_ENV_PREFIX = "DEXTELE_VLM_"


def option_env_name(option: str) -> str:
    """The environment variable of one option, e.g. ``base_url`` -> ``DEXTELE_VLM_BASE_URL``."""
    return OPTION_ENV_PREFIX + option.upper()


def backend_name(name: Optional[str] = None) -> str:
    """The backend to use: ``name``, else ``DEXTELE_VLM_BACKEND``, else ``defaults.vlm_backend``.

    Raises:
        PluginError: none of them names a backend.
    """
    chosen = name or os.environ.get(BACKEND_ENV) or default("vlm_backend")
    if not chosen:
        raise PluginError(f"no VLM backend named: registry.yaml has no defaults.vlm_backend; expected --vlm/--backend "
                          f"NAME or {BACKEND_ENV}")
    return chosen


def backend_class(name: str) -> type[VLMBackend]:
    """The registered class of a backend.

    Raises:
        PluginError: no backend of that name (listing the available ones), or a class that does not subclass
            :class:`~dextele.vlm.base.VLMBackend`.
    """
    return get_registry().plugin_class("vlm_backend", name)


def registry_options(name: str) -> dict[str, Any]:
    """``vlm.backends.<name>`` of ``registry.yaml`` (empty when absent)."""
    section = read_registry().get("vlm") or {}
    if not isinstance(section, dict):
        raise VLMInputError(f"registry.yaml: vlm: {section!r}: expected a mapping")
    backends = section.get("backends") or {}
    options = backends.get(name) or {}
    if not isinstance(options, dict):
        raise VLMInputError(f"registry.yaml: vlm.backends.{name}: {options!r}: expected a mapping of options")
    return dict(options)


def _is_mapping_field(cls: type[VLMBackend], option: str) -> bool:
    annotation = cls.Options.model_fields[option].annotation
    return annotation is dict or typing.get_origin(annotation) is dict


def env_options(cls: type[VLMBackend]) -> dict[str, Any]:
    """Options of ``cls`` set through ``DEXTELE_VLM_<OPT>`` (mapping options are read as JSON).

    Raises:
        VLMInputError: a mapping option whose variable is not a JSON object.
    """
    found: dict[str, Any] = {}
    for option in cls.Options.model_fields:
        var = option_env_name(option)
        value = os.environ.get(var)
        if value is None or value == "":
            continue
        if _is_mapping_field(cls, option):
            try:
                value = json.loads(value)
            except ValueError:
                raise VLMInputError(f"${var}: {value!r}: expected a JSON object") from None
        found[option] = value
    return found


def _validated(cls: type[VLMBackend], options: dict[str, Any], where: str) -> None:
    try:
        cls.check_options(**options)
    except VLMInputError as exc:
        raise VLMInputError(f"{where}: {exc}") from None


def resolve_options(name: str, **overrides: Any) -> dict[str, Any]:
    """The merged options of backend ``name`` (flags > environment > registry.yaml; defaults left out).

    Args:
        name: The backend.
        **overrides: Options from CLI flags or code; None values are ignored.

    Returns:
        The options to construct the backend with.

    Raises:
        VLMInputError: an unknown option or a bad value, naming where it came from.
    """
    cls = backend_class(name)
    from_env = env_options(cls)
    layers = [
        (registry_options(name), f"registry.yaml: vlm.backends.{name}"),
        (from_env, "environment (" + ", ".join(option_env_name(k) for k in from_env) + ")"),
        ({k: v for k, v in overrides.items() if v is not None}, "options given"),
    ]
    merged: dict[str, Any] = {}
    for options, where in layers:
        if options:
            _validated(cls, options, where)
            merged.update(options)
    return merged


def make_backend(name: Optional[str] = None, **overrides: Any) -> VLMBackend:
    """Construct a VLM backend, resolving its name and options (flags > env > registry.yaml > defaults).

    Args:
        name: The backend name, e.g. ``"openai"``; None to take it from the environment or registry.
        **overrides: Options, e.g. ``base_url=...``, ``model=...``, ``timeout_s=...``; None means "not given".

    Returns:
        The backend.

    Raises:
        PluginError: unknown backend name (listing the available ones).
        VLMInputError: an unknown option or a bad value, naming where it came from.
    """
    name = backend_name(name)
    return get_registry().create("vlm_backend", name, **resolve_options(name, **overrides))

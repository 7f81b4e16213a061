"""Plugin discovery: built-ins from ``registry.yaml``, entry points, and robot folders on a path.

Three sources, one mechanism. Every source ends up as a pluggy plugin registered with the same
:mod:`dextele.hookspecs`; the registry checks that every ``@hookimpl`` names a hook (pluggy's
``check_pending``), then calls each hook once per plugin through pluggy's hook caller (a
``subset_hook_caller`` holding that plugin alone) and records what it contributed under which origin:

* ``builtin`` -- the modules listed under ``modules:`` in ``registry.yaml``;
* ``entry point <distribution>`` -- objects in the entry-point group ``dextele``;
* ``path <dir>`` -- robot folders given with ``--robot-path`` or ``DEXTELE_ROBOT_PATH`` (colon-separated).

A name claimed twice within a kind is a :class:`~dextele.errors.PluginError` naming both origins. A plugin
that fails to load (or a robot folder whose ``robot.yaml`` cannot be read) is a ``PluginError`` naming it and
the value of ``DEXTELE_DISABLE_PLUGINS`` (comma-separated) that switches it off, so the other plugins work.

Every grasp policy, VLM backend and retargeting method is built one way, built-ins and third parties alike:
``get_registry().create(kind, name, **options)``. The options a kind receives are the contract written in
its base class (:data:`BASE_OF_KIND`), as the keyword parameters and docstring of the base's
``from_options`` classmethod; ``create`` checks that the plugin subclasses the base and that every option
is one the contract has, and the base's ``from_options`` passes a plugin only what it declares.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import importlib.resources
import inspect
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import pluggy
import yaml

from dextele import hookimpl, hookspecs
from dextele.errors import DescriptorError, PluginError, first_line

ENTRY_POINT_GROUP = "dextele"
ROBOT_PATH_ENV = "DEXTELE_ROBOT_PATH"
DISABLE_ENV = "DEXTELE_DISABLE_PLUGINS"
KINDS = ("robot", "grasp_policy", "vlm_backend", "retarget_method", "motion_reader")
_HOOK_OF_KIND = {
    "robot": "dextele_robot_dirs",
    "grasp_policy": "dextele_grasp_policies",
    "vlm_backend": "dextele_vlm_backends",
    "retarget_method": "dextele_retarget_methods",
    "motion_reader": "dextele_motion_readers",
}
BASE_OF_KIND = {
    "grasp_policy": "dextele.grasp.policy:GraspPolicy",
    "vlm_backend": "dextele.vlm.base:VLMBackend",
    "retarget_method": "dextele.retarget.base:Retargeter",
}
"""The base class every plugin of a constructed kind subclasses (``"module:qualname"``, imported on use). Its
``from_options`` classmethod is the options contract of :meth:`Registry.create`. Robots are folders and
motion readers are built by :mod:`dextele.motion.readers`; neither goes through ``create``."""


@functools.lru_cache(maxsize=1)
def read_registry() -> dict[str, Any]:
    """The parsed ``registry.yaml`` of the installed built-in plugins."""
    text = importlib.resources.files("dextele_plugins").joinpath("registry.yaml").read_text()
    data = yaml.safe_load(text) or {}
    if not isinstance(data, dict):
        raise PluginError("registry.yaml: top level: expected a mapping")
    return data


def default(key: str) -> Any:
    """A value of the ``defaults:`` section of ``registry.yaml`` (None when absent)."""
    return (read_registry().get("defaults") or {}).get(key)


@dataclass(frozen=True)
class PluginInfo:
    """One thing a plugin contributed.

    Attributes:
        kind: One of :data:`KINDS`.
        name: The name users select it by.
        origin: ``builtin``, ``entry point <distribution>`` or ``path <dir>``.
        ref: What the hook returned: a robot folder (a :class:`~pathlib.Path`), a class, or a
            ``"module:qualname"`` string naming the class (imported on first use of :attr:`value`, so
            listing plugins does not import torch).
    """

    kind: str
    name: str
    origin: str
    ref: Any

    @property
    def value(self) -> Any:
        """The robot folder or the class (a lazy ``"module:qualname"`` reference is imported here)."""
        if not isinstance(self.ref, str):
            return self.ref
        module_name, _, qualname = self.ref.partition(":")
        try:
            obj = importlib.import_module(module_name)
            for part in qualname.split("."):
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            raise PluginError(f"{self.kind} {self.name!r} of {self.origin}: cannot load {self.ref!r}: {exc}") from exc
        return obj

    def as_json(self) -> dict[str, str]:
        """JSON-ready summary (the target shown as a path or ``module:qualname``)."""
        if isinstance(self.ref, (Path, str)):
            where = str(self.ref)
        else:
            where = f"{self.ref.__module__}:{self.ref.__qualname__}"
        return {"kind": self.kind, "name": self.name, "origin": self.origin, "target": where}


class _RobotPathPlugin:
    """A plugin wrapping robot folders found on a directory path."""

    def __init__(self, dirs: list[Path]):
        self._dirs = dirs

    @hookimpl
    def dextele_robot_dirs(self) -> list[Path]:
        return self._dirs


def robot_dirs_under(root: Path) -> list[Path]:
    """Robot folders at ``root``: the folder itself if it holds a ``robot.yaml``, else its subfolders that do.

    Args:
        root: A robot folder or a folder of robot folders.

    Raises:
        PluginError: when ``root`` does not exist or holds no robot.
    """
    root = Path(root).expanduser().resolve()
    if not root.is_dir():
        raise PluginError(f"{root}: robot path: not a directory; expected a robot folder or a folder of them")
    if (root / "robot.yaml").is_file():
        return [root]
    found = sorted(p.parent for p in root.glob("*/robot.yaml"))
    if not found:
        raise PluginError(f"{root}: robot path: no robot.yaml here or in any subfolder")
    return found


@dataclass
class Registry:
    """Everything the loaded plugins contribute, by kind and name."""

    entries: dict[str, dict[str, PluginInfo]] = field(default_factory=lambda: {k: {} for k in KINDS})

    def add(self, info: PluginInfo) -> None:
        """Record one contribution; a duplicate name within its kind raises, naming both origins."""
        existing = self.entries[info.kind].get(info.name)
        if existing is not None:
            raise PluginError(
                f"{info.kind} {info.name!r} is provided twice: by {existing.origin} ({_where(existing)}) "
                f"and by {info.origin} ({_where(info)}); remove or rename one, or switch one off with "
                f"{DISABLE_ENV}"
            )
        self.entries[info.kind][info.name] = info

    def names(self, kind: str) -> list[str]:
        """Sorted names of one kind."""
        return sorted(self.entries[kind])

    def get(self, kind: str, name: str) -> PluginInfo:
        """The contribution of ``kind`` called ``name``.

        Raises:
            PluginError: naming the available choices when there is none.
        """
        try:
            return self.entries[kind][name]
        except KeyError:
            choices = ", ".join(self.names(kind)) or "(none loaded)"
            raise PluginError(f"unknown {_words(kind)} {name!r}; available: {choices}") from None

    def plugin_class(self, kind: str, name: str) -> type:
        """The class of the plugin ``name`` of ``kind``, checked to subclass the kind's base class.

        Raises:
            PluginError: no plugin of that name (listing the available ones), a kind that is not constructed
                (robots, motion readers), or a class that does not subclass :data:`BASE_OF_KIND` ``[kind]``.
        """
        base = base_class(kind)
        info = self.get(kind, name)
        cls = info.value
        if not (isinstance(cls, type) and issubclass(cls, base)):
            raise PluginError(f"{_words(kind)} {name!r} of {info.origin}: {_where(info)} is not a subclass of "
                              f"{BASE_OF_KIND[kind].replace(':', '.')}; expected a class deriving from it")
        return cls

    def create(self, kind: str, name: str, **options: Any) -> Any:
        """An instance of the plugin ``name`` of ``kind``: the one way grasp policies, VLM backends and
        retargeting methods are built.

        ``options`` are the keyword parameters of the kind's contract, the base class's ``from_options``
        (:class:`dextele.grasp.policy.GraspPolicy`: ``hand``, ``model_path``;
        :class:`dextele.vlm.base.VLMBackend`: the backend's own ``Options``;
        :class:`dextele.retarget.base.Retargeter`: ``robot``, ``checkpoint`` and the method's own options).
        The base passes a plugin only the options it declares, e.g. ``model_path`` only to a policy with
        ``uses_force_model``::

            policy = get_registry().create("grasp_policy", "mpc-rf", hand=grasp_hand("yumi").spec(0.025))

        Raises:
            PluginError: an unknown name, a class that does not subclass the kind's base, or an option the
                contract does not have (or a required one missing), in one line naming the plugin, the kind
                and the options expected.
            InputError: an option value the plugin refuses (its own subclass, e.g. ``VLMInputError``).
        """
        cls = self.plugin_class(kind, name)
        contract = inspect.signature(base_class(kind).from_options)
        try:
            contract.bind(**options)
        except TypeError as exc:
            expected = ", ".join(p.name for p in contract.parameters.values() if p.kind == p.KEYWORD_ONLY
                                 or p.kind == p.POSITIONAL_OR_KEYWORD) or "(none)"
            own = " and its own options" if any(p.kind == p.VAR_KEYWORD for p in contract.parameters.values()) else ""
            raise PluginError(f"{_words(kind)} {name!r}: {exc}; a {_words(kind)} takes {expected}{own} "
                              f"(see {BASE_OF_KIND[kind].replace(':', '.')}.from_options)") from None
        return cls.from_options(**options)

    def all(self) -> list[PluginInfo]:
        """Every contribution, sorted by kind then name."""
        return [self.entries[k][n] for k in KINDS for n in self.names(k)]


def _where(info: PluginInfo) -> str:
    return info.as_json()["target"]


def _words(kind: str) -> str:
    return kind.replace("_", " ")


def base_class(kind: str) -> type:
    """The base class of a constructed kind (:data:`BASE_OF_KIND`).

    Raises:
        PluginError: ``kind`` is not built through :meth:`Registry.create`.
    """
    if kind not in BASE_OF_KIND:
        raise PluginError(f"{kind}: not a kind built with Registry.create; expected one of {', '.join(BASE_OF_KIND)}")
    return PluginInfo(kind, "(base)", "dextele", BASE_OF_KIND[kind]).value


def disabled_plugins() -> frozenset[str]:
    """The names in ``DEXTELE_DISABLE_PLUGINS`` (comma-separated; blanks ignored).

    A name switches off: a built-in module of ``registry.yaml`` (``dextele_plugins.grasp_policies.mpc_casadi``),
    every entry point of a distribution (``dextele-acme``) or one entry point by its name, a robot by its
    name or its folder's name, or a grasp policy, VLM backend or retargeting method by its name.
    """
    return frozenset(name.strip() for name in os.environ.get(DISABLE_ENV, "").split(",") if name.strip())


def _switch_off_hint(name: str) -> str:
    """How to run without the plugin called ``name`` (keeping what is already switched off)."""
    return f"to run without it, set {DISABLE_ENV}={','.join(sorted(disabled_plugins() | {name}))}"


def _distribution_of(ep: importlib.metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return dist.name if dist is not None else ep.value.split(":")[0]


@dataclass(frozen=True)
class _Source:
    """A registered plugin, where it came from and the name that switches it off."""

    plugin: Any
    origin: str
    switch_name: str


def build_registry(robot_paths: Iterable[os.PathLike | str] = (), *, use_env: bool = True) -> Registry:
    """Load every plugin and collect what it contributes.

    Args:
        robot_paths: Extra robot folders (or folders of robot folders), e.g. from ``--robot-path``.
        use_env: Also read ``DEXTELE_ROBOT_PATH`` (colon-separated folders).

    Returns:
        The filled :class:`Registry`.

    Raises:
        PluginError: a plugin fails to import or its hook fails (naming the ``DEXTELE_DISABLE_PLUGINS``
            value that switches it off), implements a hook that does not exist (a misspelt name), or a name
            is provided twice.
    """
    pm = pluggy.PluginManager("dextele")
    pm.add_hookspecs(hookspecs)
    sources: list[_Source] = []
    off = disabled_plugins()

    def register(obj: Any, name: str, origin: str, switch_name: str) -> None:
        try:
            pm.register(obj, name=name)
        except pluggy.PluginValidationError as exc:  # a hook implemented with parameters its spec lacks
            raise PluginError(f"{origin}: {' '.join(str(exc).split())}; {_switch_off_hint(switch_name)}") from None
        sources.append(_Source(obj, origin, switch_name))

    for module_name in read_registry().get("modules", []):
        if module_name in off:
            continue
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:  # a broken built-in must name itself too
            raise PluginError(f"registry.yaml: modules: cannot import {module_name!r}: {first_line(exc)}; "
                              f"{_switch_off_hint(module_name)}") from exc
        register(module, module_name, "builtin", module_name)

    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = _distribution_of(ep)
        if dist in off or ep.name in off:
            continue
        try:
            obj = ep.load()
        except Exception as exc:  # a broken third-party plugin must name itself
            raise PluginError(f"entry point {ep.name!r} of {dist}: cannot load {ep.value!r}: {first_line(exc)}; "
                              f"{_switch_off_hint(dist)}") from exc
        register(obj, f"ep:{dist}:{ep.name}", f"entry point {dist}", dist)

    paths = [Path(p) for p in robot_paths]
    if use_env:
        paths += [Path(p) for p in os.environ.get(ROBOT_PATH_ENV, "").split(os.pathsep) if p]
    for root in paths:
        dirs = robot_dirs_under(root)
        register(_RobotPathPlugin(dirs), f"path:{root}", f"path {Path(root).expanduser().resolve()}", Path(root).name)

    _check_pending(pm, sources)

    registry = Registry()
    for kind, hook_name in _HOOK_OF_KIND.items():
        for source in sources:
            # one call per plugin through pluggy's hook caller, so each result is attributed to its origin
            others = [s.plugin for s in sources if s is not source]
            try:
                results = pm.subset_hook_caller(hook_name, remove_plugins=others)()
                result = results[0] if results else ()
                items = [(None, Path(f)) for f in result] if kind == "robot" else list(dict(result).items())
            except Exception as exc:  # a hook that raises or returns the wrong type
                raise PluginError(f"{source.origin}: {hook_name} failed: {first_line(exc)}; "
                                  f"{_switch_off_hint(source.switch_name)}") from exc
            for name, value in items:
                if kind == "robot":
                    name = _robot_name(value, off)
                if name is not None and name not in off:
                    registry.add(PluginInfo(kind, name, source.origin, value))
    return registry


def _check_pending(pm: pluggy.PluginManager, sources: list[_Source]) -> None:
    """Refuse a plugin whose ``@hookimpl`` names no DexTele hook (pluggy's ``check_pending``; a misspelt hook
    would otherwise be silently ignored: the plugin loads and provides nothing), naming the wrong hook and the
    closest real one."""
    import difflib

    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        source = next(s for s in sources if s.plugin is exc.plugin)
        hooks = sorted(name for name, caller in vars(pm.hook).items() if caller.has_spec())
        wrong = sorted(caller.name for caller in pm.get_hookcallers(exc.plugin) or () if not caller.has_spec())
        close = difflib.get_close_matches(wrong[0], hooks, n=1)
        raise PluginError(f"{source.origin}: @hookimpl {wrong[0]!r} is not a DexTele hook; "
                          f"{f'did you mean {close[0]!r}? ' if close else ''}expected one of {', '.join(hooks)}; "
                          f"{_switch_off_hint(source.switch_name)}") from None


def _robot_name(folder: Path, off: frozenset[str]) -> str | None:
    """The name of the robot in ``folder`` (None when its folder name is switched off)."""
    from dextele.robot.robot_yaml import peek_robot_name

    if folder.name in off:
        return None
    try:
        return peek_robot_name(folder)
    except DescriptorError as exc:
        raise PluginError(f"{exc}; {_switch_off_hint(folder.name)}") from None


@functools.lru_cache(maxsize=8)
def _cached_registry(robot_paths: tuple[str, ...], env: str, disabled: str) -> Registry:
    return build_registry(robot_paths, use_env=True)


def get_registry(robot_paths: Iterable[os.PathLike | str] = ()) -> Registry:
    """The plugin registry, cached per robot path list and ``DEXTELE_ROBOT_PATH`` and
    ``DEXTELE_DISABLE_PLUGINS`` values."""
    return _cached_registry(tuple(str(p) for p in robot_paths), os.environ.get(ROBOT_PATH_ENV, ""),
                            os.environ.get(DISABLE_ENV, ""))


def clear_cache() -> None:
    """Forget cached registries (after installing plugins or changing the environment)."""
    _cached_registry.cache_clear()
    read_registry.cache_clear()

"""Layering: command-line modules parse and print, the library imports no command-line module, and the core
names no built-in plugin (built-ins are reached through the registry like a third party's)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dextele"


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield ".".join(path.relative_to(ROOT).with_suffix("").parts), path, ast.parse(path.read_text(), str(path))


def _imported(tree: ast.AST, module: str):
    """``(line, imported module)`` of every import in ``tree``, function-level ones included."""
    package = module.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # ``from ..grasp import cli`` inside dextele.x.y
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            yield node.lineno, base
            for alias in node.names:  # ``from dextele.grasp import cli``
                yield node.lineno, f"{base}.{alias.name}"


def _is_cli(module: str) -> bool:
    return module.split(".")[-1] == "cli"


def _defines_command(tree: ast.AST) -> bool:
    """Whether the module defines a click command or group (``@click.command``, ``@group.command``...)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef):
            for dec in node.decorator_list:
                func = dec.func if isinstance(dec, ast.Call) else dec
                if isinstance(func, ast.Attribute) and func.attr in ("command", "group"):
                    return True
    return False


def test_no_module_imports_a_subsystem_cli_module():
    """A subsystem's ``cli.py`` (grasp, retarget, vlm, ...) is loaded by ``dextele/cli.py`` by name only; what
    another module needs from it belongs in the library."""
    found = [f"{path.relative_to(ROOT)}:{line}: imports {name}" for module, path, tree in _modules()
             for line, name in _imported(tree, module) if _is_cli(name) and name != "dextele.cli"]
    assert not found, "\n".join(found)


def test_only_command_modules_import_the_root_cli():
    """``dextele.cli`` (the shared ``--robot-path`` / ``--no-limit`` options and ``echo_json``) is imported only
    by modules that define commands; a library module never imports it."""
    found = [f"{path.relative_to(ROOT)}:{line}: imports dextele.cli without defining a command"
             for module, path, tree in _modules() if not _is_cli(module) and not _defines_command(tree)
             for line, name in _imported(tree, module) if name == "dextele.cli"]
    assert not found, "\n".join(found)


def test_core_imports_no_builtin_plugin_module():
    """No module of ``dextele/`` imports ``dextele_plugins`` (the built-in robots, their generator and hand,
    policies, backends): the core reaches built-ins through the registry, as it reaches a third party's."""
    found = [f"{path.relative_to(ROOT)}:{line}: imports {name}" for module, path, tree in _modules()
             for line, name in _imported(tree, module) if name.split(".")[0] == "dextele_plugins"]
    assert not found, "\n".join(found)


def test_layer_scan_sees_function_level_imports(tmp_path):
    """The scan is not fooled by an import inside a function (how the old demo reached grasp.cli)."""
    tree = ast.parse("def f():\n    from dextele.grasp.cli import simulate_one\n    from ..grasp import cli\n")
    names = [name for _, name in _imported(tree, "dextele.capture.teleop")]
    assert "dextele.grasp.cli" in names and "dextele.grasp.cli.simulate_one" in names
    lazy = ast.parse("def f():\n    from dextele_plugins.robots import inspire_hand\n")
    assert "dextele_plugins.robots.inspire_hand" in [name for _, name in _imported(lazy, "dextele.grasp.sim")]
    assert not _defines_command(tree)
    assert _defines_command(ast.parse("@grasp_group.command('sim')\ndef sim():\n    pass\n"))


def _docstring_nodes(tree: ast.AST) -> set[int]:
    """ids of the string constants that are statements of their own: docstrings (of modules, classes,
    functions and attributes); such a string does nothing."""
    return {id(node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)}


def _builtin_plugins():
    """``({name: kind} of every built-in grasp policy, VLM backend and retargeting method, {module of a
    built-in plugin})``: the modules listed in registry.yaml and the modules their classes live in."""
    from dextele.plugins import get_registry, read_registry

    names, modules = {}, set(read_registry()["modules"])
    for info in get_registry().all():
        if info.origin != "builtin" or info.kind not in ("grasp_policy", "vlm_backend", "retarget_method"):
            continue
        names[info.name] = info.kind
        modules.add(info.ref.partition(":")[0] if isinstance(info.ref, str) else info.ref.__module__)
    return names, modules


def test_core_names_no_builtin_plugin():
    """No module of the core (``dextele/`` outside the built-in plugins' own modules) has a built-in plugin's
    name as a string constant: defaults come from registry.yaml, capabilities from the plugins' classes.
    Docstrings do not count; help texts that mention a name inside a sentence are not a bare name."""
    names, plugin_modules = _builtin_plugins()
    assert {"mpc-rf", "position", "sag-gcn", "ik", "catalog"} <= set(names), sorted(names)
    found = []
    for module, path, tree in _modules():
        if module in plugin_modules:
            continue
        docs = _docstring_nodes(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs \
                    and node.value in names:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r} ({names[node.value]})")
    assert not found, "\n".join(found)


def test_name_scan_finds_a_bare_name_but_not_a_docstring():
    tree = ast.parse('"""Uses "sag-gcn" in the docstring."""\nMETHOD = "sag-gcn"\nHELP = "e.g. sag-gcn or ik"\n')
    docs = _docstring_nodes(tree)
    bare = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and id(n) not in docs]
    assert bare == ["sag-gcn", "e.g. sag-gcn or ik"]

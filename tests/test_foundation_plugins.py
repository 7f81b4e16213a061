"""Plugin discovery: built-ins, a third-party distribution through entry points, robot paths, duplicates."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import yaml


def _dextele(*args, env_extra=None, cwd=None):
    env = dict(os.environ)
    env.pop("DEXTELE_ROBOT_PATH", None)
    extra = dict(env_extra or {})
    if "PYTHONPATH" in extra and env.get("PYTHONPATH"):  # the package under test stays importable
        extra["PYTHONPATH"] += os.pathsep + env["PYTHONPATH"]
    env.update(extra)
    return subprocess.run([sys.executable, "-m", "dextele.cli", *args], capture_output=True, text=True,
                          env=env, cwd=cwd)


def _robot_copy(src: Path, dest: Path, name: str) -> Path:
    shutil.copytree(src, dest)
    data = yaml.safe_load((dest / "robot.yaml").read_text())
    data["name"] = name
    (dest / "robot.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return dest


def _fake_distribution(site: Path, twoarm_dir: Path) -> None:
    """A tiny installed distribution 'dextele-acme' adding a robot, a grasp policy and a VLM backend."""
    pkg = site / "acme_dextele"
    pkg.mkdir(parents=True)
    _robot_copy(twoarm_dir, pkg / "acme_bot", "acme-bot")
    (pkg / "__init__.py").write_text(textwrap.dedent('''
        from pathlib import Path

        import numpy as np

        from dextele import hookimpl
        from dextele.grasp.policy import GraspPolicy
        from dextele.vlm.base import ForceEstimate, VLMBackend


        class SqueezeHarder(GraspPolicy):
            """A grasp policy that always closes a bit more."""

            name = "acme-squeeze"

            def reset(self, target_force):
                self.target = target_force

            def step(self, theta1_prior, theta2, force):
                return np.asarray(theta1_prior) + 0.01


        class ConstantVLM(VLMBackend):
            name = "acme-constant"

            def ask(self, image, context):
                return ForceEstimate(category="thing", force_g=100.0)


        @hookimpl
        def dextele_robot_dirs():
            return [Path(__file__).parent / "acme_bot"]


        @hookimpl
        def dextele_grasp_policies():
            return {"acme-squeeze": SqueezeHarder}


        @hookimpl
        def dextele_vlm_backends():
            return {"acme-constant": ConstantVLM}
        '''))
    info = site / "dextele_acme-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: dextele-acme\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[dextele]\nacme = acme_dextele\n")
    (info / "RECORD").write_text("")


def test_third_party_distribution_is_listed(tmp_path, twoarm_dir):
    site = tmp_path / "site"
    _fake_distribution(site, twoarm_dir)
    out = _dextele("plugins", "--json", env_extra={"PYTHONPATH": str(site)})
    assert out.returncode == 0, out.stderr
    rows = {(r["kind"], r["name"]): r for r in json.loads(out.stdout)}
    for key in (("robot", "acme-bot"), ("grasp_policy", "acme-squeeze"), ("vlm_backend", "acme-constant")):
        assert rows[key]["origin"] == "entry point dextele-acme", rows.get(key)
    assert rows[("robot", "acme-bot")]["target"].endswith("acme_bot")
    assert rows[("grasp_policy", "acme-squeeze")]["target"] == "acme_dextele:SqueezeHarder"
    # built-ins are still there, and say so
    assert any(r["origin"] == "builtin" for r in rows.values())
    # and the third-party robot is usable by name
    show = _dextele("robots", "show", "acme-bot", "--json", env_extra={"PYTHONPATH": str(site)})
    assert show.returncode == 0, show.stderr
    assert json.loads(show.stdout)["dof"]["total"] == 12


def test_robot_path_option_and_environment(tmp_path, twoarm_dir):
    a = _robot_copy(twoarm_dir, tmp_path / "a" / "bot-a", "bot-a").parent
    b = _robot_copy(twoarm_dir, tmp_path / "b", "bot-b")
    out = _dextele("plugins", "--json", "--robot-path", str(a), env_extra={"DEXTELE_ROBOT_PATH": f"{b}"})
    assert out.returncode == 0, out.stderr
    rows = {r["name"]: r for r in json.loads(out.stdout) if r["kind"] == "robot"}
    assert rows["bot-a"]["origin"] == f"path {a}"
    assert rows["bot-b"]["origin"] == f"path {b}"


def test_duplicate_names_name_both_origins(tmp_path, twoarm_dir):
    a = _robot_copy(twoarm_dir, tmp_path / "a", "same-bot")
    b = _robot_copy(twoarm_dir, tmp_path / "b", "same-bot")
    out = _dextele("robots", "list", "--robot-path", str(a), "--robot-path", str(b))
    assert out.returncode == 2
    line = out.stderr.strip()
    assert "\n" not in line
    assert line.startswith("Error: robot 'same-bot' is provided twice: ")
    assert f"path {a}" in line and f"path {b}" in line


def test_unknown_robot_lists_choices(twoarm_dir):
    out = _dextele("robots", "show", "no-such-robot", "--robot-path", str(twoarm_dir))
    assert out.returncode == 2
    assert out.stderr.strip().startswith("Error: unknown robot 'no-such-robot'; available: ")
    assert "twoarm" in out.stderr


def test_unknown_robot_points_to_robot_path():
    for command in ("show", "hand-frame"):
        out = _dextele("robots", command, "nosuchrobot")
        assert out.returncode == 2
        line = out.stderr.strip()
        assert "\n" not in line and line.startswith("Error: unknown robot 'nosuchrobot'; available: "), line
        assert line.endswith("; for a robot folder of your own, pass --robot-path DIR (or set DEXTELE_ROBOT_PATH)")


def test_robot_path_that_holds_no_robot(tmp_path):
    out = _dextele("plugins", "--robot-path", str(tmp_path))
    assert out.returncode == 2
    assert out.stderr.strip() == f"Error: {tmp_path}: robot path: no robot.yaml here or in any subfolder"


def test_every_hook_is_documented_and_every_package_is_listed():
    import inspect
    import tomllib

    from dextele import hookspecs

    for name, fn in inspect.getmembers(hookspecs, inspect.isfunction):
        if name.startswith("dextele_"):
            assert fn.__doc__ and "Returns:" in fn.__doc__, name
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    listed = set(tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["packages"])
    root = pyproject.parent
    found = {".".join(p.parent.relative_to(root).parts) for p in (root / "dextele").rglob("__init__.py")}
    found |= {"dextele_plugins." + ".".join(p.parent.relative_to(root / "plugins").parts)
              for p in (root / "plugins").rglob("__init__.py") if p.parent != root / "plugins"}
    found.add("dextele_plugins")
    assert found <= listed, f"packages missing from pyproject.toml: {sorted(found - listed)}"


def test_every_hook_has_a_docs_heading():
    import inspect

    from dextele import hookspecs

    docs = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"
    headings = {line[4:].strip() for line in docs.read_text().splitlines() if line.startswith("### ")}
    hooks = {n for n, _ in inspect.getmembers(hookspecs, inspect.isfunction) if n.startswith("dextele_")}
    assert hooks <= headings, f"hooks without a heading in docs/plugins.md: {sorted(hooks - headings)}"


def test_atomic_write_replaces_whole_file_or_leaves_it(tmp_path):
    import numpy as np
    import pytest

    from dextele.io import atomic_path, atomic_savez, atomic_write_text

    target = tmp_path / "out.txt"
    atomic_write_text(target, "first")
    assert target.read_text() == "first" and (target.stat().st_mode & 0o777) != 0o600
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash while writing")
    assert target.read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    atomic_savez(tmp_path / "a.npz", x=np.arange(3))
    assert np.load(tmp_path / "a.npz")["x"].tolist() == [0, 1, 2]


def test_listing_plugins_imports_no_heavy_dependency():
    code = ("import sys; from dextele.plugins import get_registry; get_registry(); "
            "print(sorted(m for m in ('torch', 'mujoco', 'sklearn', 'casadi', 'placo') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_lazy_reference_that_does_not_resolve_names_the_plugin():
    import pytest

    from dextele.errors import PluginError
    from dextele.plugins import PluginInfo

    info = PluginInfo("retarget_method", "ghost", "entry point acme", "acme_nowhere.mod:Ghost")
    assert info.as_json()["target"] == "acme_nowhere.mod:Ghost"
    with pytest.raises(PluginError, match=r"^retarget_method 'ghost' of entry point acme: cannot load "
                                          r"'acme_nowhere.mod:Ghost'"):
        info.value
    assert PluginInfo("retarget_method", "ok", "builtin", "dextele.retarget.base:Retargeter").value.__name__ == "Retargeter"


def test_headless_linux_defaults_mujoco_to_egl():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    code = "import os, dextele; print(os.environ.get('MUJOCO_GL'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ("egl" if sys.platform.startswith("linux") else "None")
    env["MUJOCO_GL"] = "osmesa"  # an explicit choice is kept
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.stdout.strip() == "osmesa"


def test_misspelt_hook_is_refused_with_the_nearest_name(tmp_path, twoarm_dir):
    """pluggy would load a plugin whose hook name is misspelt and never call it; the registry refuses it."""
    site = tmp_path / "site"
    (site / "typo_dextele").mkdir(parents=True)
    _robot_copy(twoarm_dir, site / "typo_dextele" / "typo_bot", "typo-bot")
    (site / "typo_dextele" / "__init__.py").write_text(textwrap.dedent('''
        from pathlib import Path

        from dextele import hookimpl


        @hookimpl
        def dextele_robot_dir():
            return [Path(__file__).parent / "typo_bot"]
        '''))
    info = site / "dextele_typo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: dextele-typo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[dextele]\ntypo = typo_dextele\n")
    (info / "RECORD").write_text("")
    out = _dextele("plugins", env_extra={"PYTHONPATH": str(site)})
    assert out.returncode != 0
    line = out.stderr.strip().splitlines()[-1]
    assert "entry point dextele-typo" in line and "'dextele_robot_dir' is not a DexTele hook" in line, line
    assert "did you mean 'dextele_robot_dirs'?" in line and "DEXTELE_DISABLE_PLUGINS" in line, line
    ok = _dextele("plugins", env_extra={"PYTHONPATH": str(site), "DEXTELE_DISABLE_PLUGINS": "dextele-typo"})
    assert ok.returncode == 0, ok.stderr


def _docs_reader_package(site: Path) -> None:
    """The reader of docs/plugins.md ("dextele_motion_readers"), installed as the distribution 'dextele-csv'."""
    docs = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    section = docs[docs.index("### dextele_motion_readers"):]
    code = section[section.index("```python\n") + 10:section.index("\n```", section.index("```python"))]
    (site / "csv_dextele").mkdir(parents=True)
    (site / "csv_dextele" / "__init__.py").write_text(code + "\n")
    info = site / "dextele_csv-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: dextele-csv\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[dextele]\ncsv = csv_dextele\n")
    (info / "RECORD").write_text("")


def test_third_party_motion_reader_from_the_docs(tmp_path):
    """The documented example reader, installed as a package, reads its format through every command."""
    import numpy as np

    from dextele.motion.synth import synthesize

    site = tmp_path / "site"
    _docs_reader_package(site)
    clip = synthesize(2.0, 30.0, seed=3)
    data = tmp_path / "grasp.handcsv"
    np.savetxt(data, clip.right_hand_pos.reshape(clip.T, 63), delimiter=",")
    env = {"PYTHONPATH": str(site)}
    listed = _dextele("plugins", "--json", env_extra=env)
    assert listed.returncode == 0, listed.stderr
    rows = {(r["kind"], r["name"]): r for r in json.loads(listed.stdout)}
    assert rows[("motion_reader", "hand-csv")]["origin"] == "entry point dextele-csv"
    assert ("motion_reader", "bvh") in rows  # the built-ins, through the same hook
    info = _dextele("motion", "info", str(data), "--json", env_extra=env)
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["frames"] == clip.T and summary["missing"]["right_hand"] == 0
    assert summary["missing"]["left_arm"] == clip.T
    out = tmp_path / "traj.npz"
    ret = _dextele("retarget", str(data), "--robot", "yumi", "--method", "ik", "-o", str(out), env_extra=env)
    assert ret.returncode == 0, ret.stderr
    assert np.load(out)["q"].shape[0] == clip.T
    conv = _dextele("motion", "convert", str(data), "--from", "no-such", "-o", str(tmp_path / "x.npz"), env_extra=env)
    assert conv.returncode == 2 and "--from 'no-such': unknown; expected auto, " in conv.stderr
    assert "hand-csv" in conv.stderr
    unknown = _dextele("motion", "info", str(tmp_path / "clip.xyz"), env_extra=env)
    assert unknown.returncode == 2


def test_grasp_bench_runs_third_party_policies_by_default(tmp_path, twoarm_dir):
    site = tmp_path / "site"
    _fake_distribution(site, twoarm_dir)
    out = _dextele("grasp", "bench", "--trials", "1", "--objects", "beer-can", "--jobs", "1", "--json",
                   env_extra={"PYTHONPATH": str(site)})
    assert out.returncode == 0, out.stderr
    policies = json.loads(out.stdout)["policies"]
    assert "acme-squeeze" in policies and {"mpc-rf", "position"} <= set(policies), sorted(policies)

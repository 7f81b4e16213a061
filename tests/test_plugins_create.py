"""Registry.create: one way to build a grasp policy, a VLM backend or a retargeting method, each kind's
options contract in its base class, and one clear line for a plugin or an option that does not fit."""

import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from dextele.errors import PluginError
from dextele.grasp.policy import GraspPolicy
from dextele.plugins import PluginInfo, Registry
from dextele.retarget.base import Retargeter


class _Recorder(GraspPolicy):
    """Remembers what its constructor got."""

    name = "recorder"

    def __init__(self, hand, **got):
        super().__init__(hand)
        self.got = got

    def reset(self, target_force):
        pass

    def step(self, theta1_prior, theta2, force):
        return np.asarray(theta1_prior, dtype=float)


class _ModelRecorder(_Recorder):
    name = "model-recorder"
    uses_force_model = True


class _NotAPolicy:
    name = "not-a-policy"

    def __init__(self, hand):
        self.hand = hand


class _Method(Retargeter):
    name = "method"

    def retarget(self, motion):
        return np.zeros((motion.T, 1))

    def step(self, frame):
        return np.zeros(1)


class _LearnedMethod(_Method):
    name = "learned"
    uses_checkpoint = True


def _registry(**classes) -> Registry:
    reg = Registry()
    for name, (kind, cls) in classes.items():
        reg.add(PluginInfo(kind, name, "entry point dextele-test", cls))
    return reg


@pytest.fixture(scope="module")
def hand():
    from dextele.grasp.hand import grasp_hand

    return grasp_hand().spec(0.025)


@pytest.fixture(scope="module")
def yumi():
    from dextele.robot import load_robot

    return load_robot("yumi")


def test_policy_gets_model_path_only_when_it_declares_a_force_model(hand):
    reg = _registry(plain=("grasp_policy", _Recorder), model=("grasp_policy", _ModelRecorder))
    plain = reg.create("grasp_policy", "plain", hand=hand, model_path="forces.npz")
    assert isinstance(plain, _Recorder) and plain.got == {} and plain.hand is hand
    model = reg.create("grasp_policy", "model", hand=hand, model_path="forces.npz")
    assert model.got == {"model_path": "forces.npz"}
    assert reg.create("grasp_policy", "model", hand=hand).got == {}  # None: the policy's own default


def test_builtin_policies_declare_their_force_model(hand):
    from dextele.plugins import get_registry

    reg = get_registry()
    declared = {n: reg.plugin_class("grasp_policy", n).uses_force_model for n in reg.names("grasp_policy")}
    assert declared == {"fixed-threshold": False, "mpc-casadi": True, "mpc-rf": True, "position": False}
    assert reg.create("grasp_policy", "position", hand=hand, model_path="ignored.npz").hand is hand


def test_unknown_or_missing_option_is_one_line_naming_plugin_kind_and_contract(hand):
    reg = _registry(plain=("grasp_policy", _Recorder))
    with pytest.raises(PluginError) as err:
        reg.create("grasp_policy", "plain", hand=hand, modelpath="x.npz")
    assert str(err.value) == ("grasp policy 'plain': got an unexpected keyword argument 'modelpath'; a grasp policy "
                              "takes hand, model_path (see dextele.grasp.policy.GraspPolicy.from_options)")
    with pytest.raises(PluginError, match=r"^grasp policy 'plain': missing a required argument: 'hand'; "):
        reg.create("grasp_policy", "plain")
    with pytest.raises(PluginError, match=r"^grasp policy 'recorder': option hand: float; expected a "
                                          r"dextele.grasp.policy.HandSpec$"):
        reg.create("grasp_policy", "plain", hand=0.025)


def test_plugin_that_does_not_subclass_its_base_is_one_line(hand):
    reg = _registry(odd=("grasp_policy", _NotAPolicy), wrong=("retarget_method", _Recorder))
    with pytest.raises(PluginError) as err:
        reg.create("grasp_policy", "odd", hand=hand)
    assert str(err.value) == (f"grasp policy 'odd' of entry point dextele-test: {__name__}:_NotAPolicy is not a "
                              f"subclass of dextele.grasp.policy.GraspPolicy; expected a class deriving from it")
    with pytest.raises(PluginError, match=r"^retarget method 'wrong' .* not a subclass of "
                                          r"dextele.retarget.base.Retargeter; "):
        reg.create("retarget_method", "wrong", robot=None)
    with pytest.raises(PluginError, match=r"^robot: not a kind built with Registry.create; expected one of "
                                          r"grasp_policy, vlm_backend, retarget_method$"):
        reg.create("robot", "yumi")


def test_retarget_method_gets_checkpoint_only_when_learned_and_its_own_options(yumi):
    reg = _registry(method=("retarget_method", _Method), learned=("retarget_method", _LearnedMethod))
    plain = reg.create("retarget_method", "method", robot=yumi, checkpoint="m.pt", restarts=2)
    assert plain.robot is yumi and plain.options == {"restarts": 2}
    assert reg.create("retarget_method", "learned", robot=yumi, checkpoint="m.pt").options == {"checkpoint": "m.pt"}
    assert reg.create("retarget_method", "learned", robot=yumi).options == {}
    with pytest.raises(PluginError, match=r"^retarget method 'method': option robot: str; expected a "
                                          r"dextele.robot.Robot$"):
        reg.create("retarget_method", "method", robot="yumi")


def test_builtin_retarget_methods_through_create(yumi):
    from dextele.errors import RetargetError
    from dextele.plugins import get_registry

    reg = get_registry()
    assert {n: reg.plugin_class("retarget_method", n).uses_checkpoint for n in reg.names("retarget_method")} == \
        {"ik": False, "nlo": True, "sag-gcn": True}
    ik = reg.create("retarget_method", "ik", robot=yumi, checkpoint="unused.pt", restarts=2)
    assert ik.options["restarts"] == 2 and "checkpoint" not in ik.options
    with pytest.raises(RetargetError, match=r"^ik: unknown option 'restart'; available: "):
        reg.create("retarget_method", "ik", robot=yumi, restart=2)


def test_vlm_backend_options_are_its_own_and_checked():
    from dextele.plugins import get_registry
    from dextele.vlm.errors import VLMInputError

    reg = get_registry()
    backend = reg.create("vlm_backend", "ollama", model="llava:7b", timeout_s=5)
    assert backend.options.model == "llava:7b" and backend.options.timeout_s == 5
    with pytest.raises(VLMInputError, match=r"^vlm backend 'ollama': option modle: 'x': Extra inputs are not "
                                            r"permitted; its options: "):
        reg.create("vlm_backend", "ollama", modle="x")


class _NaNPolicy(GraspPolicy):
    """Returns NaN from the third cycle on."""

    name = "nan-policy"

    def reset(self, target_force):
        self.k = 0

    def step(self, theta1_prior, theta2, force):
        self.k += 1
        return np.full(6, np.nan) if self.k >= 3 else np.asarray(theta1_prior, dtype=float)


def test_nan_policy_command_is_logged_once_per_trial_naming_the_policy(hand, caplog):
    from dextele.grasp.objects import load_catalog
    from dextele.grasp.trial import TrialConfig, run_trial, sample_setup
    from dextele.vlm.config import make_backend

    catalog = load_catalog()
    config = TrialConfig(hold_s=0.2)
    policy = _NaNPolicy(hand)
    for seed in (0, 1):
        with caplog.at_level(logging.WARNING, logger="dextele"):
            caplog.clear()
            result = run_trial(sample_setup(catalog, "beer-can", seed, config), catalog.get("beer-can"), policy,
                               make_backend("catalog"), config)
        records = [r for r in caplog.records if "not finite" in r.getMessage()]
        assert len(records) == 1, [r.getMessage() for r in caplog.records]
        assert records[0].levelno == logging.ERROR
        assert records[0].getMessage().startswith("grasp policy 'nan-policy' returned a command that is not finite")
        assert result.safety_holds == len(result.step_ms) - 2  # every NaN command was held


def test_safety_filter_does_not_blame_the_policy_for_a_bad_reading(hand, caplog):
    from dextele.grasp.safety import SafetyFilter

    safety = SafetyFilter(hand, source="grasp policy 'x'")
    safety.reset(np.zeros(6))
    with caplog.at_level(logging.WARNING, logger="dextele"):
        safety.filter(np.zeros(6), np.zeros(6), np.full(6, np.nan))   # sensor drop-out
        safety.filter(None, np.zeros(6), np.zeros(6))                  # the caller's hold
    assert safety.holds == 2 and safety.bad_commands == 0 and not caplog.records


def _dextele(*args, site: Path, env_extra=None):
    """``dextele ARGS`` in a subprocess that also imports from ``site`` (the installed example packages)."""
    env = dict(os.environ)
    env.pop("DEXTELE_ROBOT_PATH", None)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), env.get("PYTHONPATH")) if p)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "dextele.cli", *args], capture_output=True, text=True, env=env)


def _install(site: Path, package: str, code: str) -> None:
    (site / package).mkdir(parents=True)
    (site / package / "__init__.py").write_text(code + "\n")
    dist = package.replace("_", "-")
    info = site / f"{package}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[dextele]\n{package} = {package}\n")
    (info / "RECORD").write_text("")


def test_grasp_bench_refuses_a_policy_that_is_no_grasp_policy_in_one_line(tmp_path):
    site = tmp_path / "site"
    _install(site, "odd_dextele", textwrap.dedent('''
        from dextele import hookimpl


        class Squeeze:
            def __init__(self, hand):
                self.hand = hand


        @hookimpl
        def dextele_grasp_policies():
            return {"odd-squeeze": Squeeze}
        '''))
    out = _dextele("grasp", "bench", "--trials", "1", "--objects", "beer-can", "--jobs", "1",
                   site=site)
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip() == ("Error: grasp policy 'odd-squeeze' of entry point odd-dextele: odd_dextele:Squeeze "
                                  "is not a subclass of dextele.grasp.policy.GraspPolicy; expected a class deriving "
                                  "from it")


def _docs_example(heading: str) -> str:
    docs = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    section = docs[docs.index(f"### {heading}"):]
    start = section.index("```python\n") + 10
    return section[start:section.index("\n```", start)]


def test_grasp_policy_and_vlm_backend_of_the_docs_run_in_grasp_sim(tmp_path):
    """The documented example policy and backend, installed as a package, run one trial through the CLI."""
    site = tmp_path / "site"
    _install(site, "gentle_dextele", _docs_example("dextele_grasp_policies") + "\n\n\n"
             + _docs_example("dextele_vlm_backends"))
    out = _dextele("grasp", "sim", "--object", "beer-can", "--policy", "gentle", "--vlm", "fixed-guess", "--json",
                   site=site)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["policy"] == "gentle" and summary["vlm_backend"] == "fixed-guess"
    assert summary["target_g"] == 120.0 and summary["vlm_category"] == "beer can"
    bad = _dextele("grasp", "sim", "--object", "beer-can", "--policy", "gentle", "--vlm", "fixed-guess",
                   site=site, env_extra={"DEXTELE_VLM_FORCE_G": "lots"})
    assert bad.returncode == 2 and "vlm backend 'fixed-guess': option force_g: 'lots'" in bad.stderr


def test_retarget_method_of_the_docs_runs_in_retarget(tmp_path):
    site = tmp_path / "site"
    _install(site, "still_dextele", _docs_example("dextele_retarget_methods"))
    out_path = tmp_path / "still.npz"
    out = _dextele("retarget", str(Path(__file__).resolve().parents[1] / "dextele" / "data" / "sample_motion.npz"),
                   "--robot", "yumi", "--method", "neutral", "-o", str(out_path), "--json", site=site)
    assert out.returncode == 0, out.stderr
    from dextele.robot import load_robot

    q = np.load(out_path)["q"]
    np.testing.assert_allclose(q, np.broadcast_to(load_robot("yumi").neutral, q.shape), atol=1e-9)


def test_teleop_falls_back_to_the_registry_baseline(monkeypatch):
    """teleop's fallback method is registry.yaml's defaults.retarget_baseline, not a name in the code."""
    import types

    from dextele.capture import teleop
    from dextele.errors import InputError
    from dextele.plugins import default
    from dextele.retarget import api

    built = []

    def build(name, robot, **options):
        if name == default("retarget_method"):
            raise InputError(f"{name}: no checkpoint for {robot.name}")
        built.append((name, options))
        return f"retargeter {name}"

    monkeypatch.setattr(api, "make_retargeter", build)
    robot = types.SimpleNamespace(name="bot")
    with pytest.warns(UserWarning, match=r"unavailable for bot .*; using 'ik'"):
        assert teleop.make_retargeter(robot, None, checkpoint="x.pt") == ("retargeter ik", "ik")
    assert default("retarget_baseline") == "ik" and built == [("ik", {})]
    with pytest.raises(InputError, match="no checkpoint"):
        teleop.make_retargeter(robot, None, fallback="")

"""Grasp subsystem: catalog, safety, force models, policies (on a fake plant), one MuJoCo trial, the CLI."""

import json
import logging
import subprocess
import sys

import numpy as np
import pytest

from dextele.grasp.objects import CatalogError, load_catalog
from dextele.grasp.policy import HandSpec
from dextele.grasp.safety import SafetyFilter

PAPER_OBJECTS = ["water bottle", "beer can", "paper box", "plastic mango", "sponge block", "plush toy", "rag",
                 "paper cup"]
K = 2000.0  # fake plant stiffness [g/rad]


GRIP = np.array([True, True, True, True, True, False])   # five gripping actuators and a thumb rotation


def _hand(dt=0.025):
    return HandSpec(lower=np.array([0, 0, 0, 0, 0, -0.1]), upper=np.array([1.7, 1.7, 1.7, 1.7, 0.5, 1.3]),
                    force_limit_g=1000.0, stiffness_g_per_rad=np.full(6, K), dt=dt,
                    actuators=("pinky", "ring", "middle", "index", "thumb_bend", "thumb_rotate"), grip=GRIP)


def target_vector(target_g):
    return _hand().target(target_g)


def _fake_force(theta1, theta2):
    return K * np.clip(np.atleast_2d(theta1) - theta2, 0, None)


@pytest.fixture(scope="module")
def synthetic_models():
    """Both force models fitted to a noise-free servo law F = K max(0, theta1 - theta2)."""
    from dextele.grasp.forcemodel import fit_force_models

    rng = np.random.default_rng(0)
    theta2 = rng.uniform(0.1, 1.0, (6000, 6))
    theta1 = theta2 + rng.uniform(-0.1, 0.5, (6000, 6))
    force = _fake_force(theta1, theta2) + rng.normal(0, 2, (6000, 6))
    return fit_force_models({"theta1": theta1, "theta2": theta2, "force": force,
                             "episode": np.arange(6000) // 50}, n_trees=4, max_depth=12)


def test_catalog_has_the_papers_objects():
    cat = load_catalog()
    labels = [cat.get(n).label for n in cat.names()]
    assert set(PAPER_OBJECTS) <= set(labels)
    assert cat.get("Water_Bottle") is cat.get("water-bottle")
    for n in cat.names():
        o = cat.get(n)
        assert o.mass > 0 and o.friction > 0 and o.softness > 0 and o.damage_force_g > 0


def test_catalog_errors_name_file_field_and_choices(tmp_path):
    with pytest.raises(CatalogError, match="available: water-bottle"):
        load_catalog().get("teapot")
    bad = tmp_path / "objects.yaml"
    bad.write_text("objects:\n  cup: {label: cup, shape: cylinder, size: [0.03, 0.04], mass: -1, friction: 0.5,"
                   " softness: 0.005, damage_force_g: 50}\nrandomisation: {position_mm: 1, yaw_deg: 1, mass_rel: 0,"
                   " friction_rel: 0, sensor_noise_g: 0}\n")
    with pytest.raises(CatalogError, match=r"objects\.yaml: objects\.cup\.mass: .*-1"):
        load_catalog(bad)


def test_safety_caps_force_holds_on_nan_and_clamps_targets(caplog):
    hand = _hand()
    safe = SafetyFilter(hand, margin_g=20.0)
    safe.reset(np.zeros(6))
    theta2 = np.full(6, 0.5)
    cmd = safe.filter(np.full(6, 1.7), theta2, np.zeros(6))
    assert np.all(_fake_force(cmd, theta2)[0, GRIP] <= 980.0 + 1e-9)
    held = safe.filter(np.full(6, 0.9), theta2, np.array([1, 2, np.nan, 4, 5, 6.0]))
    np.testing.assert_array_equal(held, cmd)
    assert safe.filter(None, theta2, np.zeros(6)).tolist() == cmd.tolist() and safe.holds == 2
    with caplog.at_level(logging.WARNING):
        assert safe.clamp_target(5000.0) == 980.0
        assert safe.clamp_target(1.0) == 10.0
    assert "outside the hand's range" in caplog.text


def test_force_models_fit_a_servo_law(synthetic_models):
    assert min(synthetic_models.meta["r2"]["rf"]) > 0.99
    assert min(synthetic_models.meta["r2"]["smooth"]) > 0.95
    smooth = synthetic_models.smooth
    np.testing.assert_allclose(smooth.a, K, rtol=0.05)


def test_flat_forest_equals_sklearn_and_is_per_finger():
    from sklearn.ensemble import RandomForestRegressor

    from dextele.grasp.forcemodel import RFForceModel, features

    rng = np.random.default_rng(1)
    theta2 = rng.uniform(0.1, 1.0, (2000, 6))
    theta1 = theta2 + rng.uniform(-0.1, 0.5, (2000, 6))
    force = _fake_force(theta1, theta2) + rng.normal(0, 2, (2000, 6))
    rf = RFForceModel.fit(theta1, theta2, force, n_trees=3, max_depth=8, min_samples_leaf=4, seed=5)
    q1, q2 = theta1[:50] + 0.01, theta2[:50]
    pred = rf.predict(q1, q2)
    x, xq = features(theta1, theta2), features(q1, q2)
    for i in range(6):
        ref = RandomForestRegressor(n_estimators=3, max_depth=8, min_samples_leaf=4, n_jobs=1, random_state=5 + i)
        np.testing.assert_allclose(pred[:, i], ref.fit(x[i], force[:, i]).predict(xq[i]), rtol=1e-5, atol=1e-3)
    # finger i's prediction depends on finger i's command only (diagonal Jacobian)
    shifted = q1.copy()
    shifted[:, 2] += 0.2
    changed = np.abs(rf.predict(shifted, q2) - pred) > 0
    assert changed[:, 2].any() and not changed[:, [0, 1, 3, 4, 5]].any()


def test_mpc_rf_finite_difference_gradient_points_downhill(synthetic_models):
    from dextele_plugins.grasp_policies.mpc_rf import MPCRFPolicy

    pol = MPCRFPolicy(_hand(), model=synthetic_models.rf, lam=0.0)
    theta2 = np.array([0.5, 0.5, 0.5, 0.5, 0.2, 0.5])
    target = target_vector(200.0)
    for offset, sign in ((0.25, +1), (0.02, -1)):   # 500 g: too much -> gradient > 0; 40 g: too little
        x = theta2 + offset
        loss, grad, pred = pol.loss_and_grad(x, x, theta2, np.nan_to_num(target))
        assert np.all(np.sign(grad[GRIP]) == sign)
        loss_after, _, _ = pol.loss_and_grad(x - 0.01 * np.sign(grad), x, theta2, np.nan_to_num(target))
        assert loss_after < loss


@pytest.mark.parametrize("name", ["mpc-rf", "mpc-casadi"])
@pytest.mark.parametrize("start", [0.02, 0.4])
def test_model_policies_drive_force_to_target(synthetic_models, name, start):
    from dextele_plugins.grasp_policies.mpc_casadi import MPCCasadiPolicy
    from dextele_plugins.grasp_policies.mpc_rf import MPCRFPolicy

    hand = _hand()
    pol = (MPCRFPolicy(hand, model=synthetic_models.rf) if name == "mpc-rf"
           else MPCCasadiPolicy(hand, model=synthetic_models.smooth))
    theta2 = np.array([0.6, 0.6, 0.6, 0.6, 0.3, 0.6])   # fingers stopped by a rigid object
    prior = theta2 + start                   # operator squeezes 40 g or 800 g
    pol.reset(target_vector(150.0))
    theta = prior
    forces = []
    for _ in range(60):
        force = _fake_force(theta, theta2)[0]
        forces.append(force[GRIP].copy())
        theta = pol.step(prior, theta2, force)
        assert np.all(_fake_force(theta, theta2)[0, GRIP] <= 1000.0)
    final = np.array(forces[-10:])
    assert abs(final.mean() - 150.0) < 0.05 * 150.0, final.mean(axis=0)
    assert abs(forces[0].mean() - 150.0) > abs(final.mean() - 150.0)


def test_slip_reflex_boosts_on_a_loss_of_grip_and_decays_back():
    from dextele.grasp.policy import SlipReflex

    def grip(g):
        return np.where(GRIP, g, 0.0)

    hand = _hand(dt=0.025)
    rx = SlipReflex(hand, drop=0.1, min_drop_g=6.0, boost=1.5, tau=0.5, settle=0.9, steady_s=0.05, smooth=0.5)
    rx.reset(target_vector(100.0))
    np.testing.assert_array_equal(rx.update(grip(50.0)), target_vector(100.0))   # closing: no boost
    rx.update(grip(130.0))                      # signal 50 + 0.5 * 80 = 90: at 0.9 x target, one cycle
    assert not rx.settled
    rx.update(grip(90.0))                       # 90 again: the second cycle (steady_s = 2 cycles)
    assert rx.settled
    rx.update(grip(92.0))                       # signal 91: 9 g short, less than 10 % of 100 g
    assert rx.fired == 0
    target = rx.update(grip(84.0))              # signal 87.5: 12.5 g short, a loss of grip
    assert rx.fired == 1
    np.testing.assert_allclose(target[GRIP], 150.0)
    assert np.isnan(target[~GRIP]).all()
    rx.update(grip(10.0))                       # not settled again: no second boost; the boost decays
    assert rx.fired == 1
    decay = np.exp(-0.025 / 0.5)
    np.testing.assert_allclose(rx.target[GRIP], 100.0 + 50.0 * decay)
    for _ in range(200):
        rx.update(grip(150.0))
    np.testing.assert_allclose(rx.target[GRIP], 100.0 + 50.0 * decay ** 201)
    assert rx.settled and rx.fired == 1

    # the smallest shortfall that counts: 6 g at a 30 g target (10 % would be 3 g, inside the noise)
    raw = SlipReflex(hand, steady_s=0.025, smooth=1.0)
    raw.reset(target_vector(30.0))
    raw.update(grip(30.0))
    raw.update(grip(25.0))
    assert raw.settled and raw.fired == 0
    raw.update(grip(23.5))
    assert raw.fired == 1
    # the low-pass: one reading 10 g short moves the signal 5 g (no boost), a second one 7.5 g (a boost)
    rx = SlipReflex(hand, smooth=0.5)
    rx.reset(target_vector(30.0))
    for _ in range(rx.steady_cycles):
        rx.update(grip(30.0))
    rx.update(grip(20.0))
    assert rx.settled and rx.fired == 0
    rx.update(grip(20.0))
    assert rx.fired == 1
    # a dropped (NaN) reading is left out of the mean, an all-NaN one changes nothing; the force limit caps
    rx = SlipReflex(hand, boost=3.0, steady_s=0.025, smooth=1.0)
    rx.reset(target_vector(400.0))
    rx.update(grip(400.0))
    np.testing.assert_allclose(rx.update(np.full(6, np.nan))[GRIP], 400.0)
    reading = grip(300.0)
    reading[0] = np.nan
    np.testing.assert_allclose(rx.update(reading)[GRIP], hand.force_limit_g)


@pytest.mark.parametrize("name", ["mpc-rf", "mpc-casadi"])
def test_model_policies_grip_harder_when_the_object_moves_then_return_to_the_target(synthetic_models, name):
    from dextele_plugins.grasp_policies.mpc_casadi import MPCCasadiPolicy
    from dextele_plugins.grasp_policies.mpc_rf import MPCRFPolicy

    hand = _hand()
    if name == "mpc-rf":
        on = MPCRFPolicy(hand, model=synthetic_models.rf)
        off = MPCRFPolicy(hand, model=synthetic_models.rf, slip_reflex=False)
    else:
        on = MPCCasadiPolicy(hand, model=synthetic_models.smooth)
        off = MPCCasadiPolicy(hand, model=synthetic_models.smooth, slip_reflex=False)
    out = {}
    for label, pol in (("on", on), ("off", off)):
        theta2 = np.array([0.6, 0.6, 0.6, 0.6, 0.3, 0.6])
        prior = theta2 + 0.05
        pol.reset(target_vector(100.0))
        theta, forces = prior, []
        for k in range(200):
            if k == 40:
                theta2 = theta2 + np.where(GRIP, 0.02, 0.0)   # the object gives way by 0.02 rad (40 g)
            force = _fake_force(theta, theta2)[0]
            forces.append(force[GRIP].mean())
            theta = pol.step(prior, theta2, force)
        out[label] = np.array(forces)
    assert on.reflex.fired == 1 and off.reflex is None
    assert out["on"][45:60].max() > 130.0 > out["off"][45:60].max()      # it squeezed harder after the slip
    assert abs(out["on"][-10:].mean() - 100.0) < 5.0                     # and relaxed back to the target
    assert abs(out["on"][30:40].mean() - 100.0) < 5.0                    # no boost before the slip


def test_windowed_peak_is_the_largest_sliding_mean():
    from dextele.grasp.trial import windowed_peak

    f = np.zeros((40, 2))
    f[10, 0] = 200.0                      # one 2 ms spike
    f[20:30, 1] = 50.0                    # 20 ms at 50 g
    np.testing.assert_allclose(windowed_peak(f, 10), [20.0, 50.0])
    np.testing.assert_allclose(windowed_peak(f, 1), [200.0, 50.0])
    np.testing.assert_allclose(windowed_peak(f[:5], 10), [0.0, 0.0])


def test_fixed_threshold_and_position():
    from dextele_plugins.grasp_policies.baselines import FixedThresholdPolicy, PositionPolicy

    hand = _hand()
    prior = np.array([0.3, 0.3, 0.3, 0.3, 0.2, 1.0])
    pos = PositionPolicy(hand)
    pos.reset(target_vector(100.0))
    np.testing.assert_array_equal(pos.step(prior, prior, np.zeros(6)), prior)
    ft = FixedThresholdPolicy(hand, speed=0.5)
    ft.reset(target_vector(100.0))
    theta2 = np.full(6, 0.4)
    theta = theta2.copy()
    for _ in range(40):
        theta = ft.step(prior, theta2, _fake_force(theta, theta2)[0])
    f = _fake_force(theta, theta2)[0, GRIP]
    assert np.all(f >= 100.0) and np.all(f <= 100.0 + K * 0.5 * hand.dt + 1e-9)
    assert theta[5] == prior[5]


def test_policies_are_registered_plugins():
    from dextele.grasp.policy import GraspPolicy
    from dextele.plugins import get_registry

    reg = get_registry()
    for name in ("mpc-rf", "mpc-casadi", "fixed-threshold", "position"):
        info = reg.get("grasp_policy", name)
        assert issubclass(info.value, GraspPolicy) and info.origin == "builtin"


class _BrokenVLM:
    name = "broken"

    def ask(self, image, context):
        from dextele.errors import VLMError

        assert image.ndim == 3 and image.dtype == np.uint8
        raise VLMError("no network")


def test_trial_in_mujoco_with_vlm_failure_and_sensor_dropout():
    from dextele.grasp.hand import grasp_hand
    from dextele.grasp.trial import TrialConfig, run_trial, sample_setup
    from dextele_plugins.grasp_policies.baselines import PositionPolicy

    cat = load_catalog()
    config = TrialConfig(dropout=0.2, fallback_target_g=40.0)
    setup = sample_setup(cat, "paper-cup", 3, config)
    result = run_trial(setup, cat.get("paper-cup"), PositionPolicy(grasp_hand().spec(config.control_dt)), _BrokenVLM(),
                       config, record=True)
    assert result.contact_time_s is not None and result.vlm_fallback and result.target_g == 40.0
    assert result.safety_holds > 0
    assert result.trace["force_true"].max() <= grasp_hand().force_limit_g + 1e-6
    assert result.peak_force_g <= grasp_hand().force_limit_g + 1e-6
    assert result.trace["command"].shape == (int(round(config.duration_s / config.control_dt)), 6)


def test_collected_samples_pair_each_command_with_the_reading_it_caused():
    from dextele.grasp.collect import collect_force_data
    from dextele.grasp.hand import grasp_hand

    d = collect_force_data(load_catalog(), 3, seed=1)
    k = grasp_hand().spec(0.025).stiffness_g_per_rad[0]
    u, f = d["theta1"] - d["theta2"], d["force"]
    for i in np.flatnonzero(GRIP):
        ok = np.abs(f[:, i]) < 900                      # below the 1000 g force stop
        # the reading after the command acted follows the servo law; noise 4 g
        assert np.median(np.abs(f[ok, i] - k * u[ok, i])) < 6.0


class _Recorder:
    """A policy that records when it was first asked and returns a fixed, recognisable command."""

    name = "recorder"

    def __init__(self, hand):
        self.hand, self.calls = hand, []

    def reset(self, target_force):
        self.target = target_force

    def step(self, theta1_prior, theta2, force):
        self.calls.append(np.array(force))
        return np.array(theta2) + 0.01


def test_policy_takes_over_in_the_contact_cycle():
    from dextele.grasp.hand import grasp_hand
    from dextele.grasp.trial import TrialConfig, run_trial, sample_setup
    from dextele.vlm.config import make_backend

    cat = load_catalog()
    config = TrialConfig()
    setup = sample_setup(cat, "beer-can", 1, config)
    pol = _Recorder(grasp_hand().spec(config.control_dt))
    result = run_trial(setup, cat.get("beer-can"), pol, make_backend("catalog"), config, record=True)
    k = int(round(result.contact_time_s / config.control_dt))
    tr = result.trace
    assert np.nanmax(tr["force"][k, GRIP]) > config.contact_g            # the reading that showed contact
    assert np.all(tr["force"][:k, GRIP] <= config.contact_g)
    assert len(pol.calls) == len(tr["t"]) - k                           # asked every cycle from then on
    np.testing.assert_allclose(tr["command"][k, GRIP], tr["theta2"][k, GRIP] + 0.01)   # its command, at once
    np.testing.assert_allclose(tr["command"][:k], tr["prior"][:k])     # the operator's before


def _dextele(*args):
    return subprocess.run([sys.executable, "-m", "dextele.cli", *args], capture_output=True, text=True)


def test_cli_bench_one_trial_and_bad_object(tmp_path):
    out = _dextele("grasp", "bench", "--trials", "1", "--objects", "beer-can", "--policies", "mpc-rf,position",
                   "--jobs", "1", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    row = report["policies"]["mpc-rf"]["objects"]["beer-can"]
    assert row["target_g"] == 270.0 and row["trials"] == 1
    assert report["policies"]["mpc-rf"]["step_ms_p50"] > 0
    bad = _dextele("grasp", "sim", "--object", "teapot", "--policy", "position")
    assert bad.returncode == 2 and bad.stderr.startswith("Error: ") and "teapot" in bad.stderr


def test_cli_collect_fit_and_sim_plot(tmp_path):
    data, model, plot = tmp_path / "d.npz", tmp_path / "m.pkl", tmp_path / "f.png"
    assert _dextele("grasp", "collect", "--episodes", "8", "-o", str(data)).returncode == 0
    fit = _dextele("grasp", "fit", str(data), "-o", str(model), "--trees", "4", "--max-depth", "8", "--json")
    assert fit.returncode == 0, fit.stderr
    assert len(json.loads(fit.stdout)["r2"]["rf"]) == 6
    sim = _dextele("grasp", "sim", "--object", "beer-can", "--policy", "mpc-rf", "--model", str(model),
                   "--plot", str(plot), "--json")
    assert sim.returncode == 0, sim.stderr
    assert json.loads(sim.stdout)["target_g"] == 270.0 and plot.stat().st_size > 1000


class _Evil:
    """Unpickling this runs ``os.system`` (the way a hostile pickle executes code)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_hostile_force_model_file_runs_no_code(tmp_path):
    """A ``--model`` pickle naming any callable is refused with one line before anything is called."""
    import pickle

    from click.testing import CliRunner

    from dextele.cli import cli

    marker = tmp_path / "ran"
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"forest": _Evil(marker)}))
    res = CliRunner().invoke(cli, ["grasp", "sim", "--object", "water bottle", "--policy", "mpc-rf",
                                   "--model", str(evil)])
    assert res.exit_code == 2, res.output
    assert f"{evil}: not a DexTele force-model file (it refers to posix.system;" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not marker.exists()

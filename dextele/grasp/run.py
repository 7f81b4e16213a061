"""Running grasp trials for ``dextele grasp sim`` / ``bench`` and the demo: one recorded trial, the benchmark
over policies and objects, and the force plot.

Every policy is built through the plugin registry (``Registry.create("grasp_policy", ...)``), built-ins and
third parties alike; the policy and VLM backend used when none is named are ``registry.yaml``'s defaults.
"""

from __future__ import annotations

import logging
import time

import numpy as np

def simulate_one(object_name: str, policy_name=None, vlm_name=None, seed: int = 0, catalog_path=None,
                 model_path=None, robot=None, side: str = "right", robot_paths=()):
    """One recorded grasp trial of a catalog object (defaults from ``registry.yaml``).

    Args:
        object_name: Catalog object id or label.
        policy_name: Grasp policy (None: ``defaults.grasp_policy``).
        vlm_name: VLM backend (None: ``DEXTELE_VLM_BACKEND``, else ``defaults.vlm_backend``).
        seed: The trial's randomisation seed.
        catalog_path: Object catalog YAML (None: the built-in one).
        model_path: Force-model file for policies built on one (None: the hand's own).
        robot: The robot whose hand grasps (name or folder; None: ``defaults.robot``).
        side: Which of its hands.
        robot_paths: Extra robot folders (``--robot-path``).

    Returns:
        ``(TrialResult, GraspObject, policy)``.
    """
    from dextele.grasp.hand import grasp_hand
    from dextele.grasp.objects import load_catalog
    from dextele.grasp.trial import TrialConfig, run_trial, sample_setup
    from dextele.plugins import default, get_registry
    from dextele.vlm.config import make_backend

    catalog = load_catalog(catalog_path)
    obj = catalog.get(object_name)
    config = TrialConfig()
    hand = grasp_hand(robot, side, tuple(robot_paths))
    policy = get_registry(robot_paths).create("grasp_policy", policy_name or default("grasp_policy"),
                                              hand=hand.spec(config.control_dt), model_path=model_path)
    setup = sample_setup(catalog, object_name, seed, config, hand=hand)
    return run_trial(setup, obj, policy, make_backend(vlm_name), config, record=True), obj, policy


def plot_forces(result, hand, label: str, path) -> None:
    """Each gripping actuator's force curve against the target (PNG at ``path``, written atomically).

    Args:
        result: A recorded :class:`~dextele.grasp.trial.TrialResult` (``record=True``).
        hand: The :class:`~dextele.grasp.policy.HandSpec` it ran with (its actuator names and grip).
        label: The object's label, in the title.
        path: The PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dextele.io import atomic_path

    tr = result.trace
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for i in np.flatnonzero(hand.grip):
        ax.plot(tr["t"], tr["force_true"][:, i], label=hand.actuators[i], lw=1.4)
    if result.target_g is not None:
        ax.axhline(result.target_g, color="k", ls="--", lw=1, label=f"target {result.target_g:.0f} g")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("finger force [g]")
    ax.set_title(f"{label}, {result.policy}: Dev {result.dev_pct:.1f} %, Osc {result.osc_pct:.1f} %, "
                 f"{'success' if result.success else 'failed'}")
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def bench_task(args):
    """The trials of one (policy, object) of :func:`bench_policies` (in a worker process or this one).

    Args:
        args: ``(policy name, object id, trials, catalog path, model path, VLM backend name, robot, side,
            robot paths)``.

    Returns:
        ``(policy name, object id, [(TrialResult.summary(), step_ms)] per trial)``, trial ``i`` seeded ``i``.
    """
    policy_name, object_id, trials, catalog_path, model_path, vlm_name, robot, side, robot_paths = args
    from dextele.grasp.hand import grasp_hand
    from dextele.grasp.objects import load_catalog
    from dextele.grasp.trial import TrialConfig, run_trial, sample_setup
    from dextele.plugins import get_registry
    from dextele.vlm.config import make_backend

    logger = logging.getLogger("dextele")
    level = logger.level
    logger.setLevel(logging.ERROR)  # the trials' warnings, only while they run (--jobs 1 runs them in this process)
    try:
        catalog = load_catalog(catalog_path)
        config = TrialConfig()
        hand = grasp_hand(robot, side, tuple(robot_paths))
        policy = get_registry(robot_paths).create("grasp_policy", policy_name, hand=hand.spec(config.control_dt),
                                                  model_path=model_path)
        backend = make_backend(vlm_name)
        out = []
        for seed in range(trials):
            setup = sample_setup(catalog, object_id, seed, config, hand=hand)
            r = run_trial(setup, catalog.get(object_id), policy, backend, config)
            out.append((r.summary(), r.step_ms))
    finally:
        logger.setLevel(level)
    return policy_name, object_id, out


def bench_policies(names, objects, trials: int, catalog_path=None, model_path=None, vlm_name=None, jobs: int = 2,
                   ray_address=None, robot=None, side: str = "right", robot_paths=()) -> dict:
    """The paper's two tables for each policy over the objects, with policy step latency and wall time.

    Every (policy, object) is one task of ``trials`` trials seeded by their index, so the tables are the same
    whatever runs them (``jobs`` worker processes, or Ray at ``ray_address``). Shows a progress bar.

    Args:
        names: Grasp policy names (each checked against the registry before any trial runs).
        objects: Catalog object ids.
        trials: Trials per object and policy.
        catalog_path: Object catalog YAML (None: the built-in one).
        model_path: Force-model file for policies built on one.
        vlm_name: VLM backend (None: the default).
        jobs: Worker processes (1: this process).
        ray_address: Run the tasks on Ray instead.
        robot: The robot whose hand grasps (name or folder; None: ``defaults.robot``).
        side: Which of its hands.
        robot_paths: Extra robot folders (``--robot-path``).

    Returns:
        ``{"trials", "wall_s" [s], "jobs", "hand", "policies": {name: {"objects": {id: row}, "mean_success",
        "mean_dev_pct", "mean_osc_pct", "step_ms_p50", "step_ms_p95"}}}``; a row holds the mean VLM target
        [g], mean Dev and Osc [%] and the counts of secure, successful and damaged trials.

    Raises:
        PluginError: an unknown policy, or one that does not subclass ``GraspPolicy``.
    """
    from dextele.batch.executor import make_executor, map_ordered
    from dextele.grasp.hand import grasp_hand
    from dextele.grasp.objects import load_catalog
    from dextele.plugins import get_registry
    from dextele.progress import advance, progress_bar

    catalog = load_catalog(catalog_path)
    registry = get_registry(robot_paths)
    for p in names:
        registry.plugin_class("grasp_policy", p)
    hand = grasp_hand(robot, side, tuple(robot_paths))   # an unknown robot or one without a hand model fails here
    paths = tuple(str(p) for p in robot_paths)
    tasks = [(p, o, trials, catalog_path, model_path, vlm_name, robot, side, paths) for p in names for o in objects]
    start = time.perf_counter()
    executor = make_executor(jobs, ray_address)
    try:  # every trial is seeded by its index: the same results wherever the tasks run
        with progress_bar(len(tasks) * trials, "grasp bench", unit="trial"):
            results = map_ordered(executor, bench_task, [(t,) for t in tasks], on_done=lambda i, r: advance(trials))
    finally:
        executor.shutdown()
    wall = time.perf_counter() - start
    report = {"trials": trials, "wall_s": wall, "jobs": jobs, "hand": hand.name, "policies": {}}
    for p in names:
        rows, steps = {}, []
        for pol, oid, out in results:
            if pol != p:
                continue
            s = [o[0] for o in out]
            for o in out:
                steps += o[1]
            targets = [x["target_g"] for x in s if x["target_g"] is not None]
            rows[oid] = {
                "target_g": float(np.mean(targets)) if targets else None,
                "dev_pct": nanmean([x["dev_pct"] for x in s]), "osc_pct": nanmean([x["osc_pct"] for x in s]),
                "secure": sum(x["secure"] for x in s), "success": sum(x["success"] for x in s),
                "damaged": sum(x["damaged"] for x in s), "trials": len(s),
                "spike_over_damage": sum(x["spike_force_g"] > catalog.get(oid).damage_force_g for x in s),
            }
        report["policies"][p] = {
            "objects": rows, "mean_success": float(np.mean([r["success"] for r in rows.values()])),
            "mean_dev_pct": nanmean([r["dev_pct"] for r in rows.values()]),
            "mean_osc_pct": nanmean([r["osc_pct"] for r in rows.values()]),
            "step_ms_p50": float(np.percentile(steps, 50)) if steps else None,
            "step_ms_p95": float(np.percentile(steps, 95)) if steps else None,
        }
    return report


def nanmean(values) -> float:
    """Mean of the finite values (None and NaN skipped); NaN when there is none."""
    vals = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")

"""A scripted reach-grasp-lift-place session with the robot's own hands, and seeded trials of it.

The script is what an operator does, as commands of the robot's joints at the loop's frame rate: from the
neutral pose each arm reaches a pre-grasp pose beside the object (:attr:`ScriptTiming.approach`, in the
table frame: behind the palm and towards the wrist), coming down from up to :attr:`ScriptTiming.hover_m`
above it when the straight way would take a finger into the table. It turns the hand part of the way into
its pre-shape (an Inspire's thumb rotating into opposition), approaches the object, turns it the rest of the
way, closes the hand over ``close_s`` to the operator's grasp posture (drawn per trial, as in ``dextele grasp
sim``: by itself it squeezes too hard or too softly), lifts ``lift_m``, holds, lowers the object until it
touches its table (:class:`TouchDown`), opens the gripping fingers back to the pre-shape (the thumb still in
opposition: turned back with the object between the fingers, it levered a sponge into the index finger
past its damage force), waits for the fingers to clear the object and backs away, turning the hand back to
the neutral pose on the way.
Arm waypoints are solved by damped least squares on the robot's kinematics
(:class:`dextele.grasp.robot_scene.ArmIK`) and joined by minimum-jerk segments in joint space; every command
then passes through the robot's motion limiter (:class:`dextele.retarget.limiter.MotionLimiter`), as in the
live loop.

:func:`run_scene_trial` runs one session through :class:`dextele.grasp.hand_control.HandGrasp` on each hand
with an object, in one :class:`~dextele.grasp.robot_scene.RobotGraspScene`; :func:`scene_bench` (``dextele
grasp scene``) runs seeded trials per object (both hands at once, each with its own object) and tabulates
success per hand.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from dextele.grasp.objects import Catalog
from dextele.grasp.hand import OBJECT_Y, SCENE_MIRROR, hand_of
from dextele.grasp.robot_scene import ArmIK, HandPlan, RobotGraspScene, grasp_hands, physics_steps, plan_grasp
from dextele.grasp.sim import Placement
from dextele.grasp.trial import TrialConfig, sample_setup


SWEEP_CLEARANCE_M = np.array([0.01, 0.01, 0.005])
"""[m] how far a finger frame must stay from the table on the way in (x, y: about a finger link's radius; z:
above its top) for the script to take the straight way."""


@dataclass(frozen=True)
class ScriptTiming:
    """Durations of the script's phases [s] (``<phase>_s``, in the order of :func:`script`), the lift height
    ``lift_m`` [m], the pre-grasp offset ``approach`` (x, y, z in the right hand's table frame, mirrored for
    the left) [m], the highest hover ``hover_m`` [m] and how far a hover may back away from the table
    ``hover_back_m`` [m], and ``thumb_early``: the fraction of the pre-shape's turn
    done before the approach."""

    settle_s: float = 0.3
    rise_s: float = 1.2
    reach_s: float = 0.8
    turn_s: float = 0.3
    approach_s: float = 0.8
    preshape_s: float = 0.6
    close_s: float = 0.8
    squeeze_s: float = 0.5
    lift_s: float = 0.5
    lift_m: float = 0.05
    hold_s: float = 1.5
    lower_s: float = 0.6
    release_s: float = 0.5
    clear_s: float = 0.4
    retreat_s: float = 0.8
    approach: tuple[float, float, float] = (-0.05, 0.05, 0.01)
    hover_m: float = 0.15
    hover_back_m: float = 0.1
    thumb_early: float = 0.5


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def waypoints(robot, plan: HandPlan, timing: ScriptTiming, obj=None) -> dict[str, np.ndarray]:
    """Arm configurations [N] of one hand's script: ``pre`` (beside the grasp, ``approach`` in the table
    frame), ``grasp``, ``lift`` (``lift_m`` straight up, solved from the plan's own lift, so a plan made
    for this lift height (:func:`plan_grasp` ``lift_m``) keeps a five-joint arm's hand from turning),
    and ``hover``: when the straight way from the neutral pose to ``pre`` would
    take a finger into ``obj``'s table (default: a 20 cm table), the lowest of three heights up to
    ``hover_m`` above ``pre`` from which both legs of the way stay clear of it; else (or when none does,
    as for an arm that cannot keep the hand level that high) ``pre`` itself."""
    from dextele.grasp.robot_scene import table_box

    ik = ArmIK(robot, plan.side)
    p, R = plan.T_root_base[:3, 3], plan.T_root_base[:3, :3]
    up = np.array([0.0, 0.0, 1.0])
    up_in_base = ik.hand.T_scene_base[:3, :3].T @ up
    offset = plan.T_root_table[:3, :3] @ (np.asarray(timing.approach) * SCENE_MIRROR[plan.side])
    pre = ik.reach(plan.q_grasp, p + offset, R, up_in_base)
    lift = ik.reach(plan.q_lift, p + timing.lift_m * up, R, up_in_base)
    centre, half = table_box(obj) if obj is not None else (np.array([0.1, OBJECT_Y, -0.1]), np.full(3, 0.1))
    hover = pre
    if _sweeps_table(robot, plan, robot.neutral, pre, centre, half):
        # over the table: the lowest hover (up to hover_m) from which both legs of the way stay clear of it,
        # right above pre, else backed away from the table (for a hand whose fingers stick out towards it
        # when the arm comes up from below the table's edge)
        away = plan.T_root_table[:3, :3] @ np.array([-1.0, 0.0, 0.0])
        candidates = [(back, height) for back in (0.0, timing.hover_back_m)
                      for height in np.linspace(timing.hover_m / 3, timing.hover_m, 3)]
        for back, height in candidates:
            candidate = ik.reach(pre, p + offset + height * up + back * away, R, up_in_base)
            if not (_sweeps_table(robot, plan, robot.neutral, candidate, centre, half)
                    or _sweeps_table(robot, plan, candidate, pre, centre, half)):
                hover = candidate
                break
    return {"hover": hover, "pre": pre, "grasp": plan.q_grasp, "lift": lift}


def _sweeps_table(robot, plan: HandPlan, q_from: np.ndarray, q_to: np.ndarray, centre: np.ndarray,
                  half: np.ndarray, samples: int = 24) -> bool:
    """Whether the straight joint-space path ``q_from`` -> ``q_to`` [N] takes a finger of the plan's hand
    into the table (``centre`` [3] and ``half`` [3] in the right hand's table frame, mirrored for the left;
    :data:`SWEEP_CLEARANCE_M` around it): then the reach goes over the table instead."""
    from dextele.robot.kinematics import kinematics_of

    kin = kinematics_of(robot)
    fingers = robot.descriptor.hands[plan.side].fingers.values()
    frames = [name for f in fingers for name in (f.base, f.middle, f.tip)]
    T_table_root = np.linalg.inv(plan.T_root_table)
    centre = centre * SCENE_MIRROR[plan.side]
    for s in np.linspace(0.0, 1.0, samples):
        points, _ = kin.pin_fk(q_from + _min_jerk(np.array(s)) * (q_to - q_from), frames)
        local = points @ T_table_root[:3, :3].T + T_table_root[:3, 3]
        inside = np.all(np.abs(local - centre) < half + SWEEP_CLEARANCE_M, axis=1)
        if inside.any():
            return True
    return False


def script(robot, plans: dict[str, HandPlan], postures: dict[str, np.ndarray], fps: float,
           timing: ScriptTiming = ScriptTiming(), arm_waypoints: dict[str, dict] | None = None
           ) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
    """The session's joint commands before the motion limiter.

    Args:
        robot: The robot.
        plans: ``{side: HandPlan}`` of the hands that grasp (the others stay neutral).
        postures: ``{side: [A]}`` the operator's grasp posture of each hand [rad] (actuator order; its
            non-gripping actuators, e.g. a thumb's rotation, are the pre-shape the hand turns to first).
        fps: Frame rate [1/s].
        timing: Phase durations and approach offsets.
        arm_waypoints: ``{side: waypoints(...)}`` already solved (default: solved here).

    Returns:
        ``(q [T, N], phases)``: commands and ``{phase: (first frame, end frame)}``.
    """
    from dextele.grasp.robot_scene import hand_actuator_indices

    names = robot.descriptor.actuated_joints
    phases: dict[str, tuple[int, int]] = {}
    order = ["settle", "rise", "reach", "turn", "approach", "preshape", "close", "squeeze", "lift", "hold", "lower", "release",
             "clear", "retreat"]
    k = 0
    for phase in order:
        n = max(1, int(round(getattr(timing, f"{phase}_s") * fps)))
        phases[phase] = (k, k + n)
        k += n
    T = k
    q = np.tile(robot.neutral, (T, 1))
    for side, plan in plans.items():
        arm = np.array([names.index(j) for j in robot.descriptor.arm_joints(side)])
        grasp = hand_of(robot, side)
        hand = hand_actuator_indices(grasp)
        w = (arm_waypoints or {}).get(side) or waypoints(robot, plan, timing)
        # arm: waypoint at the end of each phase
        at = {"settle": robot.neutral, "rise": w["hover"], "reach": w["pre"], "turn": w["pre"],
              "approach": w["grasp"], "preshape": w["grasp"],
              "close": w["grasp"], "squeeze": w["grasp"], "lift": w["lift"], "hold": w["lift"],
              "lower": w["grasp"], "release": w["grasp"], "clear": w["grasp"], "retreat": w["pre"]}
        previous = robot.neutral
        posture = np.asarray(postures[side], dtype=float)
        rest = robot.neutral[hand]
        thumb = grasp.open_pose(posture)        # the pre-shape: the non-gripping actuators turned first
        closed = posture
        for phase in order:
            a, b = phases[phase]
            s = _min_jerk((np.arange(a, b) - a + 1) / (b - a))[:, None]
            q[a:b, arm] = previous[arm] + s * (at[phase][arm] - previous[arm])
            previous = at[phase]
            if phase in ("settle", "rise", "reach"):
                q[a:b, hand] = rest
            elif phase == "turn":
                q[a:b, hand] = rest + s * timing.thumb_early * (thumb - rest)
            elif phase == "approach":
                q[a:b, hand] = rest + timing.thumb_early * (thumb - rest)
            elif phase == "preshape":
                q[a:b, hand] = rest + (timing.thumb_early + s * (1 - timing.thumb_early)) * (thumb - rest)
            elif phase == "close":
                q[a:b, hand] = thumb + s * (closed - thumb)
            elif phase in ("squeeze", "lift", "hold", "lower"):
                q[a:b, hand] = closed
            elif phase == "release":  # the gripping fingers open; the thumb keeps its opposition ...
                q[a:b, hand] = thumb + (closed - thumb) * (1 - s)
            elif phase == "clear":
                q[a:b, hand] = thumb
            else:  # ... and turns back as the hand backs away (the approach's turn, reversed)
                q[a:b, hand] = thumb + s * (rest - thumb)
    return q, phases


CARRIED_M = 0.01
"""[m] an object at least this far above where it rests on its table is carried (the lift is 5 cm)."""


class TouchDown:
    """The operator's put-down, closed on what they see: each arm lowers its held object until the object
    touches its table while still in the hand, then stays there while the hand opens and the fingers clear,
    and backs away from there. An object that is not carried when the put-down begins (it slipped out and
    stands or lies on its table, more than :data:`CARRIED_M` lower than lifted) changes nothing: the arm
    goes down as scripted. (The script alone lowers to the grasp height; an object that slid a few
    millimetres down in the grip during the lift was then pressed into the table, and a paper cup crushed.)

    Args:
        robot: The robot.
        phases: :func:`script`'s phases.
        sides: The hands that grasp.
        put_down: [N] the script's target through the release and the clearing (its put-down pose).
    """

    def __init__(self, robot, phases: dict[str, tuple[int, int]], sides, put_down: np.ndarray):
        slices = robot.descriptor.joint_slices()
        self.arm = {side: slices[f"{side}_arm"] for side in sides}
        self.lower, self.clear, self.retreat = phases["lower"], phases["clear"], phases["retreat"]
        self.put_down = np.asarray(put_down, dtype=float)
        self.carried: dict[str, bool] = {}     # side -> its object is in the hand as the put-down begins
        self.at: dict[str, np.ndarray] = {}     # side -> the arm command when its object touched the table

    def target(self, k: int, target: np.ndarray, scene, last: np.ndarray | None) -> np.ndarray:
        """Frame ``k``'s joint target [N]: the script's ``target``, with each arm that has put its object
        down held where it touched (``last``: the command sent in frame ``k − 1``; ``scene``: a
        :class:`~dextele.grasp.robot_scene.RobotGraspScene`)."""
        out = target
        for side, idx in self.arm.items():
            if k == self.lower[0]:  # carried: still well above its table when the put-down begins
                self.carried[side] = scene.object_height(side) > CARRIED_M
            if (side not in self.at and self.carried.get(side) and self.lower[0] < k < self.clear[1]
                    and scene.object_on_table(side) and scene.contacts(side).any()):
                self.at[side] = last[idx].copy()
            if side not in self.at:
                continue
            out = out.copy() if out is target else out
            if k < self.clear[1]:
                out[idx] = self.at[side]
            elif k < self.retreat[1]:  # backing away: from where it stopped to the script's retreat pose
                a, b = self.retreat
                out[idx] = target[idx] + (1.0 - (k - a + 1) / (b - a)) * (self.at[side] - self.put_down[idx])
        return out


@dataclass
class SceneTrial:
    """One scripted session: the per-hand verdicts and what the loop commanded."""

    robot: str
    policy: str
    seed: int
    verdicts: dict
    q_command: np.ndarray
    phases: dict

    def summary(self) -> dict:
        """JSON-ready result."""
        return {"robot": self.robot, "policy": self.policy, "seed": self.seed,
                "hands": {side: v.summary() for side, v in self.verdicts.items()}}


def run_scene_trial(robot, catalog: Catalog, objects: dict[str, str], policy_factory: Callable, vlm,
                    seed: int = 0, fps: float | None = None, plans: dict[str, HandPlan] | None = None,
                    timing: ScriptTiming = ScriptTiming(), config: TrialConfig = TrialConfig(),
                    randomise: bool = True, on_frame: Optional[Callable] = None,
                    arm_waypoints: dict[str, dict] | None = None) -> SceneTrial:
    """Run the scripted session once.

    Args:
        robot: The robot.
        catalog: The object catalog.
        objects: ``{side: object id}`` (one or both hands).
        policy_factory: ``HandSpec -> GraspPolicy`` (a new policy per hand).
        vlm: A VLM backend.
        seed: Seed of the randomisation (object pose, mass, friction, the operator's posture, sensor noise).
        fps: Control rate [1/s] (default: ``1 / config.control_dt``, the rate of ``dextele grasp sim``).
        plans: Grasp plans per side (default: :func:`~dextele.grasp.robot_scene.plan_grasp`).
        randomise: Draw placements and postures from ``seed`` (False: nominal placement, mid posture).
        on_frame: Called as ``on_frame(k, q_command, scene)`` after every frame (recording, viewing).
        arm_waypoints: ``{side: waypoints(...)}`` already solved for ``plans`` and ``timing``.
    """
    from dextele.grasp.hand_control import HandGrasp
    from dextele.retarget.limiter import MotionLimiter, MotionLimits

    fps = 1.0 / config.control_dt if fps is None else float(fps)
    plans = dict(plans or {})
    for side in objects:
        if side not in plans:
            plans[side] = plan_grasp(robot, side, lift_m=timing.lift_m)
    grasp = {side: hand_of(robot, side) for side in objects}
    setups = {side: sample_setup(catalog, objects[side], seed * 2 + (side == "right"), config, hand=grasp[side])
              for side in objects}
    placements = {side: s.placement if randomise else Placement() for side, s in setups.items()}
    postures = {}
    for side, s in setups.items():
        if randomise:
            postures[side] = s.operator_posture
        else:
            lo, hi = grasp[side].limits.T
            postures[side] = grasp[side].open_pose(lo + 0.5 * (hi - lo))
    if arm_waypoints is None:
        arm_waypoints = {side: waypoints(robot, plans[side], timing, catalog.get(objects[side])) for side in objects}
    targets, phases = script(robot, {side: plans[side] for side in objects}, postures, fps, timing, arm_waypoints)
    limiter = MotionLimiter(MotionLimits.from_robot(robot), fps, start=robot.neutral)
    any_setup = next(iter(setups.values()))
    scene = RobotGraspScene(robot, {side: catalog.get(objects[side]) for side in objects}, plans, placements,
                            force_noise_g=any_setup.force_noise_g, angle_noise_rad=any_setup.angle_noise_rad,
                            seed=any_setup.noise_seed)
    try:
        hands = {side: HandGrasp(scene, side, policy_factory(grasp[side].spec(1.0 / fps)), vlm, config,
                                 object_id=catalog.id_of(objects[side])) for side in objects}
        n_sub = physics_steps(fps)
        commands = np.empty_like(targets)
        touch = TouchDown(robot, phases, objects, targets[phases["clear"][1] - 1])
        for k, target in enumerate(targets):
            q = limiter.step(touch.target(k, target, scene, commands[k - 1] if k else None))
            for side, hg in hands.items():
                q[scene.index[side]] = hg.command(q[scene.index[side]], k)
            forces = scene.step(q, n_sub)
            for side, hg in hands.items():
                hg.observe(forces[side])
            commands[k] = q
            if on_frame is not None:
                on_frame(k, q, scene)
        verdicts = {side: hg.finish() for side, hg in hands.items()}
        name = getattr(next(iter(hands.values())).policy, "name", "")
    finally:
        scene.close()
    return SceneTrial(robot=robot.name, policy=name, seed=seed, verdicts=verdicts, q_command=commands,
                      phases=phases)


def scene_bench_task(args) -> tuple[str, list[dict]]:
    """One object's seeded trials (a worker's task): ``(object id, [{side: verdict summary}, ...])``.

    ``args`` = ``(robot name or folder, robot paths, policy name, object id, sides, trials, catalog path,
    force-model path, VLM backend name)``; policies and the backend come from the plugin registry.
    """
    import logging

    from dextele.grasp.objects import load_catalog
    from dextele.plugins import get_registry
    from dextele.robot import load_robot
    from dextele.vlm.config import make_backend

    robot_name, robot_paths, policy_name, object_id, sides, trials, catalog_path, model_path, vlm_name = args
    logger = logging.getLogger("dextele")
    level = logger.level
    logger.setLevel(logging.ERROR)  # the trials' warnings, only while they run
    try:
        robot = load_robot(robot_name, robot_paths)
        catalog = load_catalog(catalog_path)
        backend = make_backend(vlm_name)
        registry = get_registry(robot_paths)
        plans = {side: plan_grasp(robot, side) for side in sides}
        arm_waypoints = {side: waypoints(robot, plans[side], ScriptTiming(), catalog.get(object_id)) for side in sides}
        out = []
        for seed in range(trials):
            trial = run_scene_trial(
                robot, catalog, {side: object_id for side in sides},
                lambda hand: registry.create("grasp_policy", policy_name, hand=hand, model_path=model_path), backend,
                seed=seed, plans=plans, arm_waypoints=arm_waypoints)
            out.append({side: v.summary() for side, v in trial.verdicts.items()})
    finally:
        logger.setLevel(level)
    return object_id, out


def scene_bench(robot: str, robot_paths, policy_name: str | None, objects: Sequence[str], sides: Sequence[str],
                trials: int, catalog_path=None, model_path=None, vlm_name=None, jobs: int = 2) -> dict:
    """Seeded scripted trials per object, objects spread over ``jobs`` worker processes (with a progress bar).

    Returns:
        ``{"robot", "policy", "trials", "hands", "wall_s", "objects": {id: {side: {"success", "held",
        "damaged", "placed", "trials", "verdicts"}}}}``.
    """
    import time

    from dextele.batch.executor import make_executor, map_ordered
    from dextele.plugins import default, get_registry
    from dextele.progress import advance, progress_bar
    from dextele.robot import load_robot

    grasp_hands(load_robot(robot, robot_paths))  # a bad robot, or one without a hand model, fails here in one line
    policy_name = policy_name or default("grasp_policy")
    get_registry(robot_paths).plugin_class("grasp_policy", policy_name)
    tasks = [(robot, tuple(robot_paths), policy_name, o, tuple(sides), trials, catalog_path, model_path, vlm_name)
             for o in objects]
    start = time.perf_counter()
    executor = make_executor(jobs, None)
    try:
        with progress_bar(len(tasks) * trials, "grasp scene", unit="trial"):
            results = map_ordered(executor, scene_bench_task, [(t,) for t in tasks],
                                  on_done=lambda i, r: advance(trials))
    finally:
        executor.shutdown()
    report = {"robot": robot, "policy": policy_name, "trials": trials, "hands": list(sides),
              "wall_s": time.perf_counter() - start, "objects": {}}
    for oid, out in results:
        row = {}
        for side in sides:
            cells = [trial[side] for trial in out]
            row[side] = {"success": sum(c["success"] for c in cells), "held": sum(c["held"] for c in cells),
                         "damaged": sum(c["damaged"] for c in cells), "placed": sum(bool(c["placed"]) for c in cells),
                         "trials": len(cells), "verdicts": [c["verdict"] for c in cells]}
        report["objects"][oid] = row
    return report

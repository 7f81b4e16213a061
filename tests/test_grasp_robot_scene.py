"""The robot's own hands in one MuJoCo scene (dextele.grasp.robot_scene): where the objects stand, that they stay
there, that the arms track their commands, and that each hand meets its object as the free-hand scene does."""

import numpy as np
import pytest

pytest.importorskip("mujoco")

from dextele.grasp.objects import load_catalog  # noqa: E402
from dextele.grasp.hand import GraspHand  # noqa: E402
from dextele.grasp.robot_scene import RobotGraspScene, plan_grasp  # noqa: E402
from dextele.grasp.sim import Placement, object_pose  # noqa: E402
from dextele.robot import load_robot  # noqa: E402


@pytest.fixture(scope="module")
def yumi():
    return load_robot("yumi")


@pytest.fixture(scope="module")
def plans(yumi):
    return {side: plan_grasp(yumi, side, seeds=2) for side in ("left", "right")}


@pytest.fixture(scope="module")
def scene(yumi, plans):
    catalog = load_catalog()
    s = RobotGraspScene(yumi, {"left": catalog.get("water-bottle"), "right": catalog.get("plastic-mango")}, plans)
    yield s
    s.close()


def test_plan_keeps_the_hand_level_in_reach(yumi, plans):
    for side, plan in plans.items():
        assert plan.up_error_deg < 0.5
        # the table frame is level and the hand base sits in it where the free-hand scene has it
        T = plan.T_root_table
        np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(np.linalg.inv(T) @ plan.T_root_base, GraspHand(yumi, side).T_scene_base, atol=2e-3)
        # the plan's configuration puts the hand base where the plan says (Pinocchio FK)
        from dextele.robot.kinematics import kinematics_of

        pos, rot = kinematics_of(yumi).pin_fk(plan.q_grasp, [GraspHand(yumi, side).base_link])
        np.testing.assert_allclose(pos[0], plan.T_root_base[:3, 3], atol=1e-9)
    # in front of the robot, the left hand on the left
    assert plans["left"].T_root_base[0, 3] > 0.2 and plans["left"].T_root_base[1, 3] > 0 > plans["right"].T_root_base[1, 3]


def test_object_meets_the_hand_as_in_the_free_hand_scene(yumi, plans, scene):
    from dextele.grasp.sim import HandSim

    catalog = load_catalog()
    scene.reset(plans["right"].q_grasp)
    free = HandSim(catalog.get("plastic-mango"))
    try:
        np.testing.assert_allclose(scene.object_in_hand("right"), free.object_in_hand(), atol=2e-3)
    finally:
        free.close()
    # the left hand's scene is the right one mirrored: same distance from the palm, the index side flipped
    scene.reset(plans["left"].q_grasp)
    T = object_pose(catalog.get("water-bottle"), "left", Placement())
    expected = (np.linalg.inv(GraspHand(yumi, "left").T_scene_base) @ T)[:3, 3]
    np.testing.assert_allclose(scene.object_in_hand("left"), expected, atol=2e-3)


def test_objects_stay_on_their_tables_and_arms_track(yumi, plans, scene):
    q = yumi.neutral.copy()
    names = yumi.descriptor.actuated_joints
    arms = []
    for side in ("left", "right"):
        arm = [names.index(j) for j in yumi.descriptor.arm_joints(side)]
        arms += arm
        q[arm] = plans[side].q_grasp[arm] * 0.3 + yumi.neutral[arm] * 0.7   # away from the objects
    scene.reset()
    for _ in range(40):
        scene.step(q, 20)
    for side in ("left", "right"):
        assert abs(scene.object_height(side)) < 2e-3, side          # no toppling, no sinking
        assert scene.object_offset_on_table(side) < 1e-3, side
        assert scene.object_tilt_deg(side) < 1.0, side
        assert not scene.contacts(side).any()
        assert scene.object_on_table(side), side
    # position servos with gravity compensation: the arms settle on the command
    np.testing.assert_allclose(scene.q()[arms], q[arms], atol=5e-3)


def test_a_five_joint_arm_lifts_its_hand_straight_up_without_turning_it():
    """H1's arm has five joints: the plan chooses a grasp pose from which the script's lift (a straight line in
    joint space to the plan's lift configuration) raises the hand 5 cm without turning it."""
    from pinocchio import log3

    from dextele.grasp.robot_scene import ArmIK

    h1 = load_robot("unitree-h1")
    for side in ("left", "right"):
        plan = plan_grasp(h1, side, seeds=2)
        ik = ArmIK(h1, side)
        assert len(ik.arm) == 5
        assert plan.up_error_deg < 1.0 and plan.lift_turn_deg < 1.0
        p0, R0, _ = ik.pose(plan.q_grasp)
        for s in (0.25, 0.5, 0.75, 1.0):
            p, R, _ = ik.pose(plan.q_grasp + s * (plan.q_lift - plan.q_grasp))
            np.testing.assert_allclose(p - p0, [0.0, 0.0, s * plan.lift_m], atol=3e-3)
            assert np.degrees(np.linalg.norm(log3(R @ R0.T))) < 1.0


def test_the_hand_firmware_ramps_a_new_command_in_over_the_frame(yumi, plans, scene, monkeypatch):
    """The operator closing the fingers in free air at 3 % of their range per 25 ms frame (an operator's
    closing ramp at its fastest): each command stepped in at once, the servos' readings jump to about
    90 g (a paper cup's damage force) in the first physics step of every frame; ramped in over the frame
    (the hand's firmware), they stay near the 35 g it takes to move the fingers that fast."""
    from dextele.grasp import robot_scene

    hand = GraspHand(yumi, "right")
    fingers = hand.grip & (np.diff(hand.limits, axis=1)[:, 0] > 1.0)     # the four fingers, not the thumb
    index = scene.index["right"][fingers]
    step = 0.03 * np.diff(hand.limits, axis=1)[fingers, 0]
    peaks = {}
    for ramp in (False, True):
        monkeypatch.setattr(robot_scene, "HAND_COMMAND_RAMP", ramp)
        scene.reset()
        q = yumi.neutral.copy()
        forces = []
        for _ in range(8):
            q[index] += step
            forces.append(scene.step(q, 12)["right"][:, fingers])
        peaks[ramp] = np.concatenate(forces[4:]).max()
        np.testing.assert_allclose(scene.angles("right")[fingers], q[index], atol=0.03)   # both follow
    assert peaks[False] > 85.0 and peaks[True] < 50.0


def test_the_way_in_backs_away_when_a_finger_would_strike_the_table_edge():
    """The example robot's thumb stands 8 cm out of the palm: coming up from a hanging arm it would pass the
    table's edge within a link's radius, whatever the hover height, so the hover backs away from the table."""
    from pathlib import Path

    from dextele.grasp.robot_scene import table_box
    from dextele.grasp.scripted import ScriptTiming, _sweeps_table, waypoints
    from dextele.robot.kinematics import kinematics_of

    robot = load_robot(Path(__file__).resolve().parents[1] / "examples" / "robots" / "threefinger")
    plan = plan_grasp(robot, "right", seeds=2)
    box = load_catalog().get("paper-box")
    centre, half = table_box(box)
    w = waypoints(robot, plan, ScriptTiming(), box)
    assert _sweeps_table(robot, plan, robot.neutral, w["pre"], centre, half)        # the straight way is not clear
    assert not _sweeps_table(robot, plan, robot.neutral, w["hover"], centre, half)  # both legs via the hover are
    assert not _sweeps_table(robot, plan, w["hover"], w["pre"], centre, half)
    base = GraspHand(robot, "right").base_link
    T = np.linalg.inv(plan.T_root_table)
    at = {k: (T @ np.append(kinematics_of(robot).pin_fk(w[k], [base])[0][0], 1.0))[:3] for k in ("hover", "pre")}
    assert at["hover"][0] < at["pre"][0] - 0.05 and at["hover"][2] > at["pre"][2]   # behind the palm and above


def test_object_on_table_is_the_contact_between_them(yumi, plans, scene):
    scene.reset()
    for _ in range(10):
        scene.step(yumi.neutral, 20)
    assert scene.object_on_table("left") and scene.object_on_table("right")
    adr = scene.model.jnt_qposadr[scene.model.joint("object:left").id]
    scene.data.qpos[adr + 2] += 0.05  # lifted 5 cm off its table
    scene.mujoco.mj_forward(scene.model, scene.data)
    assert not scene.object_on_table("left") and scene.object_on_table("right")
    scene.reset()


def test_the_put_down_stops_where_the_object_touches_the_table(yumi):
    """The scripted operator lowers until the object in the hand touches its table, holds the arm there
    through the release and the clearing, and backs away from there to the script's retreat pose; the other
    arm (its object dropped) and both hands follow the script."""
    from dextele.grasp.scripted import TouchDown

    phases = {"lift": (0, 10), "lower": (10, 20), "release": (20, 25), "clear": (25, 30), "retreat": (30, 40)}
    names = yumi.descriptor.actuated_joints
    left = [names.index(j) for j in yumi.descriptor.arm_joints("left")]
    rng = np.random.default_rng(0)
    targets = yumi.neutral + np.cumsum(rng.normal(0, 0.01, (40, len(names))), axis=0)

    class Seen:  # the left object touches down in frame 14; the right one rests on its table before the lift
        # and after it was dropped (frame 16, landing in 17), never while in the hand
        k = 0

        def object_on_table(self, side):
            return self.k >= 14 if side == "left" else (self.k < 10 or self.k >= 17)

        def object_height(self, side):  # above its resting height: both carried as the put-down begins
            return 0.04 if 0 < self.k < 16 or side == "left" and self.k < 14 else 0.0

        def contacts(self, side):  # the right object was dropped at frame 16: no finger touches it any more
            return np.array([True, False]) if side == "left" or self.k < 16 else np.zeros(2, dtype=bool)

    seen, touch, sent = Seen(), TouchDown(yumi, phases, ("left", "right"), targets[29]), []
    for k in range(40):
        seen.k = k
        sent.append(touch.target(k, targets[k], seen, sent[-1] if sent else None))
    sent = np.array(sent)
    others = [i for i in range(len(names)) if i not in left]
    np.testing.assert_array_equal(sent[:, others], targets[:, others])
    np.testing.assert_array_equal(sent[:14, left], targets[:14, left])
    np.testing.assert_array_equal(sent[14:30, left], np.repeat(targets[13:14, left], 16, axis=0))
    offset = targets[13, left] - targets[29, left]
    for k in range(30, 40):
        np.testing.assert_allclose(sent[k, left], targets[k, left] + (1 - (k - 29) / 10) * offset)
    np.testing.assert_array_equal(sent[-1, left], targets[-1, left])


class _TouchedScene:
    """What :class:`HandGrasp` reads of a scene, with the readings set by the test: one hand touching
    its object (every gripping finger reads ``force_g``) at the angles commanded."""

    def __init__(self, hand: GraspHand, obj):
        from types import SimpleNamespace

        self.hands = {"right": SimpleNamespace(hand=hand, obj=obj)}
        self.theta = hand.preshape.copy()
        self.force_g = 0.0
        self.grip = hand.grip

    def angles(self, side):
        return self.theta.copy()

    def read(self, side):
        return self.theta.copy(), np.where(self.grip, self.force_g, 0.0)

    def render_hand(self, side):
        return np.zeros((8, 8, 3), np.uint8)

    def hand_pose(self, side):
        return np.zeros(3), np.eye(3)

    def object_in_hand(self, side):
        return np.zeros(3)


def test_a_finger_brushing_the_object_with_the_hand_open_does_not_engage_the_policy(yumi):
    """The policy takes over at a contact while the operator closes the hand, not at a finger that touches
    the object on the way in with the hand still open (a grasp engaged then closes on the object wherever it
    was brushed, and slid out of unitree-h1's hand in 2 of 10 scripted trials)."""
    from dextele.grasp.hand import hand_of
    from dextele.grasp.hand_control import ENGAGE_MIN_CLOSE_RAD, HandGrasp
    from dextele.plugins import get_registry
    from dextele.vlm.config import make_backend

    hand = hand_of(yumi, "right")
    scene = _TouchedScene(hand, load_catalog().get("water-bottle"))
    policy = get_registry().create("grasp_policy", "mpc-rf", hand=hand.spec(0.025))
    hg = HandGrasp(scene, "right", policy, make_backend("catalog"))
    scene.force_g = 100.0                                   # well above the contact threshold
    open_ = hand.preshape.copy()
    for k in range(5):                                      # touching, the operator's hand open
        command = hg.command(open_, k)
        assert not hg.engaged
        np.testing.assert_allclose(command, open_)          # the operator's command passes through
    nearly = open_ + np.where(hand.grip, 0.8 * ENGAGE_MIN_CLOSE_RAD, 0.0)
    hg.command(nearly, 5)
    assert not hg.engaged
    closing = open_ + np.where(hand.grip, ENGAGE_MIN_CLOSE_RAD + 0.01, 0.0)
    hg.command(closing, 6)
    assert hg.engaged and hg.verdict.first_contact_frame == 6
    assert [e["event"] for e in hg.verdict.events] == ["first_contact"]


def test_the_script_opens_the_fingers_before_it_turns_the_thumb_back(yumi, plans):
    """The release mirrors the approach: the gripping fingers open to the pre-shape with the thumb still in
    opposition, and the thumb turns back to the neutral pose only as the hand backs away (turned back at
    the release, it levered a sponge into the index finger past its damage force)."""
    from dextele.grasp.hand import hand_of
    from dextele.grasp.robot_scene import hand_actuator_indices
    from dextele.grasp.scripted import ScriptTiming, script

    hand = hand_of(yumi, "right")
    idx = hand_actuator_indices(hand)
    lo, hi = hand.limits.T
    posture = hand.open_pose(lo + 0.6 * (hi - lo))                  # the thumb turned in, the fingers closed
    posture[hand.grip] = lo[hand.grip] + 0.6 * (hi - lo)[hand.grip]
    ways = {"right": {name: yumi.neutral for name in ("hover", "pre", "grasp", "lift")}}
    q, phases = script(yumi, {"right": plans["right"]}, {"right": posture}, 40.0, ScriptTiming(), ways)
    grip, turn = idx[hand.grip], idx[~hand.grip]
    assert len(turn)                                                  # the Inspire's thumb rotation
    a, b = phases["release"]
    np.testing.assert_allclose(q[a:b, turn], np.broadcast_to(posture[~hand.grip], (b - a, len(turn))))
    np.testing.assert_allclose(q[b - 1, grip], hand.preshape[hand.grip])          # open at the release's end
    assert np.all(np.diff(q[a - 1:b, grip], axis=0) <= 1e-12)                      # and only opening
    a, b = phases["clear"]
    np.testing.assert_allclose(q[a:b, turn], np.broadcast_to(posture[~hand.grip], (b - a, len(turn))))
    a, b = phases["retreat"]
    np.testing.assert_allclose(q[b - 1, idx], yumi.neutral[idx])                   # back at the neutral pose


def test_grasp_scene_command_tables_each_hands_verdicts():
    """``dextele grasp scene``: the seeded scripted session per object, both hands at once, a row per
    object and hand whose counts are those of its verdicts; an unknown object is one line, exit 2."""
    import json

    from click.testing import CliRunner

    from dextele.cli import cli

    res = CliRunner().invoke(cli, ["grasp", "scene", "--robot", "yumi", "--objects", "beer-can", "--trials", "1",
                                   "--jobs", "1", "--json", "--quiet"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    assert report["robot"] == "yumi" and report["policy"] == "mpc-rf" and report["hands"] == ["left", "right"]
    for side, row in report["objects"]["beer-can"].items():
        assert row["trials"] == 1 and len(row["verdicts"]) == 1
        assert row["success"] == row["verdicts"].count("held")   # "held" is held and not damaged
        assert row["verdicts"] == ["held"] and row["placed"] == 1, (side, row)   # set down upright
    res = CliRunner().invoke(cli, ["grasp", "scene", "--robot", "yumi", "--objects", "anvil", "--trials", "1"])
    assert res.exit_code == 2 and "anvil" in res.output and len(res.output.strip().splitlines()) == 1, res.output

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
    # position servos with gravity compensation: the arms settle on the command
    np.testing.assert_allclose(scene.q()[arms], q[arms], atol=5e-3)

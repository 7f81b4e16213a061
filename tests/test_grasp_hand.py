"""Any robot's hand grasps: the hand model in robot.yaml, GraspHand's links and frames, the free-hand scene built
from the robot's own URDF (the Inspire on the built-ins, three fingers on the example robot), its errors."""

from pathlib import Path

import numpy as np
import pytest

from dextele.errors import DescriptorError
from dextele.grasp.hand import GraspHand, HandModelError
from dextele.robot import load_robot
from test_foundation_descriptor import _variant

pytest.importorskip("mujoco")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "robots" / "threefinger"


@pytest.fixture(scope="module")
def yumi():
    return load_robot("yumi")


@pytest.fixture(scope="module")
def threefinger():
    return load_robot(EXAMPLE)


def test_inspire_hand_stands_in_the_scene_as_before(yumi):
    """The built-ins' hand model reproduces the Inspire scene: base pi about y at (-18, 105, 55) mm, to the
    precision of the numbers written in robot.yaml and the URDF."""
    hand = GraspHand(yumi, "right")
    T = hand.T_scene_base
    np.testing.assert_allclose(T[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=2e-6)
    np.testing.assert_allclose(T[:3, 3], [-0.018, 0.105, 0.055], atol=1e-12)
    assert hand.base_link == "R_hand_base_link" and hand.n == 6
    assert hand.actuators == ("pinky", "ring", "middle", "index", "thumb_bend", "thumb_rotate")
    np.testing.assert_array_equal(hand.grip, [True] * 5 + [False])
    np.testing.assert_allclose(hand.preshape, [0, 0, 0, 0, 0, 1.1])
    spec = hand.spec(0.025)
    np.testing.assert_allclose(spec.stiffness_g_per_rad, 2000.0)     # 1000 g at 0.5 rad
    assert hand.servo_kp == pytest.approx(1.0 * 9.81 * 0.05 / 0.5)
    assert spec.force_model == yumi.folder / "force_model.pkl"
    # the left scene is the right one mirrored in y
    left = GraspHand(yumi, "left").T_scene_base
    np.testing.assert_allclose(left[:3, 3], [-0.018, -0.105, 0.055], atol=1e-12)
    np.testing.assert_allclose(left[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=2e-6)


def test_links_are_attributed_to_the_actuator_that_moves_them(yumi, threefinger):
    inspire = GraspHand(yumi, "right").actuator_of_link()
    assert inspire["R_thumb_proximal_base"] == 5 and inspire["R_thumb_distal"] == 4 and inspire["R_thumb_tip"] == 4
    assert inspire["R_index_intermediate"] == 3 and "R_hand_base_link" not in inspire   # coupled joint -> source
    three = GraspHand(threefinger, "left")
    assert three.actuator_of_link() == {f"l_{f}_{part}": i for i, f in enumerate(("thumb", "index", "middle"))
                                        for part in ("prox", "dist", "tip")}
    assert three.tip_of_actuator() == ["l_thumb_tip", "l_index_tip", "l_middle_tip"]
    assert GraspHand(yumi, "right").tip_of_actuator() == [f"R_{f}_tip" for f in ("pinky", "ring", "middle", "index",
                                                                                  "thumb", "thumb")]


def test_the_scene_frame_puts_the_palm_towards_the_object(threefinger):
    """In the scene frame the palm faces +x, the fingers run along -y (right) / +y (left), the index side up."""
    from dextele.grasp.hand import PALM_NORMAL_IN_HAND

    for side, fingers in (("right", [0, -1, 0]), ("left", [0, 1, 0])):
        hand = GraspHand(threefinger, side)
        R_scene_hand = hand.T_scene_base[:3, :3] @ hand.R_base_hand
        np.testing.assert_allclose(R_scene_hand @ PALM_NORMAL_IN_HAND[side], [1, 0, 0], atol=1e-9)
        np.testing.assert_allclose(R_scene_hand[:, 0], fingers, atol=1e-9)
        np.testing.assert_allclose(R_scene_hand[:, 1], [0, 0, 1], atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(R_scene_hand), 1.0)


def test_free_hand_scene_of_a_three_finger_hand(threefinger):
    """The scene compiles the robot's own hand (3 actuated + 3 coupled joints), reads forces in its units and a
    closing hand lifts the can."""
    from dextele.grasp.objects import load_catalog
    from dextele.grasp.sim import HandSim

    hand = GraspHand(threefinger, "right")
    sim = HandSim(load_catalog().get("beer-can"), hand=hand)
    try:
        m = sim.model
        assert m.nu == 4 and m.neq == 3 and m.njnt == 1 + 6 + 1   # lift, 6 finger joints, the object
        near = sim.object_in_hand()
        assert near[0] == pytest.approx(0.11, abs=1e-3)       # reach along the fingers (hand base x)
        sim.step(np.array([1.0, 1.1, 1.1]), 0.0, 400)
        force = sim.true_force()
        assert sim.contacts().all() and (force > 100).all() and (force <= 1500 + 1e-6).all()
        sim.step(np.array([1.0, 1.1, 1.1]), 0.05, 400)
        assert sim.object_height() > 0.04                      # it rose with the wrist
    finally:
        sim.close()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["hand_model"].update(actuators=["thumb", "index"], grip=["thumb"]),
     r"hand_model.actuators: 2 names for the 3 joints of hands.left.joints; expected one name per joint"),
    (lambda d: d["hand_model"].update(grip=["thumb", "ring"]),
     r"hand_model: grip: 'ring' is not an actuator; expected one of thumb, index, middle"),
    (lambda d: d["hand_model"].update(preshape={"thumb": 2.0}),
     r"hand_model.preshape.thumb: 2.0 is outside the range \[0.0, 1.2\] of 'l_thumb_j1'"),
    (lambda d: d["hand_model"].update(force_model="nope.pkl"),
     r"hand_model.force_model: 'nope.pkl' does not exist; expected a file written by 'dextele grasp fit'"),
    (lambda d: d["hand_model"]["grasp_pose"].update(reach=-0.1),
     r"hand_model.grasp_pose.reach: Input should be greater than 0"),
])
def test_a_bad_hand_model_is_one_line(tmp_path, edit, message):
    folder = _variant(tmp_path, EXAMPLE, edit)   # the example robot with edit applied to its robot.yaml
    with pytest.raises(DescriptorError, match=message) as info:
        load_robot(folder)
    assert str(info.value).startswith(str(folder / "robot.yaml")) and "\n" not in str(info.value)


def test_a_robot_without_a_hand_model_cannot_grasp(tmp_path, twoarm):
    with pytest.raises(HandModelError, match=r"twoarm/robot.yaml: hand_model: missing"):
        GraspHand(twoarm, "right")


def test_the_example_urdf_is_what_its_script_writes():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(EXAMPLE / "make_urdf.py"), "--check"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr

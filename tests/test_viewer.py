"""The browser viewer (``dextele view``, :mod:`dextele.viewer`): per-frame metrics, robot geometry, link
poses, the command line, and what a real headless Chromium shows."""

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from dextele.motion import load_motion
from dextele.robot import load_robot
from dextele.robot.kinematics import kinematics_of
from dextele.style import SIDE_RGBA

SAMPLE = Path(__import__("dextele").__file__).parent / "data" / "sample_motion.npz"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def raised_arms_trajectory(robot, T: int) -> np.ndarray:
    """[T, N] from the neutral pose to one with both shoulders and elbows moved by up to 1 rad."""
    q0 = robot.neutral.copy()
    q1 = q0.copy()
    names = robot.descriptor.actuated_joints
    for side in ("left", "right"):
        for j in robot.descriptor.arms[side].joints[:4]:
            q1[names.index(j)] += 1.0
    q1 = np.clip(q1, robot.limits[:, 0], robot.limits[:, 1])
    s = np.linspace(0.0, 1.0, T)[:, None]
    return (1 - s) * q0 + s * q1


# ---- per-frame metrics (no viser needed) ----------------------------------------------------------
def test_per_frame_metrics_average_to_the_clip_metrics():
    from dextele.metrics import evaluate, per_frame

    robot = load_robot("yumi")
    kin = kinematics_of(robot)
    motion = load_motion(SAMPLE).slice(0, 40)
    q = raised_arms_trajectory(robot, motion.T)
    whole, frames = evaluate(motion, kin, q), per_frame(motion, kin, q)
    assert all(motion.valid(p).all() for p in ("left_arm", "right_arm", "left_hand", "right_hand"))
    assert np.nanmean(frames["mpjpe"]) == pytest.approx(whole["mpjpe"], rel=1e-9)
    assert np.mean([frames["hand_angle"][s] for s in ("left", "right")]) == pytest.approx(whole["quat"], rel=1e-9)
    assert np.mean([frames["finger"][s] for s in ("left", "right")]) == \
        pytest.approx(np.mean(list(whole["finger"].values())), rel=1e-9)
    assert np.nanmean(frames["ve"]) == pytest.approx(whole["ve"], rel=1e-9)
    assert np.nanmean(frames["ae"]) == pytest.approx(whole["ae"], rel=1e-9)
    assert np.isnan(frames["ve"][0]) and np.isnan(frames["ae"][:2]).all() and np.isfinite(frames["ae"][2:]).all()
    # the wrist error is the third point of the arm error, by hand for one frame
    from dextele.metrics import robot_points
    from dextele.motion.mapping import map_to_robot

    t = 17
    wrist = robot_points(kin, q[t:t + 1])["arm_pos"]["left"][0, 2]
    target = map_to_robot(motion, kin).arm_pos["left"][t, 2]
    assert frames["wrist"]["left"][t] == pytest.approx(np.linalg.norm(wrist - target), rel=1e-12)


def test_per_frame_metrics_are_nan_where_the_human_part_is_missing():
    from dextele.metrics import per_frame

    robot = load_robot("yumi")
    motion = load_motion(SAMPLE).slice(0, 10)
    arm = motion.left_arm_pos.copy()
    arm[4] = np.nan
    hand = motion.right_hand_pos.copy()
    hand[6] = np.nan
    quat = np.where(np.isnan(arm[..., :1]), np.nan, motion.left_arm_quat)
    motion = motion.replace(left_arm_pos=arm, left_arm_quat=quat, right_hand_pos=hand)
    frames = per_frame(motion, kinematics_of(robot), raised_arms_trajectory(robot, 10))
    assert np.isnan(frames["wrist"]["left"][4]) and np.isnan(frames["hand_angle"]["left"][4])
    assert np.isfinite(frames["wrist"]["right"][4]) and np.isfinite(frames["mpjpe"][4])  # the other arm counts
    assert np.isnan(frames["finger"]["right"][6]) and np.isfinite(frames["finger"]["left"][6])


# ---- robot geometry --------------------------------------------------------------------------------
viser = pytest.importorskip("viser", reason="the view extra (viser) is not installed")


def test_geometry_has_every_urdf_visual_and_a_bone_per_offset_joint():
    import xml.etree.ElementTree as ET

    from dextele.viewer import robot_geometry

    robot = load_robot("yumi")
    root = ET.parse(robot.urdf_path).getroot()
    geometry = robot_geometry(robot)
    kinds = [v.kind for v in geometry.visuals]
    assert len(kinds) - kinds.count("bone") == len(root.findall("link/visual"))
    origins = [j.find("origin") for j in root.findall("joint")]
    offset_joints = [o for o in origins if o is not None and any(float(x) for x in o.get("xyz", "0 0 0").split())]
    assert kinds.count("bone") == len(offset_joints)
    assert geometry.missing == []
    left_wrist = robot.descriptor.arms["left"].frames.wrist
    assert geometry.side_of_link[left_wrist] == "left"
    assert geometry.side_of_link[robot.descriptor.arms["right"].frames.wrist] == "right"
    assert geometry.side_of_link[root.find("link").get("name")] is None


def _mesh_robot(tmp_path: Path, twoarm_dir: Path, mesh_file: str) -> Path:
    folder = tmp_path / "meshbot"
    shutil.copytree(twoarm_dir, folder)
    urdf = folder / "twoarm.urdf"
    urdf.write_text(urdf.read_text().replace(
        '<link name="l_wrist"></link>',
        f'<link name="l_wrist"><visual><origin xyz="0 0 -0.05"/><geometry><mesh filename="{mesh_file}" '
        f'scale="0.5 0.5 0.5"/></geometry></visual></link>'))
    return folder


def test_urdf_meshes_are_drawn_and_a_missing_one_is_named(tmp_path, twoarm_dir):
    import trimesh

    from dextele.robot import load_descriptor
    from dextele.viewer import robot_geometry

    folder = _mesh_robot(tmp_path, twoarm_dir, "package://meshbot/meshes/wrist.stl")
    (folder / "meshes").mkdir()
    trimesh.creation.annulus(r_min=0.02, r_max=0.05, height=0.04).export(folder / "meshes" / "wrist.stl")
    geometry = robot_geometry(load_descriptor(folder))
    meshes = [v for v in geometry.visuals if v.kind == "mesh"]
    assert len(meshes) == 1 and meshes[0].link == "l_wrist" and meshes[0].source.endswith("wrist.stl")
    assert np.max(np.abs(meshes[0].mesh.vertices)) == pytest.approx(0.025, rel=1e-6)  # scale 0.5 applied
    assert meshes[0].T_link[2, 3] == pytest.approx(-0.05)
    from dextele.viewer import Viewer

    with Viewer(load_descriptor(folder), port=free_port()) as viewer:  # no material: the file's own colours
        drawn = [handle for v, handle in viewer._meshes if v.kind == "mesh"]
        assert len(drawn) == 1 and type(drawn[0]).__name__ == "GlbHandle"

    (folder / "meshes" / "wrist.stl").unlink()

    missing = r"link 'l_wrist': mesh 'package://meshbot/meshes/wrist.stl' \(FileNotFoundError: not found\); drawn without it"
    with pytest.warns(UserWarning, match=missing):
        viewer = Viewer(load_descriptor(folder), port=free_port())
    try:
        assert [v.kind for v in viewer.geometry.visuals].count("mesh") == 0
    finally:
        viewer.close()


def test_show_frame_poses_each_link_by_forward_kinematics():
    from dextele.metrics import robot_points
    from dextele.viewer import Skeleton, Viewer

    robot = load_robot("yumi")
    kin = kinematics_of(robot)
    q = raised_arms_trajectory(robot, 5)[-1]
    motion = load_motion(SAMPLE)
    with Viewer(robot, port=free_port(), layout="overlay") as viewer:
        viewer.show_frame(q, motion.frame(3), {"anything": 1.5})
        expected = robot_points(kin, q[None])["arm_pos"]
        for side in ("left", "right"):
            node = viewer._link_nodes[robot.descriptor.arms[side].frames.wrist]
            np.testing.assert_allclose(node.position, expected[side][0, 2], atol=1e-9)
        # the skeleton is the mapped human frame (overlay: no offset), side colours from dextele.style
        skeleton = Skeleton.from_motion(motion.frame(3), kin)
        arms = viewer._human["arms"]
        np.testing.assert_allclose(arms.points[0], skeleton.arm["left"][:2], atol=1e-6)
        from dextele.viewer import SIDE_LINE_RGB, SIDE_RGB

        assert SIDE_RGB["left"] == tuple(round(255 * c) for c in SIDE_RGBA["left"][:3])
        assert tuple(arms.colors[0, 0]) == SIDE_LINE_RGB["left"]  # shown as SIDE_RGB (see the browser test)
        assert "| anything | 1.5 |" in viewer.info.content
        with pytest.raises(Exception, match=r"q has shape \(3,\); expected \(26,\)"):
            viewer.show_frame(np.zeros(3))


# ---- command line ------------------------------------------------------------------------------------
def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "dextele.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def _trajectory_file(tmp_path, robot, T):
    from dextele.trajectory import Trajectory

    path = tmp_path / "traj.npz"
    Trajectory(robot=robot.name, method="test", fps=30.0, joint_names=robot.descriptor.actuated_joints,
               q=raised_arms_trajectory(robot, T)).save(path)
    return path


def test_view_refuses_a_motion_of_another_length(tmp_path):
    robot = load_robot("yumi")
    traj = _trajectory_file(tmp_path, robot, 12)
    result = _cli("view", str(traj), "--motion", str(SAMPLE), "--port", str(free_port()))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"Error: {SAMPLE}: --motion: {load_motion(SAMPLE).T} frames; expected 12, the frames of {traj}"]


def test_view_serves_the_page(tmp_path):
    robot = load_robot("yumi")
    traj = _trajectory_file(tmp_path, robot, 20)
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "dextele.cli", "view", str(traj), "--port", str(port)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = process.stdout.readline()  # printed once the viewer is ready
        assert line.startswith(f"viewer: http://127.0.0.1:{port}  (20 frames at 30 fps"), \
            line + process.stderr.read() if process.poll() is not None else line
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as response:
            assert "<html" in response.read().decode().lower()
    finally:
        process.terminate()
        process.communicate(timeout=20)
    assert process.returncode == 0  # SIGTERM closes it like Ctrl-C


# ---- in a real browser -------------------------------------------------------------------------------
def _chromium():
    from headless_browser import find_chromium

    path = find_chromium()
    if path is None:
        pytest.skip("no Chromium (apt-get install chromium; .ci/run installs it)")
    return path


def _sync(viewer):
    """Wait until the browser has drawn every scene update sent so far (viser renders on request)."""
    client = next(iter(viewer.server.get_clients().values()))
    client.get_render(32, 32, timeout=20)


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels whose colour differs by more than 40 (of 255) in some channel."""
    return float(np.mean(np.max(np.abs(a.astype(int) - b.astype(int)), axis=-1) > 40))


def _of_hue(image: np.ndarray, rgba, degrees: float = 15.0) -> int:
    """Pixels of the colour's hue (within ``degrees``) and strongly saturated: shading changes a line's
    lightness with the view angle, not its hue."""
    import matplotlib.colors as mcolors

    hsv = mcolors.rgb_to_hsv(image / 255.0)
    hue = mcolors.rgb_to_hsv(np.asarray(rgba[:3]))[0]
    distance = np.abs((hsv[..., 0] - hue + 0.5) % 1.0 - 0.5) * 360
    return int(np.sum((distance < degrees) & (hsv[..., 1] > 0.45) & (hsv[..., 2] > 0.3)))


def test_browser_shows_the_robot_and_the_slider_moves_it(tmp_path):
    from headless_browser import HeadlessChromium

    from dextele.viewer import TrajectoryPlayer, Viewer, Skeleton, frame_figures
    from dextele.motion.mapping import map_to_robot

    binary = _chromium()
    robot = load_robot("yumi")
    T = 30
    q = raised_arms_trajectory(robot, T)
    motion = load_motion(SAMPLE).slice(0, T)
    targets = map_to_robot(motion, kinematics_of(robot))
    skeletons = [Skeleton.from_targets(targets, t) for t in range(T)]
    viewer = Viewer(robot, port=free_port())
    player = TrajectoryPlayer(viewer, q, 30.0, skeletons, frame_figures(robot, q, 30.0, motion, targets))
    width, height = 1000, 700
    shots = Path(os.environ.get("DEXTELE_VIEW_SCREENSHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    try:
        with HeadlessChromium(viewer.url, size=(width, height), binary=binary) as browser:
            deadline = time.monotonic() + 30
            while not viewer.server.get_clients():
                assert time.monotonic() < deadline, "the page never connected to the viewer"
                time.sleep(0.1)
            _sync(viewer)
            first = browser.screenshot(shots / "view_frame0.png")
            viewer.show_robot.value = viewer.show_human.value = False
            _sync(viewer)
            empty = browser.screenshot(shots / "view_empty.png")
            viewer.show_robot.value = viewer.show_human.value = True
            player.slider.value = T - 1  # as dragging the slider to the end does
            _sync(viewer)
            last = browser.screenshot(shots / "view_frame_last.png")
    finally:
        player.stop()
        viewer.close()
    # below viser's software-rendering notice, above its axes gizmo, left of the control panel
    scene = (slice(170, height - 70), slice(0, width - 360))
    assert first.shape == (height, width, 3)
    assert _changed(first[scene], empty[scene]) > 0.03, "the robot and the human are not on the page"
    for side in ("left", "right"):  # the human skeleton in its side colours
        assert _of_hue(first[scene], SIDE_RGBA[side]) > 200, f"no {side}-side coloured pixels in the picture"
        assert _of_hue(empty[scene], SIDE_RGBA[side]) < 5
    assert _changed(first[scene], last[scene]) > 0.01, "moving the slider changed nothing on the page"
    assert _changed(empty[scene], last[scene]) > 0.03


# ---- teleop --view -----------------------------------------------------------------------------------
class _Wave:
    """A stand-in streaming retargeter: the neutral pose with the first arm joint following time."""

    name = "stand-in"

    def __init__(self, robot):
        self.q0, self.k = robot.neutral.copy(), 0

    def reset(self):
        self.k = 0

    def step(self, frame):
        self.k += 1
        q = self.q0.copy()
        q[0] += 0.02 * self.k
        return q


def test_teleop_view_shows_the_live_loop_then_the_session_on_a_timeline(tmp_path):
    pytest.importorskip("mujoco", reason="the grasp extra (MuJoCo) is not installed")
    from dextele.capture.teleop import run_teleop
    from dextele.trajectory import load_trajectory
    from dextele.viewer import Viewer

    robot = load_robot("yumi")
    shown = []
    with Viewer(robot, port=free_port()) as viewer:
        show = viewer.show_frame
        viewer.show_frame = lambda q, human=None, info=None: (shown.append((q, human, dict(info or {}))),
                                                               show(q, human, info))[1]
        run_teleop(motion_path=SAMPLE, robot="yumi", retargeter=_Wave(robot), grasp_policy="fixed-threshold",
                   max_frames=12, output=tmp_path / "session.npz", viewer=viewer)
        session = load_trajectory(tmp_path / "session.npz")
        live = [s for s in shown if "frame" in s[2]]
        assert 1 <= len(live) <= 12 and live[-1][2]["frame"] == 11  # the newest frame is always drawn
        np.testing.assert_allclose(live[-1][0], session.q[-1])
        assert live[-1][1] is not None and len(live[-1][2]["hand_force"]) == 6
        assert np.isfinite(live[-1][2]["left wrist error [m]"])
        # afterwards: the recorded session on the timeline, with its forces on the fingertips
        player = viewer.timeline
        assert player is not None and player.T == 12
        player.slider.value = 11
        np.testing.assert_allclose(shown[-1][0], session.q[11])
        assert "latency [ms]" in shown[-1][2] and all(sphere.visible for sphere in viewer._forces)


def test_teleop_view_command_serves_the_session_until_stopped(tmp_path):
    pytest.importorskip("placo", reason="the ik extra (placo) is not installed")
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "dextele.cli", "teleop", "--motion", str(SAMPLE), "--robot",
                                "yumi", "--method", "ik", "--no-sim", "--max-frames", "6", "--view", "--view-port",
                                str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == f"viewer: http://127.0.0.1:{port}"
        ready = ""
        while "on the timeline" not in ready and process.poll() is None:
            ready = process.stderr.readline()
        assert ready.strip() == f"viewer: the session is on the timeline at http://127.0.0.1:{port}; Ctrl-C to stop"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as response:
            assert "<html" in response.read().decode().lower()
    finally:
        process.terminate()
        out, _ = process.communicate(timeout=20)
    assert process.returncode == 0
    assert "6 frames in" in out  # the usual session summary came first


def test_play_runs_to_the_end_and_stops_without_loop():
    from dextele.viewer import TrajectoryPlayer, Viewer

    robot = load_robot("yumi")
    q = raised_arms_trajectory(robot, 20)
    with Viewer(robot, port=free_port()) as viewer:
        player = TrajectoryPlayer(viewer, q, 30.0, figures={"k": np.arange(20.0)})
        player.loop.value, player.speed.value = False, "4"
        player.set_playing(True)
        assert player.play_button.label == "Pause"
        deadline = time.monotonic() + 20
        while player.playing and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not player.playing and player.play_button.label == "Play"
        assert player.slider.value == 19 and "| k | 19 |" in viewer.info.content
        wrist = robot.descriptor.arms["right"].frames.wrist
        from dextele.metrics import robot_points

        expected = robot_points(kinematics_of(robot), q[-1:])["arm_pos"]["right"][0, 2]
        np.testing.assert_allclose(viewer._link_nodes[wrist].position, expected, atol=1e-9)

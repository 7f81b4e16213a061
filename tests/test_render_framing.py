"""What a rendered frame and a motion plot show: URDF meshes drawn, the floor under the robot, the whole
reach in the image, titled panels, axis labels inside the figure."""

import shutil
import warnings

import numpy as np
import pytest

pytest.importorskip("mujoco")

FOOT_BOTTOM = -0.5 - 0.03  # the test robot's foot box: origin 0.5 m below the base, 6 cm high
MESH_GREEN = (0.0, 1.0, 0.0, 1.0)


def _add_to_urdf(folder, links: str, joints: str) -> None:
    urdf = folder / "twoarm.urdf"
    text = urdf.read_text()
    text = text.replace('<link name="head"></link>', links)
    text = text.replace("</robot>", joints + "\n</robot>")
    urdf.write_text(text)


@pytest.fixture(params=["stl"])
def mesh_robot(request, tmp_path, twoarm_dir):
    """The test robot with a head drawn by a box mesh file (named through package://) and a leg ending in a
    foot box below its base, like a humanoid's."""
    import trimesh

    from dextele.robot import load_descriptor

    suffix = request.param
    if suffix == "dae":
        pytest.importorskip("collada")
    folder = tmp_path / "twoarm"
    shutil.copytree(twoarm_dir, folder)
    (folder / "meshes").mkdir()
    trimesh.creation.box(extents=(0.12, 0.12, 0.12)).export(folder / "meshes" / f"head.{suffix}")
    _add_to_urdf(folder,
                 '<link name="head"><visual><origin xyz="0 0 0.08" rpy="0 0 0.3"/><geometry>'
                 f'<mesh filename="package://twoarm/meshes/head.{suffix}"/></geometry></visual></link>'
                 '<link name="foot"><visual><geometry><box size="0.2 0.1 0.06"/></geometry></visual></link>',
                 '<joint name="leg" type="fixed"><parent link="base"/><child link="foot"/>'
                 '<origin xyz="0.05 0 -0.5"/></joint>')
    return load_descriptor(folder)


@pytest.mark.parametrize("mesh_robot", ["stl", "obj", "dae"], indirect=True)
def test_urdf_mesh_is_drawn(mesh_robot):
    from dextele.capture.scene import RobotScene

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # the mesh resolves: no fallback warning
        scene = RobotScene(mesh_robot, width=160, height=120)
    with scene:
        geom = scene.model.geom("dextele_mesh_0")
        assert scene.model.geom_type[geom.id] == scene._mj.mjtGeom.mjGEOM_MESH
        assert scene.model.body(scene.model.geom_bodyid[geom.id]).name == "head"
        assert scene.model.mesh_vertnum[0] == 8  # the 12 cm box of the STL file
        assert scene.model.geom_rbound[geom.id] == pytest.approx(0.06 * np.sqrt(3), rel=1e-3)
        head = scene.body_position("head")
        np.testing.assert_allclose(scene.data.geom_xpos[geom.id], head + [0, 0, 0.08], atol=1e-6)
        scene.model.geom_rgba[geom.id] = MESH_GREEN
        image = scene.render()
        green = (image[..., 1].astype(int) - image[..., 0] > 120) & (image[..., 1].astype(int) - image[..., 2] > 120)
        x, y = scene.project((head + [0, 0, 0.08])[None])[0]
    assert green.sum() > 30  # the mesh's pixels are in the frame
    ys, xs = np.nonzero(green)
    assert abs(xs.mean() - x) < 8 and abs(ys.mean() - y) < 8  # where the head is


def test_missing_mesh_warns_and_falls_back(mesh_robot):
    from dextele.capture.scene import RobotScene

    (mesh_robot.folder / "meshes" / "head.stl").unlink()
    with pytest.warns(UserWarning, match=r"link 'head'.*head\.stl.*file not found; drawn as bones"):
        scene = RobotScene(mesh_robot, width=64, height=48)
    with scene:
        assert all(scene.model.geom(g).name != "dextele_mesh_0" for g in range(scene.model.ngeom))


def test_floor_under_the_lowest_point(mesh_robot):
    from dextele.capture.scene import RobotScene

    with RobotScene(mesh_robot, width=64, height=48) as scene:
        floor = scene.model.geom("dextele_floor").id
        lowest = scene.robot_points()[:, 2].min()
        assert lowest == pytest.approx(FOOT_BOTTOM, abs=1e-6)
        assert scene.floor_z <= lowest + 1e-9
        assert scene.data.geom_xpos[floor][2] == pytest.approx(scene.floor_z)  # where MuJoCo draws it
        scene.render(mesh_robot.neutral)
        assert scene.data.geom_xpos[floor][2] == pytest.approx(scene.floor_z)  # and stays after posing


def test_floor_under_unitree_h1():
    from dextele.capture.scene import RobotScene
    from dextele.robot import load_robot

    robot = load_robot("unitree-h1")
    with RobotScene(robot, width=64, height=48) as scene:
        scene.render(robot.neutral)
        assert scene.data.geom_xpos[scene.model.geom("dextele_floor").id][2] <= scene.robot_points()[:, 2].min() + 1e-9


def test_projection_matches_pixels(twoarm):
    from dextele.capture.scene import RobotScene

    with RobotScene(twoarm, width=160, height=120) as scene:
        for point in ([0.0, 0.0, 0.7], [0.0, 0.3, 0.2], [0.2, -0.2, 0.4]):
            point = np.array(point)
            image = scene.render(segments=[(point, point + [0, 0, 1e-3], 0.02, (1, 0, 0, 1))], show_robot=False)
            ys, xs = np.nonzero(image[..., 0].astype(int) - image[..., 1] > 120)
            np.testing.assert_allclose([xs.mean(), ys.mean()], scene.project(point[None])[0], atol=1.5)


def _raised_arms(robot, frames: int = 20) -> np.ndarray:
    """[T, N]: both arms swung from hanging to straight up over the head (shoulder pitch to -2.8 rad)."""
    q = np.tile(robot.neutral, (frames, 1))
    for i, name in enumerate(robot.descriptor.actuated_joints):
        if "shoulder_pitch" in name:
            q[:, i] = np.linspace(0.0, -2.8, frames)
    return q


def _inside(pixels, width, height) -> bool:
    return bool(np.all(pixels >= 0) and np.all(pixels[:, 0] <= width) and np.all(pixels[:, 1] <= height))


@pytest.mark.parametrize("clip_framing", [False, True])
def test_raised_arms_stay_in_frame(clip_framing):
    from dextele.capture.render import frame_clip
    from dextele.capture.scene import RobotScene
    from dextele.robot import load_robot

    robot = load_robot("unitree-h1")
    q = _raised_arms(robot)
    with RobotScene(robot, width=160, height=120) as scene:
        if clip_framing:
            frame_clip(scene, q)  # what `dextele render` does; else the default camera (the arms' reach)
        top = []
        for row in q:
            scene.set_q(row)
            points = scene.robot_points()
            assert _inside(scene.project(points), 160, 120)
            assert points[:, 2].min() >= scene.floor_z - 1e-9  # nothing under the floor
            top.append(points[:, 2].max())
    assert top[-1] > top[0] + 0.3  # the hands went above the head


def test_video_panels_are_titled(tmp_path, twoarm_dir):
    import imageio.v2 as iio
    from click.testing import CliRunner

    from dextele.capture.render import label_panel, panel_titles
    from dextele.cli import cli
    from dextele.motion import save_motion
    from dextele.motion.synth import synthesize
    from dextele.robot import load_descriptor

    T = 3
    save_motion(synthesize(T / 10.0, 10.0, seed=1), tmp_path / "m.npz")
    robot = load_descriptor(twoarm_dir)
    np.savez(tmp_path / "t.npz", robot=np.str_("twoarm"), method=np.str_("ik"), fps=np.float64(10.0),
             joint_names=np.array(robot.descriptor.actuated_joints), q=np.tile(robot.neutral, (T, 1)),
             metrics=np.str_("{}"))
    out = tmp_path / "v.gif"
    result = CliRunner().invoke(cli, ["render", str(tmp_path / "t.npz"), "--motion", str(tmp_path / "m.npz"),
                                      "--robot-path", str(twoarm_dir), "-o", str(out), "--size", "240x160"])
    assert result.exit_code == 0, result.output
    frame = np.asarray(iio.get_reader(out).get_data(0))[..., :3].astype(int)
    robot_title, human_title = panel_titles("twoarm", "ik")
    assert robot_title[0][0] == "robot: twoarm (ik)" and [t for t, _ in human_title] == ["human", "left", "right"]
    for panel in (frame[:, :240], frame[:, 240:]):
        band = panel[:14, :60]
        assert (np.abs(band - [30, 30, 34]).max(axis=-1) < 12).mean() > 0.3  # the dark title band
        assert (band.min(axis=-1) > 200).sum() > 10                           # with white letters on it
    titled = label_panel(np.full((100, 200, 3), 128, np.uint8), human_title)
    band = titled[:14].reshape(-1, 3).astype(int)
    assert ((band[:, 2] - band[:, 0]) > 60).any() and ((band[:, 0] - band[:, 2]) > 60).any()  # blue and red words


def test_plot_labels_inside_the_figure():
    import matplotlib.pyplot as plt

    from dextele.motion.plot import motion_figure
    from dextele.motion.synth import synthesize

    fig, idx = motion_figure(synthesize(1.0, 10.0, seed=2), n_frames=3, title="clip")
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        box = fig.bbox
        axes = [axis for ax in fig.axes for axis in (ax.xaxis, ax.yaxis, ax.zaxis)]
        assert len(idx) == 3 and len(axes) == 9
        for axis in axes:  # each axis' tick labels and its label as drawn
            for extent in (axis.get_tightbbox(renderer), axis.label.get_window_extent(renderer)):
                assert box.x0 <= extent.x0 and extent.x1 <= box.x1 and box.y0 <= extent.y0 and extent.y1 <= box.y1, \
                    f"{axis.axis_name} axis of {axis.axes.get_title()!r} at {extent} outside the figure {box}"
        assert [t.get_text() for t in fig.legends[0].get_texts()] == ["left", "right"]
    finally:
        plt.close(fig)

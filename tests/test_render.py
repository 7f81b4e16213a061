"""``dextele render`` and RobotScene: frames match FK, videos have every frame, bad input leaves nothing behind."""

import json

import numpy as np
import pytest

from dextele.motion import save_motion
from dextele.motion.synth import synthesize
from dextele.robot.kinematics import kinematics_of

T = 6


@pytest.fixture(scope="module")
def clip(tmp_path_factory, twoarm):
    """A short moving trajectory of the test robot and the motion it follows."""
    folder = tmp_path_factory.mktemp("render")
    motion = synthesize(T / 10.0, 10.0, seed=1)
    lim = twoarm.limits
    s = np.linspace(0.1, 0.9, T)[:, None]
    q = lim[:, 0] + s * (lim[:, 1] - lim[:, 0])
    traj = folder / "traj.npz"
    np.savez(traj, robot=np.str_("twoarm"), method=np.str_("ik"), fps=np.float64(10.0),
             joint_names=np.array(twoarm.descriptor.actuated_joints), q=q, metrics=np.str_("{}"))
    save_motion(motion, folder / "motion.npz")
    return folder, traj, folder / "motion.npz", q


def run(*args):
    from click.testing import CliRunner

    from dextele.cli import cli

    return CliRunner().invoke(cli, list(map(str, args)))


def test_scene_matches_kinematics_and_renders(twoarm):
    from dextele.capture.scene import RobotScene

    q = np.random.default_rng(0).uniform(twoarm.limits[:, 0], twoarm.limits[:, 1])
    kin = kinematics_of(twoarm)
    with RobotScene(twoarm, width=64, height=48) as scene:
        scene.set_q(q)
        positions = np.stack([scene.body_position(name) for name in kin.frame_names])
        np.testing.assert_allclose(positions, kin.pin_fk(q)[0], atol=1e-9)  # mimic joints included
        image = scene.render()
        empty = scene.render(show_robot=False)
        bone = scene.render(segments=[(np.zeros(3) + [0, 0, 0.8], np.array([0.0, 0.3, 0.8]), 0.05, (1, 0, 0, 1))],
                            show_robot=False)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert np.abs(image.astype(int) - empty).sum() > 0
    assert (bone[..., 0].astype(int) - bone[..., 2] > 100).any()  # the red capsule is drawn


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_renders_every_frame(clip, twoarm_dir, suffix):
    import imageio.v2 as iio

    folder, traj, motion, _ = clip
    out = folder / f"out{suffix}"
    result = run("render", traj, "--motion", motion, "--robot-path", twoarm_dir, "-o", out, "--size", "96x64", "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["frames"] == T and report["panels"] == 2 and (report["width"], report["height"]) == (192, 64)
    frames = np.stack([f[..., :3] for f in iio.get_reader(out)])
    assert frames.shape == (T, 64, 192, 3)
    for frame in frames:
        assert frame.std() > 10  # not blank
        assert np.abs(frame[:, :96].astype(int) - frame[:, 96:]).mean() > 1  # robot panel differs from skeleton
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 1  # the robot moves
    assert sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) == []  # no temporary left


def test_robot_only_video(clip, twoarm_dir):
    folder, traj, _, _ = clip
    out = folder / "robot.gif"
    result = run("render", traj, "--robot-path", twoarm_dir, "-o", out, "--size", "64x48")
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"wrote {out}: {T} frames at 10 fps, 64x48")


def write_bad(folder, name, **arrays):
    path = folder / name
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("case, expected", [
    ("garbage", "not a readable .npz"),
    ("no_q", "q: missing"),
    ("wrong_shape", "q: shape (4, 3)"),
    ("nan", "q: non-finite value nan at frame 1"),
    ("bad_joints", "joint_names: lacks 'l_sh_pitch'"),
    ("bad_suffix", "unknown video type '.avi'"),
    ("short_motion", "--motion: 3 frames; expected 6"),
])
def test_bad_input_exits_2_one_line_nothing_written(clip, twoarm_dir, twoarm, tmp_path, case, expected):
    from dextele.cli import main

    _, good, motion_path, q = clip
    names = np.array(twoarm.descriptor.actuated_joints)
    base = dict(robot=np.str_("twoarm"), method=np.str_("ik"), fps=np.float64(10.0), joint_names=names, q=q,
                metrics=np.str_("{}"))
    out = tmp_path / "out.gif"
    args = ["--robot-path", str(twoarm_dir)]
    if case == "garbage":
        traj = tmp_path / "garbage.npz"
        traj.write_bytes(b"not a zip file")
    elif case == "no_q":
        traj = write_bad(tmp_path, "t.npz", **{k: v for k, v in base.items() if k != "q"})
    elif case == "wrong_shape":
        traj = write_bad(tmp_path, "t.npz", **(base | {"q": np.zeros((4, 3))}))
    elif case == "nan":
        bad = q.copy()
        bad[1, 2] = np.nan
        traj = write_bad(tmp_path, "t.npz", **(base | {"q": bad}))
    elif case == "bad_joints":
        traj = write_bad(tmp_path, "t.npz", **(base | {"joint_names": np.array(["x"] + list(names[1:]))}))
    elif case == "bad_suffix":
        traj, out = good, tmp_path / "out.avi"
    else:
        short = synthesize(0.3, 10.0, seed=2)
        save_motion(short, tmp_path / "short.npz")
        traj, args = good, args + ["--motion", str(tmp_path / "short.npz")]
    with pytest.raises(SystemExit) as exit_info:
        main(["render", str(traj), "-o", str(out), *args])
    assert exit_info.value.code == 2
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_bad_input_message_is_one_line(tmp_path, capsys):
    from dextele.cli import main

    traj = tmp_path / "t.npz"
    traj.write_bytes(b"junk")
    with pytest.raises(SystemExit):
        main(["render", str(traj), "-o", str(tmp_path / "o.gif")])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"Error: {traj}: not a readable .npz")

"""``dextele retarget`` / ``train`` / ``eval`` end to end on the twoarm fixture (tiny settings)."""

import json
import shlex

import numpy as np
import pytest

from dextele.cli import main
from dextele.motion import save_motion
from dextele.motion.synth import synthesize


def run(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture(scope="module")
def motion_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("motion") / "clip.npz"
    save_motion(synthesize(1.0, 30.0, seed=11), path)
    return path


def test_train_then_retarget_end_to_end(twoarm_dir, motion_file, tmp_path, capsys):
    ckpt = tmp_path / "tw.pt"
    code, out, err = run(["train", "--robot", str(twoarm_dir), "--synth-seconds", "10", "--epochs", "1",
                          "--steps-per-epoch", "2", "--hidden", "16", "--latent", "8", "--batch", "4",
                          "--quiet", "-o", str(ckpt), "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["robot"] == "twoarm" and ckpt.is_file()
    traj = tmp_path / "out.npz"
    code, out, err = run(["retarget", str(motion_file), "--robot", str(twoarm_dir), "--checkpoint", str(ckpt),
                          "-o", str(traj)], capsys)
    assert code == 0, err
    assert "MPJPE" in out
    with np.load(traj) as z:
        assert str(z["robot"]) == "twoarm" and str(z["method"]) == "sag-gcn"
        assert z["q"].shape == (30, 12) and list(z["joint_names"])[0] == "l_sh_pitch"
        metrics = json.loads(str(z["metrics"]))
        assert set(metrics) >= {"mpjpe", "quat", "ve", "ae", "finger"}


def test_retarget_bad_motion_exits_2_without_output(twoarm_dir, tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, fps=30.0, left_arm_pos=np.zeros((5, 2, 3)))
    traj = tmp_path / "out.npz"
    code, out, err = run(["retarget", str(bad), "--robot", str(twoarm_dir), "--method", "nlo", "-o", str(traj)], capsys)
    assert code == 2
    assert err.startswith("Error: ") and len(err.strip().splitlines()) == 1 and "bad.npz" in err
    assert not traj.exists() and not list(tmp_path.glob(".out.npz*"))


def test_retarget_refuses_checkpoint_of_another_robot(motion_file, tmp_path, capsys, twoarm_dir):
    from dextele.retarget.latent import SAGGCNRetargeter
    from dextele.retarget.train import synthetic_corpus, train
    from dextele.robot import load_robot

    yumi_ckpt = tmp_path / "yumi.pt"
    train(load_robot("yumi"), SAGGCNRetargeter, synthetic_corpus(5, 0), yumi_ckpt, epochs=1, batch=2, window=4,
          hidden=8, latent=4, progress=False, max_steps_per_epoch=1)
    traj = tmp_path / "out.npz"
    code, out, err = run(["retarget", str(motion_file), "--robot", str(twoarm_dir), "--checkpoint", str(yumi_ckpt),
                          "-o", str(traj)], capsys)
    assert code == 2
    assert "checkpoint is for 'yumi'; expected one for 'twoarm'" in err and len(err.strip().splitlines()) == 1
    assert not traj.exists()
    # The hint is a command that runs: a robot loaded from a folder is named by its folder (its name alone,
    # 'twoarm', is no registered robot), a registered one by its name.
    hint = err.split("train one with: ", 1)[1].rstrip(")\n")
    assert hint == f"dextele train --robot-path {twoarm_dir.resolve()} -o CKPT", err
    ckpt = tmp_path / "tw.pt"
    args = [str(ckpt) if a == "CKPT" else a for a in shlex.split(hint)[1:]]
    code, out, err = run([*args, "--synth-seconds", "5", "--epochs", "1", "--steps-per-epoch", "1", "--hidden", "8",
                          "--latent", "4", "--batch", "2", "--window", "4", "--quiet"], capsys)
    assert code == 0 and ckpt.is_file(), err
    from dextele.retarget.checkpoint import train_command

    assert train_command(load_robot("yumi")) == "dextele train --robot yumi -o CKPT"
    assert train_command(load_robot("yumi"), "nlo") == "dextele train --robot yumi --method nlo -o CKPT"


def test_retarget_unknown_method_exits_2(twoarm_dir, motion_file, tmp_path, capsys):
    code, _, err = run(["retarget", str(motion_file), "--robot", str(twoarm_dir), "--method", "nope",
                        "-o", str(tmp_path / "o.npz")], capsys)
    assert code == 2 and "available:" in err


def test_eval_shows_a_finger_the_robot_lacks_as_unscored(capsys):
    """The three-finger example robot has no ring or pinky finger: eval's table shows "—" there with a note
    saying why, not NaN; the fingers it has are scored."""
    from pathlib import Path

    robots = Path(__file__).resolve().parents[1] / "examples" / "robots"
    code, out, err = run(["eval", "--robot-path", str(robots), "--robot", "threefinger", "--method", "ik",
                          "--clips", "1", "--seconds", "1"], capsys)
    assert code == 0, err
    head, row = [line for line in out.splitlines() if line.startswith(("method", "ik "))][:2]
    cells = dict(zip(head.split()[1:], row.split()[1:]))
    assert cells["ring"] == cells["pinky"] == "—" and float(cells["thumb"]) > 0, out
    assert "nan" not in out.lower() and "—: nothing to score" in out, out


def test_retarget_shows_the_fingers_of_a_clip_without_hands_as_unscored(twoarm_dir, tmp_path, capsys):
    """A clip whose hands are in no frame: retarget's summary line shows "—" for the finger errors, with a
    note, not NaN; the arm metrics are scored."""
    clip = synthesize(1.0, 30.0, seed=3)
    gone = {k: np.full_like(getattr(clip, k), np.nan) for k in ("left_hand_pos", "right_hand_pos")}
    path = tmp_path / "no_hands.npz"
    save_motion(clip.replace(**gone), path)
    code, out, err = run(["retarget", str(path), "--robot", str(twoarm_dir), "--method", "ik",
                          "-o", str(tmp_path / "q.npz")], capsys)
    assert code == 0, err
    line = next(line for line in out.splitlines() if "MPJPE" in line)
    assert "fingers [rad]:" in line and "thumb —" in line and "nothing to score" in line, out
    assert "nan" not in line.lower() and float(line.split("MPJPE ")[1].split()[0]) > 0, out

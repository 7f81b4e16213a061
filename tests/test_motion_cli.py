"""``dextele motion synth|info|plot|convert`` end to end (click runner)."""

import json

import numpy as np
from click.testing import CliRunner

from dextele.cli import cli, main
from dextele.motion import load_motion


def _run(*args):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_synth_info_plot(tmp_path):
    out = tmp_path / "s.npz"
    r = _run("motion", "synth", "--seconds", "2", "--fps", "20", "--seed", "3", "--noise", "0.002", "-o", str(out))
    assert r.exit_code == 0 and "40 frames at 20 fps" in r.output
    again = tmp_path / "t.npz"
    _run("motion", "synth", "--seconds", "2", "--fps", "20", "--seed", "3", "--noise", "0.002", "-o", str(again))
    np.testing.assert_array_equal(load_motion(out).left_hand_pos, load_motion(again).left_hand_pos)
    info = json.loads(_run("motion", "info", str(out), "--json").output)
    assert info["frames"] == 40 and info["fps"] == 20 and info["missing"]["left_hand"] == 0
    assert 0.4 < info["right"]["arm_length_m"] < 0.75
    assert set(info["right"]["finger_angle_deg"]) == {"thumb", "index", "middle", "ring", "pinky"}
    assert "missing frames" in _run("motion", "info", str(out)).output
    png = tmp_path / "s.png"
    r = _run("motion", "plot", str(out), "-o", str(png), "--frames", "2", "--axes")
    assert r.exit_code == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_convert_and_bad_input(tmp_path, capsys):
    hand = np.random.default_rng(0).normal(scale=0.03, size=(12, 21, 3))
    np.save(tmp_path / "h.npy", hand)
    out = tmp_path / "h.npz"
    r = _run("motion", "convert", str(tmp_path / "h.npy"), "--fps", "15", "-o", str(out), "--json")
    assert json.loads(r.output)[0]["frames"] == 12 and load_motion(out).fps == 15
    bad = tmp_path / "bad.npz"
    np.savez(bad, fps=np.float64(-1))
    try:
        main(["motion", "info", str(bad)])
    except SystemExit as exc:
        assert exc.code == 2
    err = capsys.readouterr().err
    assert err.startswith("Error: ") and str(bad) in err and err.count("\n") == 1


def test_info_says_what_is_absent_instead_of_none(tmp_path):
    from dextele.motion import save_motion
    from dextele.motion.synth import synthesize

    motion = synthesize(2, 20, 4)
    hand = motion.arrays()["left_hand_pos"]
    hand[:] = np.nan
    path = tmp_path / "no_left_hand.npz"
    save_motion(motion.replace(left_hand_pos=hand, meta={}), path)  # no source recorded either
    out = _run("motion", "info", str(path)).output
    assert "None" not in out, out
    assert "source not recorded" in out and "left_hand 40" in out and "hand missing" in out
    info = json.loads(_run("motion", "info", str(path), "--json").output)
    assert info["source"] is None and info["left"]["hand_length_m"] is None and info["missing"]["left_hand"] == 40

"""``dextele motion``: synthesise, inspect, plot and convert human motion clips."""

from __future__ import annotations

from pathlib import Path

import click

from dextele.cli import axes_option, echo_json


@click.group("motion")
def motion_group() -> None:
    """Human motion clips (DexTele motion v1): synth, info, plot, convert."""


@motion_group.command("synth")
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=10.0, show_default=True,
              help="Clip length [s].")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=30.0, show_default=True,
              help="Frame rate [Hz].")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same clip).")
@click.option("--noise", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="Camera-like white noise on every point, standard deviation [m].")
@click.option("--dropout", type=click.FloatRange(min=0, max=1), default=0.0, show_default=True,
              help="Probability per frame that a hand detection gap (1-15 frames) starts.")
@click.option("--height", type=click.FloatRange(min=1.0, max=2.3), default=None,
              help="Body height [m] (default: drawn from 1.50-1.95).")
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="Output .npz.")
@click.option("--json", "as_json", is_flag=True, help="Print the clip summary as JSON.")
def synth_cmd(seconds, fps, seed, noise, dropout, height, output, as_json) -> None:
    """Generate a synthetic upper-body + hand clip (reach, wave, point, pinch, grasp, two-handed, sign)."""
    from dextele.motion import save_motion
    from dextele.motion.summary import summarise
    from dextele.motion.synth import synthesize

    motion = synthesize(seconds, fps, seed, noise=noise, dropout=dropout, height=height)
    save_motion(motion, output)
    if as_json:
        echo_json(summarise(motion) | {"output": output})
    else:
        click.echo(f"wrote {output}: {motion.T} frames at {motion.fps:g} fps ({motion.duration:.2f} s), "
                   f"{len(motion.meta['timeline'])} gestures")


@motion_group.command("info")
@click.argument("file", type=click.Path(dir_okay=False))
@axes_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def info_cmd(file, axes, as_json) -> None:
    """Frames, fps, duration, missing frames per part and ranges of a motion file (motion v1 or any layout a
    registered reader takes; a file of several clips: each)."""
    from dextele.motion.summary import summarise
    from dextele.retarget.runner import load_clips

    clips = dict(load_clips([file], condition=False, axes=axes))  # as read, so it can say what conditioning would repair
    if len(clips) > 1:
        summaries = {name: summarise(m) for name, m in clips.items()}
        if as_json:
            echo_json(summaries)
            return
        for name, s in summaries.items():
            _print_info(f"{file} [{name}]", s)
        return
    s = summarise(next(iter(clips.values())))
    if as_json:
        echo_json(s)
        return
    _print_info(file, s)


def _print_info(file, s: dict) -> None:
    source = s["source"] if s["source"] is not None else "not recorded"
    click.echo(f"{file}: {s['frames']} frames at {s['fps']:g} fps ({s['duration_s']:.2f} s), source {source}")
    click.echo("  missing frames: " + ", ".join(f"{p} {n}" for p, n in s["missing"].items()))
    c = s["conditioning"]
    click.echo(f"  {'repaired frames' if c['recorded'] else 'not conditioned; conditioning would repair'}: "
               + ", ".join(f"{reason.replace('_', ' ')} {n['left']} left / {n['right']} right"
                           for reason, n in c["counts"].items())
               + (f" (One-Euro {c['one_euro']})" if c["one_euro"] else ""))
    for side in ("left", "right"):
        d = s[side]
        arm = f"arm {d['arm_length_m']} m" if d["arm_length_m"] is not None else "arm missing"
        hand = f"hand {d['hand_length_m']} m" if d["hand_length_m"] is not None else "hand missing"
        wrist = f", wrist range {d['wrist_range_m']}, reach {d['reach_range']}" if d["wrist_range_m"] else ""
        click.echo(f"  {side}: {arm}, {hand}{wrist}")
        angles = d["finger_angle_deg"]
        click.echo("    finger angle deg (min/median/max): " + ", ".join(
            f"{f} {a[0]:.0f}/{a[2]:.0f}/{a[4]:.0f}" if a else f"{f} -" for f, a in angles.items()))


@motion_group.command("plot")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="Output PNG.")
@click.option("--frames", "n_frames", type=click.IntRange(1, 12), default=4, show_default=True,
              help="How many evenly spaced frames to draw.")
@click.option("--axes", is_flag=True, help="Also draw the segment frames (x red, y green, z blue).")
def plot_cmd(file, output, n_frames, axes) -> None:
    """Draw the 3D skeleton (arms + hands) at a few frames."""
    from dextele.motion import load_motion
    from dextele.motion.plot import plot_motion

    idx = plot_motion(load_motion(file), output, n_frames=n_frames, frames=axes, title=Path(file).name)
    click.echo(f"wrote {output}: frames {idx}")


@motion_group.command("convert")
@click.argument("source", type=click.Path(exists=True, dir_okay=False))
@click.option("--from", "kind", default="auto", show_default=True, metavar="auto|READER",
              help="Input layout, a registered reader (built in: sign = Sign-dataset HDF5, mediapipe = MediaPipe "
                   "landmarks .npz, bvh, grab = a GRAB-style MANO pickle, hand-joints = a 21-joint hand pickle or "
                   ".npy [T, 21, 3], dexycb = the DexYCB pickle; `dextele plugins` lists all); auto picks by extension and content.")
@click.option("-o", "--output", type=click.Path(), required=True,
              help="Output .npz (for Sign HDF5: a folder, one <word>.npz per sign word).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Frame rate [Hz] for inputs that do not record one.")
@click.option("--side", type=click.Choice(["left", "right"]), default="right", show_default=True,
              help="Which hand a hand-only input is.")
@axes_option
@click.option("--json", "as_json", is_flag=True, help="Print what was written as JSON.")
def convert_cmd(source, kind, output, fps, side, axes, as_json) -> None:
    """Convert another layout into DexTele motion v1 files."""
    from dextele.motion import save_motion
    from dextele.motion.readers import read_any

    clips = read_any(source, kind=kind, fps=fps, side=side, axes=axes)
    written = []
    if len(clips) == 1 and not Path(output).is_dir() and str(output).endswith(".npz"):
        (name, motion), = clips.items()
        save_motion(motion, output)
        written.append({"name": name, "file": output, "frames": motion.T, "fps": motion.fps})
    else:
        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        for name, motion in clips.items():
            path = out / f"{_safe(name)}.npz"
            save_motion(motion, path)
            written.append({"name": name, "file": str(path), "frames": motion.T, "fps": motion.fps})
    if as_json:
        echo_json(written)
    else:
        for w in written:
            click.echo(f"wrote {w['file']}: {w['frames']} frames at {w['fps']:g} fps")


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "clip"

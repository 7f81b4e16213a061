"""``dextele render``: a video of a robot following a retargeted trajectory, beside the human skeleton.

The robot is shown with :class:`dextele.capture.scene.RobotScene` (MuJoCo offscreen). With ``--motion``,
each frame has two panels of the same size and the same camera: the robot on the left, and on the right
the human skeleton mapped into the robot's root frame by :func:`dextele.motion.mapping.map_to_robot`
(anchored at the robot's shoulders, scaled by the arm and hand length ratios: what the metrics compare).
Each panel carries its title (``robot: NAME (METHOD)``, ``human``, with the side colours of
:mod:`dextele.style`: left blue, right red). The camera is aimed once for the whole clip so that every
robot geom in every frame, and the skeleton, stay inside the image (:func:`frame_clip`).

Trajectory file (docs/retargeting.md): ``robot`` (str), ``method`` (str), ``fps``, ``joint_names`` [N],
``q`` [T, N] [rad | m], ``metrics`` (JSON string). Videos are ``.gif`` (Pillow) or ``.mp4`` (H.264 through
imageio-ffmpeg, the ``sim`` extra), written atomically.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import click
import numpy as np

from dextele.cli import echo_json, robot_path_option
from dextele.errors import InputError, require
from dextele.io import atomic_path
from dextele.motion.skeleton import FINGER_CHAINS
from dextele.progress import advance, progress_bar, quiet_option
from dextele.style import SIDE_RGBA, side_hex
from dextele.trajectory import Trajectory, TrajectoryError, load_trajectory

VIDEO_SUFFIXES = (".gif", ".mp4")
LEFT_RGBA = SIDE_RGBA["left"]
RIGHT_RGBA = SIDE_RGBA["right"]
ARM_RADIUS, HAND_RADIUS = 0.014, 0.005
# Bones of the 21-point hand (MediaPipe order): each finger from the wrist, and the knuckle line.
HAND_BONES = [bone for chain in FINGER_CHAINS.values() for bone in zip((0, *chain), chain)] + \
    [(FINGER_CHAINS[a][0], FINGER_CHAINS[b][0]) for a, b in (("index", "middle"), ("middle", "ring"), ("ring", "pinky"))]


def _columns(traj: Trajectory, robot, source: Path) -> np.ndarray:
    """[T, N] q in the robot's actuated joint order (the file may list them in another order)."""
    actuated = robot.descriptor.actuated_joints
    index = {name: i for i, name in enumerate(traj.joint_names)}
    missing = [name for name in actuated if name not in index]
    if missing or len(index) != len(actuated):
        extra = [name for name in traj.joint_names if name not in actuated]
        what = f"lacks {missing[0]!r}" if missing else f"has {extra[0]!r}" if extra else "repeats a joint"
        raise TrajectoryError(f"{source}: joint_names: {what}; expected the {len(actuated)} actuated joints of "
                              f"{robot.name}: {', '.join(actuated)}")
    q = traj.q[:, [index[name] for name in actuated]]
    return np.clip(q, robot.limits[:, 0], robot.limits[:, 1])


def video_writer(path: os.PathLike | str, fps: float, keyframe_interval: int | None = None):
    """An imageio writer for ``path`` by its suffix: ``.gif`` (Pillow) or ``.mp4`` (H.264, yuv420p,
    imageio-ffmpeg).

    Use as a context manager and ``append_data(image)`` each [H, W, 3] uint8 frame; pair it with
    :func:`dextele.io.atomic_path` (which keeps the suffix) for an atomic video file. ``keyframe_interval``
    (``.mp4``): a key frame every that many frames (small values make seeking to any frame fast, as a
    dataset reader does; default: the encoder's).

    Raises:
        InputError: an unknown suffix.
        MissingExtraError: imageio / imageio-ffmpeg are not installed (the ``sim`` extra).
    """
    suffix = Path(path).suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise InputError(f"{path}: unknown video type {suffix or '(none)'!r}; expected .mp4 or .gif")
    iio = require("imageio.v2", "sim")
    if suffix == ".gif":
        return iio.get_writer(path, format="GIF-PIL", mode="I", duration=1000.0 / fps, loop=0)
    require("imageio_ffmpeg", "sim")
    extra = ["-g", str(int(keyframe_interval))] if keyframe_interval else []
    return iio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=7,
                          macro_block_size=2, ffmpeg_log_level="error", output_params=extra)


def skeleton_segments(targets, t: int):
    """Capsules of the mapped human skeleton at frame ``t``: arms, the shoulder line and both hands.

    Args:
        targets: :class:`dextele.motion.mapping.RobotTargets`.
        t: Frame index.

    Returns:
        A list of :data:`dextele.capture.scene.Segment` (missing parts are NaN and skipped by the scene).
    """
    segments = []
    for side, rgba in (("left", LEFT_RGBA), ("right", RIGHT_RGBA)):
        arm = targets.arm_pos[side][t]
        segments += [(arm[0], arm[1], ARM_RADIUS, rgba), (arm[1], arm[2], ARM_RADIUS, rgba)]
        hand = targets.hand_pos[side][t]
        segments += [(hand[a], hand[b], HAND_RADIUS, rgba) for a, b in HAND_BONES]
    shoulders = (targets.arm_pos["left"][t, 0], targets.arm_pos["right"][t, 0])
    segments.append((shoulders[0], shoulders[1], ARM_RADIUS, (0.5, 0.5, 0.5, 1.0)))
    return segments


CAMERA_SAMPLES = 120
"""Frames of a clip (evenly spaced) whose robot pose the camera framing covers; a frame between two
samples moves the arms by a small fraction of their reach at 30 fps, inside the framing margin."""


def frame_clip(scene, q: np.ndarray, targets=None) -> None:
    """Aim ``scene``'s camera so that the robot's geoms over the clip ``q`` [T, N] (and the mapped skeleton
    of ``targets``, when given) fit in the image, and lower the floor under anything that goes below it;
    leaves the scene at ``q[0]``."""
    idx = np.unique(np.linspace(0, len(q) - 1, min(len(q), CAMERA_SAMPLES)).round().astype(int))
    points = []
    for t in idx:
        scene.set_q(q[t])
        points.append(scene.robot_points())
    if targets is not None:
        for side in ("left", "right"):
            points += [targets.arm_pos[side].reshape(-1, 3), targets.hand_pos[side].reshape(-1, 3)]
    points = np.concatenate(points)
    scene.set_q(q[0])
    scene.place_floor(below=float(np.nanmin(points[:, 2])))
    scene.frame(points)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def label_panel(image: np.ndarray, parts: list[tuple[str, str]]) -> np.ndarray:
    """``image`` [H, W, 3] with a title in its top-left corner: ``parts`` are (text, colour) drawn one after
    another on a dark band, so they read on the sky and on the floor."""
    from PIL import Image, ImageDraw

    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    font = _font(max(9, image.shape[0] // 20))
    x = y = max(2, image.shape[0] // 80)
    boxes = []
    for text, _ in parts:
        box = draw.textbbox((x, y), text, font=font)
        boxes.append(box)
        x = box[2] + font.size // 2 if hasattr(font, "size") else box[2] + 5
    pad = 2
    draw.rectangle((boxes[0][0] - pad, min(b[1] for b in boxes) - pad, boxes[-1][2] + pad,
                    max(b[3] for b in boxes) + pad), fill=(30, 30, 34))
    for (text, colour), box in zip(parts, boxes):
        draw.text((box[0], y), text, fill=colour, font=font)
    return np.asarray(picture)


def panel_titles(robot_name: str, method: str) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """Titles of the robot panel and the human panel (the human one names the side colours)."""
    return ([(f"robot: {robot_name} ({method})", "#ffffff")],
            [("human", "#ffffff"), ("left", _light(side_hex("left"))), ("right", _light(side_hex("right")))])


def _light(hex_colour: str) -> str:
    """A lighter tint of a side colour, readable on the dark title band."""
    rgb = [int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)]
    return "#" + "".join(f"{round(c + (255 - c) * 0.35):02x}" for c in rgb)


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` → (W, H): even integers from 32 to 2048 [px]."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size: {text!r} is not WxH; expected e.g. 320x240") from None
    if not (32 <= w <= 2048 and 32 <= h <= 2048 and w % 2 == 0 and h % 2 == 0):
        raise InputError(f"--size: {text!r}; expected even width and height between 32 and 2048 pixels")
    return w, h


def render_video(traj: Trajectory, robot, output: os.PathLike | str, *, motion=None, fps: float | None = None,
                 size: tuple[int, int] = (320, 240), source: Path | None = None) -> dict:
    """Render a trajectory to a video file (atomically).

    Args:
        traj: The trajectory.
        robot: The robot it was made for.
        output: ``.gif`` or ``.mp4`` path.
        motion: The human motion to show beside the robot (same number of frames), or None.
        fps: Video frame rate [Hz] (default: the trajectory's).
        size: (width, height) of each panel [px].
        source: The trajectory's file, for error messages.

    Returns:
        ``{"output", "frames", "fps", "width", "height", "render_ms_per_frame", "panels"}``.
    """
    from dextele.capture.scene import RobotScene

    output = Path(output)
    source = source or Path("trajectory")
    suffix = output.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise InputError(f"{output}: -o: unknown video type {output.suffix or '(none)'!r}; expected .mp4 or .gif")
    q = _columns(traj, robot, source)
    targets = None
    if motion is not None:
        if motion.T != traj.T:
            raise InputError(f"--motion: {motion.T} frames; expected {traj.T}, the frames of {source}")
        from dextele.motion.mapping import map_to_robot
        from dextele.robot.kinematics import kinematics_of

        targets = map_to_robot(motion, kinematics_of(robot))
    fps = float(fps or traj.fps)
    width, height = size
    render_s = 0.0
    robot_title, human_title = panel_titles(robot.name, traj.method)
    with RobotScene(robot, width=width, height=height) as scene, atomic_path(output) as tmp:
        frame_clip(scene, q, targets)
        with video_writer(tmp, fps) as writer, progress_bar(traj.T, "render"):
            for t in range(traj.T):
                start = time.perf_counter()
                image = label_panel(scene.render(q[t]), robot_title)
                if targets is not None:
                    human = scene.render(segments=skeleton_segments(targets, t), show_robot=False)
                    image = np.concatenate([image, label_panel(human, human_title)], axis=1)
                render_s += time.perf_counter() - start
                writer.append_data(image)
                advance()
    return {"output": str(output), "frames": traj.T, "fps": fps, "width": int(image.shape[1]),
            "height": int(image.shape[0]), "panels": 1 if targets is None else 2,
            "render_ms_per_frame": 1000.0 * render_s / traj.T}


@click.command("render")
@click.argument("trajectory", type=click.Path(dir_okay=False))
@click.option("--motion", "motion_path", type=click.Path(dir_okay=False), default=None,
              help="Human motion (.npz) to show beside the robot, mapped into the robot's frame.")
@robot_path_option
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Video file: .mp4 or .gif.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Video frame rate [Hz] (default: the trajectory's).")
@click.option("--size", default="320x240", show_default=True, help="Size WxH of each panel [px] (even numbers).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@quiet_option
def render_cmd(trajectory, motion_path, robot_paths, output, fps, size, as_json) -> None:
    """Render TRAJECTORY (a retargeted .npz) as a MuJoCo video of the robot, beside the human skeleton (--motion)."""
    from dextele.robot import load_robot

    size_wh = parse_size(size)
    traj = load_trajectory(trajectory)
    robot = load_robot(traj.robot, robot_paths)
    motion = None
    if motion_path is not None:
        from dextele.motion import load_motion

        motion = load_motion(motion_path)
    report = render_video(traj, robot, output, motion=motion, fps=fps, size=size_wh, source=Path(trajectory))
    if as_json:
        echo_json(report)
        return
    click.echo(f"wrote {report['output']}: {report['frames']} frames at {report['fps']:g} fps, "
               f"{report['width']}x{report['height']}, {report['render_ms_per_frame']:.1f} ms/frame to render")

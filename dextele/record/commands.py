"""``dextele replay DIR``: what a recorded dataset holds, and one of its episodes in the viewer or as a video."""

from __future__ import annotations

import click
import numpy as np

from dextele.cli import echo_json, robot_path_option
from dextele.progress import quiet_option
from dextele.record.layout import DatasetError


def episode_trajectory(dataset, k: int):
    """Episode ``k``'s commands (``action``) as a :class:`~dextele.trajectory.Trajectory` of the dataset's robot."""
    from dextele.trajectory import Trajectory

    frames = dataset.episode(k)
    method = dataset.session(k).get("method", "")
    return Trajectory(robot=dataset.info["robot_type"], method=method, fps=float(dataset.fps),
                      joint_names=dataset.joint_names, q=frames["action"].astype(float)), frames


def summary_lines(summary: dict) -> list[str]:
    """The dataset summary as text: counts, fps, joints, camera, then one line per episode and its events."""
    video = summary["video"]
    lines = [f"{summary['root']}: LeRobot dataset {summary['codebase_version']}, robot {summary['robot_type']}, "
             f"{summary['total_episodes']} episodes, {summary['total_frames']} frames at {summary['fps']} fps",
             f"  joints ({len(summary['joints'])}): {', '.join(summary['joints'])}",
             f"  camera: {video['key']} {video['shape'][1]}x{video['shape'][0]} {video['codec']}" if video
             else "  camera: none"]
    for e in summary["episodes"]:
        verdict = f", grasp {e['verdict']}" if e["verdict"] else ""
        if e["first_contact_frame"] is not None:
            verdict += f" (first contact at frame {e['first_contact_frame']})"
        lines.append(f"  episode {e['episode_index']}: {e['frames']} frames ({e['seconds']:.2f} s), "
                     f"task {e['task']!r}, {len(e['events'])} events{verdict}")
        for event in e["events"]:
            details = ", ".join(f"{k}={v}" for k, v in event.items() if k not in ("frame_index", "side", "event"))
            lines.append(f"    frame {event['frame_index']}: {event.get('side', '')} {event.get('event', '')}"
                         + (f" ({details})" if details else ""))
    return lines


@click.command("replay")
@click.argument("dataset_dir", type=click.Path(file_okay=False))
@click.option("--episode", type=click.IntRange(min=0), default=0, show_default=True,
              help="Episode to show (--view) or render (--video-out).")
@click.option("--view", is_flag=True, help="Play the episode in the browser viewer (view extra) until Ctrl-C.")
@click.option("--port", type=click.IntRange(1, 65535), default=8080, show_default=True, help="Port of the viewer.")
@click.option("--video-out", type=click.Path(dir_okay=False), default=None,
              help="Render the episode's commands as a video (.mp4 or .gif) of the robot.")
@robot_path_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable summary.")
@quiet_option
def replay_cmd(dataset_dir, episode, view, port, video_out, robot_paths, as_json) -> None:
    """Summarise DATASET_DIR (a dataset recorded by teleop --record: episodes, frames, fps, joints, grasp events);
    with --view or --video-out, replay one episode's commands on the robot."""
    from dextele.record.reader import open_dataset

    dataset = open_dataset(dataset_dir)
    summary = dataset.summary()
    if (view or video_out) and episode >= summary["total_episodes"]:
        raise DatasetError(f"{dataset_dir}: --episode {episode}: no such episode; the dataset has "
                           f"{summary['total_episodes']}")
    report = dict(summary)
    robot = None
    if view or video_out:
        from dextele.robot import load_robot

        robot = load_robot(dataset.info["robot_type"], robot_paths)
        if list(robot.descriptor.actuated_joints) != dataset.joint_names:
            raise DatasetError(f"{dataset.root}: observation.state names {dataset.joint_names}; the robot "
                               f"{robot.name} now has {list(robot.descriptor.actuated_joints)}")
    if video_out:
        from dextele.capture.render import render_video

        traj, _ = episode_trajectory(dataset, episode)
        report["video_out"] = render_video(traj, robot, video_out, source=dataset.root)
    if as_json:
        echo_json(report)
    else:
        for line in summary_lines(summary):
            click.echo(line)
        if video_out:
            click.echo(f"wrote {video_out}")
    if view:
        _serve_episode(dataset, episode, robot, port)


def _serve_episode(dataset, k: int, robot, port: int) -> None:
    """Episode ``k`` on the viewer's timeline (commands, latency, right-hand forces) until Ctrl-C."""
    from dextele.viewer import TrajectoryPlayer, Viewer, frame_figures, serve_until_interrupted

    traj, frames = episode_trajectory(dataset, k)
    extra = {"latency_ms": frames["teleop.latency_ms"].astype(float)}
    force = frames["observation.force.right"].astype(float)
    if np.isfinite(force).any():
        extra["hand_force"] = force
    figures = frame_figures(robot, traj.q, traj.fps, extra=extra)
    viewer = Viewer(robot, port=port, title=f"DexTele · replay · episode {k}")
    player = TrajectoryPlayer(viewer, traj.q, traj.fps, figures=figures)
    click.echo(f"viewer: {viewer.url}  (episode {k}: {player.T} frames at {player.fps:g} fps; Ctrl-C to stop)")

    def close() -> None:
        player.stop()
        viewer.close()

    serve_until_interrupted(close)

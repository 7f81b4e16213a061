"""Matplotlib pictures of a motion clip: the 3D skeleton (arms + hands) at a few frames.

Sides use the colours of :mod:`dextele.style` (left blue, right red; a legend says so). Matplotlib's 3D
axes draw their tick and axis labels outside the axes box, where ``tight_layout`` does not look, so each 3D
box is zoomed out inside its axes (:data:`BOX_ZOOM`) and the subplots are then moved in until every label
is inside the figure (:func:`fit_inside`).
"""

from __future__ import annotations

import os

import numpy as np

from dextele.motion.format import SIDES, Motion
from dextele.motion.skeleton import FINGER_CHAINS
from dextele.style import SIDE_RGBA, side_hex

_COLORS = {side: side_hex(side) for side in SIDE_RGBA}
BOX_ZOOM = 0.8
"""Size of a 3D axes box within its axes (matplotlib's default 1.0 puts the z label outside the figure)."""


def draw_skeleton(ax, motion: Motion, t: int, frames: bool = False, axis_length: float = 0.06) -> None:
    """Draw frame ``t`` of ``motion`` on a 3D axes (torso frame: x forward, y left, z up).

    Args:
        ax: A matplotlib ``Axes3D``.
        motion: The clip.
        t: Frame index.
        frames: Also draw each segment frame's axes (x red, y green, z blue).
        axis_length: Length [m] of the drawn frame axes.
    """
    from dextele.geometry import quat_to_matrix

    for side in SIDES:
        arm = motion.arm_pos(side)[t]
        c = _COLORS[side]
        if np.isfinite(arm).all():
            ax.plot(*arm.T, "-o", color=c, lw=2.5, ms=4)
        shoulders = np.stack([motion.left_arm_pos[t, 0], motion.right_arm_pos[t, 0]])
        if np.isfinite(shoulders).all():
            ax.plot(*shoulders.T, "-", color="0.4", lw=2)
        hand = motion.hand_pos(side)[t]
        if np.isfinite(hand).all():
            for chain in FINGER_CHAINS.values():
                pts = hand[[0, *chain]]
                ax.plot(*pts.T, "-", color=c, lw=1)
            ax.scatter(*hand.T, color=c, s=4)
        if frames and np.isfinite(arm).all():
            R = quat_to_matrix(motion.arm_quat(side)[t])
            origins = [arm[0], arm[1], hand[0] if np.isfinite(hand).all() else arm[2]]
            for o, Rk in zip(origins, R):
                for k, col in enumerate(("r", "g", "b")):
                    ax.plot(*np.stack([o, o + axis_length * Rk[:, k]]).T, color=col, lw=1.5)


def _equal_axes(ax, points: np.ndarray) -> None:
    pts = points[np.isfinite(points).all(axis=-1)]
    if len(pts) == 0:
        return
    mid = (pts.max(0) + pts.min(0)) / 2
    r = max((pts.max(0) - pts.min(0)).max() / 2, 0.05)
    ax.set_xlim(mid[0] - r, mid[0] + r)
    ax.set_ylim(mid[1] - r, mid[1] + r)
    ax.set_zlim(mid[2] - r, mid[2] + r)
    ax.set_box_aspect(None, zoom=BOX_ZOOM)
    ax.set_xlabel("x fwd [m]", labelpad=2)
    ax.set_ylabel("y left [m]", labelpad=2)
    ax.zaxis.set_rotate_label(False)
    ax.set_zlabel("z up [m]", rotation=90, labelpad=2)
    ax.tick_params(labelsize=7, pad=0)


def _axes_of(ax) -> list:
    """The x, y (and z) axis objects of an axes."""
    return [ax.xaxis, ax.yaxis] + ([ax.zaxis] if hasattr(ax, "zaxis") else [])


def fit_inside(fig, pad_px: float = 4.0, rounds: int = 4) -> None:
    """Shrink the subplot area until every axes' drawn extent (ticks and labels included) is inside ``fig``
    with ``pad_px`` to spare; run after ``tight_layout``."""
    from matplotlib.transforms import Bbox

    for _ in range(rounds):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        boxes = [ax.get_tightbbox(renderer) for ax in fig.axes]
        boxes += [axis.get_tightbbox(renderer) for ax in fig.axes for axis in _axes_of(ax)]  # 3D ticks
        used = Bbox.union([b for b in boxes if b is not None])
        width, height = fig.bbox.width, fig.bbox.height
        over = [pad_px - used.x0, used.x1 - (width - pad_px), pad_px - used.y0, used.y1 - (height - pad_px)]
        if max(over) <= 0:
            return
        left, right, bottom, top = (max(0.0, v) for v in over)
        p = fig.subplotpars
        fig.subplots_adjust(left=p.left + left / width, right=p.right - right / width,
                            bottom=p.bottom + bottom / height, top=p.top - top / height)


def motion_figure(motion: Motion, n_frames: int = 4, frames: bool = False,
                  view: tuple[float, float] = (20.0, -150.0), title: str | None = None):
    """The figure of :func:`plot_motion` (a matplotlib ``Figure``; close it with ``plt.close``) and the
    frame indices drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    idx = sorted(set(np.linspace(0, motion.T - 1, max(1, n_frames)).round().astype(int).tolist()))
    fig = plt.figure(figsize=(4 * len(idx), 4.4))
    every = np.concatenate([np.concatenate([motion.arm_pos(s)[idx].reshape(-1, 3),
                                            motion.hand_pos(s)[idx].reshape(-1, 3)]) for s in SIDES])
    for k, t in enumerate(idx):
        ax = fig.add_subplot(1, len(idx), k + 1, projection="3d")
        draw_skeleton(ax, motion, t, frames=frames)
        _equal_axes(ax, every)
        ax.view_init(*view)
        ax.set_title(f"frame {t} ({t / motion.fps:.2f} s)", fontsize=9)
    fig.suptitle(title if title is not None else str(motion.meta.get("source", "")), fontsize=10)
    fig.legend(handles=[Line2D([], [], color=_COLORS[s], lw=2.5, label=s) for s in SIDES], loc="upper right",
               fontsize=8, frameon=False)
    fig.tight_layout()
    fit_inside(fig)
    return fig, idx


def plot_motion(motion: Motion, out: os.PathLike | str, n_frames: int = 4, frames: bool = False,
                view: tuple[float, float] = (20.0, -150.0), title: str | None = None) -> list[int]:
    """Save a picture of the skeleton at ``n_frames`` evenly spaced frames.

    Args:
        motion: The clip.
        out: Image path (PNG, written atomically).
        n_frames: How many frames to draw side by side.
        frames: Draw segment frame axes too.
        view: Camera elevation and azimuth [deg].
        title: Figure title (default: the clip's source).

    Returns:
        The frame indices drawn.
    """
    import matplotlib.pyplot as plt

    from dextele.io import atomic_path

    fig, idx = motion_figure(motion, n_frames, frames, view, title)
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return idx


def frames_figure(out: os.PathLike | str) -> None:
    """Render the segment-frame picture of ``docs/frames.md``: a synthetic pose with every frame's axes,
    and a close-up of the right hand with the points that define its frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dextele.geometry import quat_to_matrix
    from dextele.io import atomic_path
    from dextele.motion.format import Motion
    from dextele.motion.synth import Body, forward

    body = Body(1.75)
    theta = {s: np.zeros((1, 27)) for s in SIDES}
    theta["left"][0, [0, 1, 3, 4]] = [np.radians(45), np.radians(30), np.radians(35), np.radians(88)]  # palm down
    theta["right"][0, [0, 3, 4]] = [np.radians(10), np.radians(90), 0.0]  # forearm forward, thumb up
    for s in SIDES:
        theta[s][0, 7:11] = [0.9, 0.2, 0.1, 0.1]
    parts = {s: forward(body, s, theta[s]) for s in SIDES}
    motion = Motion(fps=1.0, **{f"{s}_{k}": v for s in SIDES for k, v in
                                zip(("arm_pos", "arm_quat", "hand_pos"), parts[s])})
    fig = plt.figure(figsize=(11, 5.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    draw_skeleton(ax, motion, 0, frames=True, axis_length=0.08)
    ax.quiver(0, 0, 0, 0.15, 0, 0, color="r")
    ax.quiver(0, 0, 0, 0, 0.15, 0, color="g")
    ax.quiver(0, 0, 0, 0, 0, 0.15, color="b")
    ax.text(0, 0, 0.17, "torso", fontsize=8)
    pts = np.concatenate([motion.left_arm_pos[0], motion.right_arm_pos[0], motion.left_hand_pos[0],
                          motion.right_hand_pos[0]])
    _equal_axes(ax, pts)
    ax.view_init(18, -135)
    ax.set_title("segment frames (x red, y green, z blue)\nleft arm raised forward, palm down; right: forearm forward, thumb up",
                 fontsize=9)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    hand = motion.right_hand_pos[0]
    for chain in FINGER_CHAINS.values():
        ax2.plot(*hand[[0, *chain]].T, "-", color=_COLORS["right"], lw=1.2)
    ax2.scatter(*hand.T, color=_COLORS["right"], s=8)
    for i in (0, 1, 2, 4, 5, 6, 8, 9, 17):
        ax2.text(*hand[i], f" {i}", fontsize=8)
    R = quat_to_matrix(motion.right_arm_quat[0, 2])
    for k, (col, name) in enumerate(zip(("r", "g", "b"), ("x: 0→9", "y: 17→5 ⊥ x", "z = x × y (back of hand)"))):
        tip = hand[0] + 0.07 * R[:, k]
        ax2.plot(*np.stack([hand[0], tip]).T, color=col, lw=2)
        ax2.text(*tip, name, color=col, fontsize=8)
    _equal_axes(ax2, hand)
    ax2.view_init(25, -60)
    ax2.set_title("right hand frame (MediaPipe points; thumb up)", fontsize=9)
    fig.tight_layout()
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)

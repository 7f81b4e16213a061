"""Preview pictures of robots: MuJoCo offscreen renders of the neutral pose and a reaching pose.

``python -m dextele.robot.parts.preview plugins/robots/yumi`` writes ``preview.png`` into the robot folder
(needs ``MUJOCO_GL=egl`` or ``osmesa`` on a machine without a display; the ``sim`` extra). Every
built-in robot's ``preview.png`` is made this way.

The reaching pose: both wrists moved by gradient descent on the torch FK (from the neutral pose) to a
point in front of the shoulder at shoulder height, 80 % of the arm's extent away; fingers half closed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from dextele.errors import require
from dextele.robot.kinematics import kinematics_of
from dextele.robot.robot import Robot, load_descriptor
from dextele.robot.schema import SIDES

_COLOURS = {"hand": (0.80, 0.80, 0.83, 1.0), "arm": (0.92, 0.93, 0.95, 1.0), "joint": (0.38, 0.44, 0.55, 1.0),
            "body": (0.30, 0.31, 0.34, 1.0), "palm": (0.18, 0.18, 0.20, 1.0)}


def reaching_pose(robot: Robot, steps: int = 300, spread: float | None = None) -> np.ndarray:
    """[N] an actuated configuration with both wrists reaching forward at shoulder height, fingers half closed.

    Args:
        robot: The robot.
        steps: Gradient steps on the torch FK.
        spread: Target distance [m] of each wrist from the root's x-z plane; ``None`` keeps each in front of
            its shoulder, 0 brings both wrists to one point (the hands then touch).
    """
    kin = kinematics_of(robot, dtype=torch.float64)
    d = robot.descriptor
    lim = torch.as_tensor(robot.limits)
    q0 = torch.as_tensor(robot.neutral)[None]
    with torch.no_grad():
        pos0, _ = kin.fk(q0)
    targets = {}
    for side in SIDES:
        f = d.arms[side].frames
        s, e, w = (pos0[0, kin.frame_index(n)] for n in (f.shoulder, f.elbow, f.wrist))
        extent = float((e - s).norm() + (w - e).norm())
        targets[side] = s + torch.tensor([0.8 * extent, 0.0, 0.0], dtype=torch.float64)
        if spread is not None:
            targets[side][1] = spread if side == "left" else -spread
    q = q0.clone().requires_grad_(True)
    opt = torch.optim.Adam([q], lr=0.03)
    for _ in range(steps):
        pos, _ = kin.fk(q)
        loss = sum(((pos[0, kin.frame_index(d.arms[s].frames.wrist)] - targets[s]) ** 2).sum() for s in SIDES)
        loss = loss + 1e-3 * ((q - q0) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            q.copy_(torch.maximum(torch.minimum(q, lim[:, 1]), lim[:, 0]))
    out = q.detach()[0].numpy().copy()
    if d.hands:
        for side in SIDES:
            for joint in d.hand_joints(side):
                i = d.actuated_joints.index(joint)
                out[i] = robot.limits[i, 0] + 0.5 * (robot.limits[i, 1] - robot.limits[i, 0])
    return out


def _category(body: str, robot: Robot) -> str:
    d = robot.descriptor
    hand_links = set()
    if d.hands:
        for side in SIDES:
            for ff in d.hands[side].fingers.values():
                hand_links |= {ff.base, ff.middle, ff.tip}
    if "hand_base" in body:
        return "palm"
    if body in hand_links or body.startswith(("L_", "R_")):
        return "hand"
    return "arm" if body in {robot.urdf_info.joints[j].child for j in d.actuated_joints} else "body"


def render_preview(robot: Robot, path: Path, size: int = 400) -> Path:
    """Render the neutral and the reaching pose side by side into a PNG.

    Args:
        robot: The validated robot.
        path: Output PNG path (written atomically).
        size: Height and width of each view [px].

    Returns:
        ``path``.
    """
    mujoco = require("mujoco", "sim")
    imageio = require("imageio", "sim")
    from dextele.io import atomic_path

    kin = kinematics_of(robot, dtype=torch.float64)
    model = mujoco.MjModel.from_xml_path(str(robot.urdf_path))
    model.vis.headlight.ambient[:] = (0.45, 0.45, 0.45)
    model.vis.headlight.diffuse[:] = (0.6, 0.6, 0.6)
    for g in range(model.ngeom):
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g])) or ""
        kind = "joint" if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE and _category(body, robot) == "arm" \
            else _category(body, robot)
        model.geom_rgba[g] = _COLOURS[kind]
    data = mujoco.MjData(model)
    names = list(kin.model.names)[1:]
    renderer = mujoco.Renderer(model, size, size)
    views = []
    try:
        for q in (robot.neutral, reaching_pose(robot)):
            data.qpos[:] = 0.0
            for name, angle in zip(names, kin.model_angles(q)):
                jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
                data.qpos[model.jnt_qposadr[jid]] = angle
            mujoco.mj_kinematics(model, data)
            lo, hi = data.xpos[1:].min(axis=0), data.xpos[1:].max(axis=0)
            cam = mujoco.MjvCamera()
            cam.lookat[:] = (lo + hi) / 2
            cam.distance = 2.2 * float(np.max(hi - lo)) + 0.3
            cam.azimuth, cam.elevation = 125.0, -15.0
            renderer.update_scene(data, cam)
            views.append(renderer.render())
    finally:
        renderer.close()
    picture = np.concatenate(views, axis=1)
    with atomic_path(path, suffix=".png") as tmp:
        imageio.imwrite(tmp, picture)
    return path


def main(argv: list[str] | None = None) -> int:
    """Command line: render ``preview.png`` into each robot folder given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="robot folders (holding robot.yaml)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for folder in args.folders:
        robot = load_descriptor(folder)
        print("wrote:", render_preview(robot, robot.folder / "preview.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

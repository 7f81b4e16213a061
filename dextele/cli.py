"""The ``dextele`` command line.

Subcommands are imported lazily (``LAZY_COMMANDS``), so ``dextele robots list`` does not pay for torch or
MuJoCo imports. Every :class:`~dextele.errors.InputError` becomes one ``Error: ...`` line and exit status 2;
any other :class:`~dextele.errors.DexTeleError` exits with status 1.
"""

from __future__ import annotations

import importlib
import json
import sys
import warnings

import click

from dextele import __version__
from dextele.errors import DexTeleError, InputError

LAZY_COMMANDS = {
    "plugins": "dextele.cli:plugins_cmd",
    "robots": "dextele.cli:robots_group",
    "bench": "dextele.bench:bench_group",
    "motion": "dextele.motion.cli:motion_group",
    "train": "dextele.retarget.cli:train_cmd",
    "retarget": "dextele.retarget.cli:retarget_cmd",
    "eval": "dextele.retarget.cli:eval_cmd",
    "batch": "dextele.batch.cli:batch_cmd",
    "grasp": "dextele.grasp.cli:grasp_group",
    "vlm": "dextele.vlm.cli:vlm_group",
    "capture": "dextele.capture.cli:capture_cmd",
    "render": "dextele.capture.cli:render_cmd",
    "teleop": "dextele.capture.cli:teleop_cmd",
    "fetch-models": "dextele.capture.models:fetch_models_cmd",
    "demo": "dextele.demo:demo_cmd",
    "view": "dextele.viewer:view_cmd",
    "replay": "dextele.record.commands:replay_cmd",
}


class LazyGroup(click.Group):
    """A click group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(name for name in LAZY_COMMANDS if self._load(name) is not None)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        return self._load(name)

    def invoke(self, ctx: click.Context):
        """Run the subcommand; a :class:`DexTeleError` becomes one ``Error: ...`` line (exit 2 for bad input)."""
        try:
            return super().invoke(ctx)
        except DexTeleError as exc:
            error = click.ClickException(str(exc))
            error.exit_code = 2 if isinstance(exc, InputError) else 1
            raise error from exc

    @staticmethod
    def _load(name: str) -> click.Command | None:
        target = LAZY_COMMANDS.get(name)
        if target is None:
            return None
        module_name, attr = target.split(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                return None  # that subsystem is not part of this installation
            raise
        return getattr(module, attr, None)  # a module that does not (yet) define the command


def robot_path_option(func):
    """``--robot-path DIR`` (repeatable): extra robot folders, in addition to ``DEXTELE_ROBOT_PATH``."""
    return click.option(
        "--robot-path", "robot_paths", multiple=True, type=click.Path(file_okay=False),
        help="Extra robot folder (or folder of robot folders); repeatable. Also read from DEXTELE_ROBOT_PATH.",
    )(func)


def no_limit_option(func):
    """``--no-limit``: turn the motion limiter off (research only)."""
    return click.option("--no-limit", is_flag=True,
                        help="Research only: skip the motion limiter, so commands may exceed the robot's joint "
                             "velocity and acceleration limits (never send them to a real robot).")(func)


def _check_axes(ctx, param, value):
    """``--axes``: validated on parsing (one line naming the option, the value and what is expected)."""
    if value is not None:
        from dextele.motion.axes import axes_text, parse_axes

        value = axes_text(parse_axes(value))
    return value


def axes_option(func):
    """``--axes A,B,C``: the source's axes for DexTele's x (forward), y (left), z (up) (docs/formats.md,
    "Source axes"), for readers of other layouts."""
    return click.option("--axes", default=None, metavar="A,B,C", callback=_check_axes,
                        help="Source axes of a non-DexTele input, for DexTele's x (forward), y (left), z (up) in "
                             "turn, e.g. -z,x,-y (camera facing the person), z,x,y (y up) or x,y,z (z up); "
                             "default: the reader's own (docs/formats.md, 'Source axes').")(func)


def echo_json(data) -> None:
    """Print ``data`` as indented JSON."""
    click.echo(json.dumps(data, indent=2, default=str))


@click.group(cls=LazyGroup)
@click.version_option(__version__, prog_name="dextele")
def cli() -> None:
    """DexTele: dual-arm dexterous teleoperation (retargeting + adaptive grasping)."""


@click.command("plugins")
@robot_path_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def plugins_cmd(robot_paths, as_json) -> None:
    """List every loaded plugin: kind, name and origin."""
    from dextele.plugins import get_registry

    rows = [info.as_json() for info in get_registry(robot_paths).all()]
    if as_json:
        echo_json(rows)
        return
    for row in rows:
        click.echo(f"{row['kind']:<16} {row['name']:<18} {row['origin']:<34} {row['target']}")


@click.group("robots")
def robots_group() -> None:
    """Registered robots: list, show, validate."""


@robots_group.command("list")
@robot_path_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def robots_list(robot_paths, as_json) -> None:
    """List registered robots with their DOF per part."""
    from dextele.errors import DescriptorError
    from dextele.plugins import DISABLE_ENV, get_registry
    from dextele.robot import load_descriptor

    registry = get_registry(robot_paths)
    rows = []
    for name in registry.names("robot"):
        info = registry.get("robot", name)
        try:
            summary = load_descriptor(info.value).summary()
        except DescriptorError as exc:
            raise DescriptorError(f"{exc}; to list the other robots, set {DISABLE_ENV}={name}") from None
        rows.append({"name": name, "origin": info.origin, "dof": summary["dof"],
                     "description": summary["description"]})
    if as_json:
        echo_json(rows)
        return
    for row in rows:
        dof = row["dof"]
        click.echo(f"{row['name']:<14} arms {dof['left_arm']}+{dof['right_arm']}  hands "
                   f"{dof['left_hand']}+{dof['right_hand']}  ({row['origin']})  {row['description']}")


@robots_group.command("show")
@click.argument("name")
@robot_path_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def robots_show(name, robot_paths, as_json) -> None:
    """Show one robot: DOF per part, joints with limits, frames."""
    from dextele.robot import load_robot

    summary = load_robot(name, robot_paths).summary()
    if as_json:
        echo_json(summary)
        return
    click.echo(f"{summary['name']}: {summary['description']}")
    click.echo(f"  urdf: {summary['urdf']}")
    click.echo("  dof: " + ", ".join(f"{k} {v}" for k, v in summary["dof"].items()))
    for part, joints in summary["joints"].items():
        if joints:
            click.echo(f"  {part}:")
            for j in joints:
                click.echo(f"    {j['name']:<36} [{j['lower']:+.3f}, {j['upper']:+.3f}]  "
                           f"v <= {j['max_velocity']:.3g}/s  a <= {j['max_acceleration']:.3g}/s^2")
    for side, frames in summary["frames"]["arms"].items():
        click.echo(f"  {side} arm frames: shoulder {frames['shoulder']}, elbow {frames['elbow']}, "
                   f"wrist {frames['wrist']}, hand rpy {frames['hand_rotation_rpy']}")
    if summary["frames"]["hands"]:
        for side, fingers in summary["frames"]["hands"].items():
            click.echo(f"  {side} hand fingers: " + "; ".join(
                f"{f} {v['base']}/{v['middle']}/{v['tip']}" for f, v in fingers.items()))
    if summary["mimic"]:
        click.echo(f"  mimic: {len(summary['mimic'])} coupled joints")
    if summary["checkpoints"]:
        click.echo("  checkpoints: " + ", ".join(f"{m} {p}" for m, p in summary["checkpoints"].items()))


@robots_group.command("validate")
@click.argument("path", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def robots_validate(path, as_json) -> None:
    """Validate a robot folder or robot.yaml against its URDF, that the URDF's meshes resolve and that every
    checkpoint it ships fits its kinematics (exit 0 'ok: NAME', exit 2 with the error)."""
    from dextele.errors import CheckpointError
    from dextele.retarget.checkpoint import load_checkpoint
    from dextele.robot import load_descriptor
    from dextele.robot.kinematics import kinematics_of
    from dextele.robot.urdf_file import check_meshes

    robot = load_descriptor(path)
    check_meshes(robot.urdf_path, robot.folder)
    kin = kinematics_of(robot)
    for method in robot.descriptor.checkpoints:
        try:
            load_checkpoint(robot.checkpoint_path(method), kin, method)
        except CheckpointError as exc:
            raise CheckpointError(f"{robot.yaml_path}: checkpoints.{method}: {exc}") from None
    if as_json:
        summary = robot.summary()
        echo_json({"name": robot.name, "valid": True, "folder": summary["folder"], "urdf": summary["urdf"],
                   "dof": summary["dof"], "mimic": len(summary["mimic"]),
                   "collision_capsules": summary["collision_capsules"], "checkpoints": sorted(summary["checkpoints"])})
        return
    click.echo(f"ok: {robot.name}")


@robots_group.command("hand-frame")
@click.argument("name")
@robot_path_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def robots_hand_frame(name, robot_paths, as_json) -> None:
    """Compute each arm's hand_rotation_rpy from the finger frames, and compare with the descriptor's.

    The human hand frame has x from the wrist to the middle knuckle and y from the pinky knuckle to the
    index knuckle; the robot's knuckles are its fingers' base links. Paste the printed values into
    robot.yaml when the current ones disagree.
    """
    from dextele.errors import DescriptorError
    from dextele.geometry import matrix_to_rpy, rotation_angle
    from dextele.robot import load_robot
    from dextele.robot.kinematics import estimate_hand_rotation, kinematics_of

    robot = load_robot(name, robot_paths)
    kin = kinematics_of(robot)
    rows, errors = {}, {}
    for side in ("left", "right"):
        try:
            R = estimate_hand_rotation(kin, side)
        except DescriptorError as exc:  # this hand has too few fingers: the other one may still be estimated
            errors[side] = str(exc)
            continue
        current = robot.descriptor.arms[side].R_wrist_hand
        rows[side] = {"hand_rotation_rpy": [round(v, 6) for v in matrix_to_rpy(R)],
                      "current": list(robot.descriptor.arms[side].hand_rotation_rpy),
                      "difference_rad": float(rotation_angle(current, R))}
    if not rows:  # neither hand: the one-line error of the first
        raise DescriptorError(errors["left"])
    if as_json:
        echo_json({"robot": robot.name, "arms": rows | {side: {"error": e} for side, e in errors.items()}})
        return
    for side in ("left", "right"):
        if side in errors:
            click.echo(f"arms.{side}.hand_rotation_rpy: not estimated: {errors[side]}; set it by hand "
                       f"(docs/adding-a-robot.md, step 3)")
            continue
        row = rows[side]
        click.echo(f"arms.{side}.hand_rotation_rpy: {row['hand_rotation_rpy']}  (robot.yaml has {row['current']}, "
                   f"{row['difference_rad']:.4f} rad away)")


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``dextele`` command."""
    # Degenerate human geometry (coincident points) gives NaN in the motion code, which marks the frame
    # missing by design; numpy's warning about it would only add lines to the one-line contract.
    warnings.filterwarnings("ignore", r"(invalid value|divide by zero) encountered", RuntimeWarning,
                            r"dextele\.motion\.")
    try:
        cli.main(args=argv, prog_name="dextele", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("Aborted.", err=True)
        sys.exit(1)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except InputError as exc:
        click.echo(f"Error: {exc}", err=True)
        sys.exit(2)
    except DexTeleError as exc:
        click.echo(f"Error: {exc}", err=True)
        sys.exit(1)
    sys.exit(0)


if __name__ == "__main__":
    main()

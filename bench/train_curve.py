"""Retargeting quality against training time for one robot (docs/retargeting.md, "Training time").

``python bench/train_curve.py --robot NAME|--robot-path DIR [--epochs 1,2,4,8,12] [--clips 2 --seconds 6]``

Trains SAG-GCN with the documented command (``dextele train ... --epochs E --steps-per-epoch 60 --hidden 48``),
extending the same run epoch by epoch with ``--resume``, and after each stage evaluates the checkpoint on
held-out synthetic clips (offline, motion limiter on). The first row is the untrained model (what a robot
without a checkpoint gets), the last the ``ik`` baseline on the same clips. Training time is the wall time of
the ``train`` calls on this machine (``--threads``, default 2, as documented).
"""

import argparse
import tempfile
import time
from pathlib import Path

from click.testing import CliRunner

from dextele.cli import cli
from dextele.retarget.runner import evaluate_methods, resolve_robot
from dextele.retarget.train import held_out_clips


def evaluate(robot, clips, method="sag-gcn", **kw):
    row = evaluate_methods(robot, clips, [method], **kw)[method]
    return row["mpjpe"], row["quat"], row["finger_mean"]


def main_():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot")
    ap.add_argument("--robot-path", action="append", default=[])
    ap.add_argument("--epochs", default="1,2,4,8,12")
    ap.add_argument("--clips", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    robot = resolve_robot(args.robot, tuple(args.robot_path))
    clips = [(f"heldout{i}", m) for i, m in enumerate(held_out_clips(args.clips, args.seconds))]
    where = ["--robot", args.robot] if args.robot else []
    for p in args.robot_path:
        where += ["--robot-path", p]
    rows = [("untrained", 0.0, *evaluate(robot, clips, checkpoint=False))]
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "curve.pt"
        spent = 0.0
        for epochs in (int(e) for e in args.epochs.split(",")):
            start = time.perf_counter()
            res = CliRunner().invoke(cli, ["train", *where, "-o", str(ckpt), "--epochs", str(epochs),
                                            "--steps-per-epoch", "60", "--hidden", "48", "--threads",
                                            str(args.threads), "--quiet", "--resume"])
            if res.exit_code != 0:
                raise SystemExit(res.output)
            spent += time.perf_counter() - start
            rows.append((f"{epochs} epochs", spent, *evaluate(robot, clips, checkpoint=str(ckpt))))
            print(f"  {rows[-1][0]}: {spent / 60:.2f} min", flush=True)
    rows.append(("ik", float("nan"), *evaluate(robot, clips, method="ik")))
    print(f"{robot.name}: {args.clips} held-out clips of {args.seconds:g} s, offline, limiter on")
    print(f"{'model':<12}{'train min':>10}{'MPJPE[m]':>10}{'Quat[rad]':>10}{'finger':>10}")
    for name, sec, mpjpe, quat, finger in rows:
        print(f"{name:<12}{sec / 60:>10.2f}{mpjpe:>10.4f}{quat:>10.4f}{finger:>10.4f}")


if __name__ == "__main__":
    main_()

"""What the browser viewer costs the live loop (docs/viewer.md, "The live loop").

``python bench/teleop_view.py [--pairs 3] [--realtime]``

Replays the bundled clip through ``teleop`` (YuMi, ``ik``, grasp policy ``mpc-rf``) with and without a
:class:`dextele.viewer.Viewer`, alternating the two in one process, and prints each run's frames/s and
latency, the median ratio (viewer / none), and the mean time of one ``Viewer.show_frame``.
"""

import argparse
import socket
import time

import numpy as np

from dextele.capture.teleop import run_teleop
from dextele.demo import SAMPLE_MOTION
from dextele.motion import load_motion
from dextele.motion.mapping import map_to_robot
from dextele.robot import load_robot
from dextele.robot.kinematics import kinematics_of
from dextele.viewer import Skeleton, Viewer


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--realtime", action="store_true", help="release frames at the clip's 30 fps")
    args = parser.parse_args()
    robot = load_robot("yumi")
    viewer = Viewer(robot, port=free_port())
    fps = {"none": [], "viewer": []}
    for _ in range(args.pairs):
        for mode in fps:
            report = run_teleop(motion_path=SAMPLE_MOTION, robot="yumi", method="ik", grasp_policy="mpc-rf",
                                realtime=args.realtime, viewer=viewer if mode == "viewer" else None)
            timings = report["timings"]
            fps[mode].append(timings["fps"])
            print(f"{mode:<7} {timings['fps']:6.1f} frames/s  latency p50 {timings['latency_ms']['p50']:6.1f} ms "
                  f"p95 {timings['latency_ms']['p95']:6.1f} ms")
            if viewer.timeline is not None:
                viewer.timeline.stop()  # the session replay run_teleop added
    print(f"median frames/s: none {np.median(fps['none']):.1f}, viewer {np.median(fps['viewer']):.1f} "
          f"(ratio {np.median(fps['viewer']) / np.median(fps['none']):.3f})")
    motion = load_motion(SAMPLE_MOTION)
    targets = map_to_robot(motion, kinematics_of(robot))
    skeletons = [Skeleton.from_targets(targets, t) for t in range(motion.T)]
    start = time.perf_counter()
    for t in range(motion.T):
        viewer.show_frame(robot.neutral, skeletons[t], {"figure": 1.0})
    print(f"Viewer.show_frame: {(time.perf_counter() - start) / motion.T * 1e3:.2f} ms per frame "
          f"({len(viewer.geometry.links)} links)")
    viewer.close()


if __name__ == "__main__":
    main()

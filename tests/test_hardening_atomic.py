"""Kill tests of every atomic writer (issue 13, item 7): ``kill -9`` mid-write never leaves a partial target,
and the next write to the same target removes the temporary file the killed writer left behind.

A child process writes a file through one writer and is killed at a chosen point: right after the temporary
file is created (the 0-byte leftover the issue saw), half-way through the data (``Path.write_bytes``, which
every writer but ``torch.save`` ends in, writes half and stops), right before the rename (a complete temporary
file), or, for ``torch.save``, whenever the temporary file is first seen to hold bytes. The writers: every caller
of :mod:`dextele.io` (``grep -rn atomic_ dextele``) writes through ``atomic_path``; each kind of payload is
driven here -- ``atomic_savez`` (motion files, trajectories, landmarks), ``atomic_write_text`` (metrics
tables, generated robot files), ``atomic_write_bytes`` (force models), ``atomic_path`` with an outside
writer (``torch.save`` of checkpoints; images and videos go the same way).
"""

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from dextele.io import STALE_TEMP_AGE_S, atomic_write_bytes, remove_stale_temps

BIG = 24 * 1024 * 1024  # [bytes] large enough that writing it takes a while

WRITE = {  # kind -> code writing VERSION to TARGET (in the child and here)
    "savez": "from dextele.io import atomic_savez\n"
             "atomic_savez(TARGET, version=np.array(VERSION), a=np.random.default_rng(0).random(BIG // 64))",
    "text": "from dextele.io import atomic_write_text\natomic_write_text(TARGET, VERSION + 'x' * BIG)",
    "bytes": "from dextele.io import atomic_write_bytes\natomic_write_bytes(TARGET, VERSION.encode() + os.urandom(BIG))",
    "trajectory": "from dextele.trajectory import Trajectory\n"
                  "Trajectory('r', VERSION, 30.0, ['j1', 'j2'], np.zeros((BIG // 160, 2))).save(TARGET)",
    "motion": "from dextele.motion.format import load_motion, save_motion\n"
              "from importlib import resources\n"
              "save_motion(load_motion(resources.files('dextele') / 'data' / 'sample_motion.npz'), TARGET)",
    "forcemodel": "import dataclasses\nfrom dextele.grasp.forcemodel import load_force_models\n"
                  "from dextele.grasp.hand import grasp_hand\n"
                  "models = load_force_models(None, grasp_hand().spec(0.025))\n"
                  "dataclasses.replace(models, meta={'version': VERSION}).save(TARGET)",
    "checkpoint": "import torch\nfrom dextele.retarget.checkpoint import save_checkpoint\n"
                  "save_checkpoint(TARGET, {'version': VERSION, 'w': torch.rand(BIG // 4)})",
}
SUFFIX = {"savez": ".npz", "text": ".json", "bytes": ".bin", "trajectory": ".npz", "motion": ".npz",
          "forcemodel": ".pkl", "checkpoint": ".pt"}

CHILD = textwrap.dedent("""
    import os, sys, tempfile, time
    import numpy as np
    kind, TARGET, point, VERSION, BIG = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
    code = sys.stdin.read()
    for line in code.splitlines():  # imports first, so that the patches below touch only the write
        if line.startswith(("import ", "from ")):
            exec(line)

    def pause(*args, **kwargs):
        print("PAUSED", flush=True)
        time.sleep(120)

    if point == "after-mkstemp":
        real_mkstemp = tempfile.mkstemp
        def mkstemp(*args, **kwargs):
            real_mkstemp(*args, **kwargs)
            pause()
        tempfile.mkstemp = mkstemp
    elif point == "half-written":
        import pathlib
        def write_bytes(self, data):
            with open(self, "wb") as fh:
                fh.write(data[: len(data) // 2])
            pause()
        pathlib.Path.write_bytes = write_bytes
    elif point == "before-replace":
        os.replace = pause
    print("WRITING", flush=True)
    exec(code)
    print("DONE", flush=True)
""")


def write_here(kind: str, target: Path, version: str) -> None:
    exec(WRITE[kind], {"np": np, "os": os, "TARGET": str(target), "VERSION": version, "BIG": BIG // 8})


def temps(folder: Path, target: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name.startswith(f".{target.name}."))


def kill_child_at(kind: str, target: Path, point: str) -> None:
    """Start a child writing ``target``, kill -9 it at ``point``, wait until it is gone."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD, kind, str(target), point, "new", str(BIG)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    proc.stdin.write(WRITE[kind])
    proc.stdin.close()
    try:
        if point == "mid-write":
            assert proc.stdout.readline().strip() == "WRITING"
            deadline = time.monotonic() + 30
            while not any(p.stat().st_size > 0 for p in temps(target.parent, target) if p.exists()):
                assert proc.poll() is None and time.monotonic() < deadline, "the write ended before it was seen"
                time.sleep(0.0005)
        else:
            assert proc.stdout.readline().strip() == "WRITING"
            assert proc.stdout.readline().strip() == "PAUSED"
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


CASES = [(kind, point) for kind in WRITE if kind != "checkpoint"
         for point in ("after-mkstemp", "half-written", "before-replace")]
CASES += [("checkpoint", "after-mkstemp"), ("checkpoint", "mid-write")]


@pytest.mark.parametrize("kind, point", CASES)
def test_kill_9_keeps_the_old_file_and_the_next_write_cleans_up(tmp_path, kind, point):
    target = tmp_path / f"out{SUFFIX[kind]}"
    write_here(kind, target, "old")
    old = target.read_bytes()
    kill_child_at(kind, target, point)
    left = temps(tmp_path, target)
    if point == "mid-write" and not left:   # torch.save finished before it was seen: the new file, complete
        assert target.read_bytes() != old
    else:
        assert len(left) == 1 and ".tmp-" in left[0].name     # the killed writer's temporary file
        assert target.read_bytes() == old                      # never a partial target
    if point == "after-mkstemp":
        assert left[0].stat().st_size == 0                     # the leftover of issue 13
    if point == "half-written":
        assert left[0].stat().st_size > 0
    write_here(kind, target, "new2")
    assert temps(tmp_path, target) == []                       # the leftover is gone
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


def test_a_live_writers_temp_file_is_left_alone(tmp_path):
    target = tmp_path / "shared.bin"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, "bytes", str(target), "before-replace", "new", "1024"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    proc.stdin.write(WRITE["bytes"])
    proc.stdin.close()
    try:
        assert proc.stdout.readline().strip() == "WRITING" and proc.stdout.readline().strip() == "PAUSED"
        (theirs,) = temps(tmp_path, target)
        atomic_write_bytes(target, b"mine")                    # a concurrent write to the same target
        assert temps(tmp_path, target) == [theirs] and target.read_bytes() == b"mine"
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    atomic_write_bytes(target, b"again")
    assert temps(tmp_path, target) == [] and target.read_bytes() == b"again"


def test_old_and_legacy_temp_files_go_by_age(tmp_path):
    target = tmp_path / "t.npz"
    legacy_old, legacy_new = tmp_path / ".t.npz.abcd1234.npz", tmp_path / ".t.npz.zzzz9999.npz"
    reused_pid = tmp_path / f".t.npz.tmp-{os.getpid()}-abcd1234.npz"   # alive, but untouched for too long
    other_target = tmp_path / ".u.npz.tmp-999999999-abcd1234.npz"
    for p in (legacy_old, legacy_new, reused_pid, other_target):
        p.write_bytes(b"")
    stale = time.time() - STALE_TEMP_AGE_S - 60
    for p in (legacy_old, reused_pid):
        os.utime(p, (stale, stale))
    assert sorted(remove_stale_temps(target)) == sorted([legacy_old, reused_pid])
    assert legacy_new.exists() and other_target.exists()

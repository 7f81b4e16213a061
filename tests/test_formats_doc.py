"""docs/formats.md lists exactly the keys the code writes and reads."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "formats.md"


def table_keys(section: str) -> set[str]:
    """The backticked names in the first column of the first table under the ``## section`` heading."""
    text = DOC.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(section)}.*?$(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert match, f"docs/formats.md has no section {section!r}"
    keys, in_table = set(), False
    for line in match.group(1).splitlines():
        if line.startswith("|"):
            in_table = True
            first = line.split("|")[1]
            keys |= set(re.findall(r"`([^`]+)`", first))
        elif in_table:
            break
    return keys


def test_table_reader(tmp_path, monkeypatch):
    doc = tmp_path / "f.md"
    doc.write_text("## A (x)\n\n| key | m |\n|---|---|\n| `a`, `b` | `not` |\n\n| `c` | |\n## B\n| `d` | |\n")
    monkeypatch.setattr(__import__(__name__), "DOC", doc)
    assert table_keys("A") == {"a", "b"} and table_keys("B") == {"d"}


def test_motion_keys():
    from dextele.motion.format import KEYS

    assert table_keys("Human motion: DexTele motion v1") == set(KEYS)


def test_trajectory_keys(tmp_path):
    from dextele.trajectory import Trajectory

    path = tmp_path / "t.npz"
    Trajectory(robot="r", method="m", fps=30.0, joint_names=["a"], q=np.zeros((2, 1))).save(path)
    assert table_keys("Retargeted trajectory") == set(np.load(path).files)


def test_landmark_keys(tmp_path):
    from dextele.capture.landmarks import LandmarkSequence

    path = tmp_path / "l.npz"
    LandmarkSequence(30.0, (64, 48)).save(path)
    assert table_keys("Landmarks") == set(np.load(path).files)


def test_checkpoint_keys():
    torch = pytest.importorskip("torch")
    from dextele.robot import load_robot

    state = torch.load(load_robot("yumi").checkpoint_path("sag-gcn"), map_location="cpu", weights_only=True)
    assert table_keys("Retargeting checkpoint") == set(state)


def test_recorded_dataset_features():
    from dextele.record import layout
    from dextele_plugins.robots.inspire_hand import ACTUATORS

    expected = set(layout.frame_features(["j"], list(ACTUATORS))) | set(layout.INDEX_FEATURES) | {layout.SCENE_KEY}
    assert table_keys("Recorded demonstrations") == expected

"""Shared fixtures. Tests import the installed ``dextele`` (run from this folder, see the Makefile)."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# The refiner compiles its CasADi graph in the background (dextele/retarget/codegen.py): seconds of compiler
# per distinct graph, and the suite builds dozens. The tests run CasADi's virtual machine (same numbers);
# tests/test_codegen.py turns compilation on and checks the compiled path against it.
os.environ["DEXTELE_CODEGEN"] = "0"

FIXTURES = Path(__file__).resolve().parent / "fixtures"


@pytest.fixture
def native_cache(monkeypatch, tmp_path):
    """Native compilation on (``DEXTELE_CODEGEN=1``) into a fresh cache folder, returned; skips without a C
    compiler. tests/test_codegen.py and tests/test_aot.py look in its subfolders."""
    from dextele.retarget import codegen

    monkeypatch.setenv("DEXTELE_CODEGEN", "1")
    monkeypatch.setenv("DEXTELE_CACHE", str(tmp_path / "cache"))
    if codegen.find_compiler() is None:
        pytest.skip("no C compiler on this machine")
    return tmp_path / "cache"


@pytest.fixture(scope="session")
def clip_cost():
    """``clip_cost(rt, clip)`` -> ``total(q)``: the summed cost of a trajectory ``q`` [T, N] of ``clip`` in a
    SAG-GCN retargeter's refinement metric (each frame's loss terms and the prior towards its decoded
    pose)."""
    import numpy as np
    import torch

    from dextele.retarget.graphs import human_graphs
    from dextele.retarget.losses import make_targets

    def make(rt, clip):
        graphs = human_graphs(clip)
        with torch.no_grad():
            q_dec = rt.decoder(rt.encoder(graphs.arm, graphs.hand)).double().numpy()
        params = rt.refiner.pack(make_targets(clip, rt.kin))

        def total(q):
            return float(rt.refiner.state(q, q_dec, params, np.full(len(q), rt._prior))["cost"].sum())

        return total

    return make


@pytest.fixture(scope="session")
def twoarm_dir() -> Path:
    """Folder of the small two-arm, two-hand test robot."""
    return FIXTURES / "twoarm"


@pytest.fixture(scope="session")
def twoarm(twoarm_dir):
    """The validated two-arm test robot."""
    from dextele.robot import load_descriptor

    return load_descriptor(twoarm_dir)

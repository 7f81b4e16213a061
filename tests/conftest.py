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


@pytest.fixture(scope="session")
def twoarm_dir() -> Path:
    """Folder of the small two-arm, two-hand test robot."""
    return FIXTURES / "twoarm"


@pytest.fixture(scope="session")
def twoarm(twoarm_dir):
    """The validated two-arm test robot."""
    from dextele.robot import load_descriptor

    return load_descriptor(twoarm_dir)

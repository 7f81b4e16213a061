"""The refiner's compiled CasADi graph (dextele/retarget/codegen.py) gives the virtual machine's numbers, is
cached, and falls back to the virtual machine without a compiler."""

from __future__ import annotations

import subprocess
import warnings

import numpy as np
import pytest

from dextele.retarget import codegen
from dextele.robot.kinematics import kinematics_of


@pytest.fixture
def compiling(native_cache):
    return native_cache / "casadi"


def _refiner(twoarm):
    from dextele.retarget.losses import SAG_WEIGHTS, RetargetLoss
    from dextele.retarget.refine import GaussNewtonRefiner

    kin = kinematics_of(twoarm)
    return GaussNewtonRefiner(RetargetLoss(kin), kin, SAG_WEIGHTS)


def _inputs(twoarm, ref, B=3):
    from dextele.motion.synth import synthesize
    from dextele.retarget.losses import make_targets

    rng = np.random.default_rng(0)
    lim = twoarm.limits
    q = rng.uniform(lim[:, 0], lim[:, 1], size=(B, len(lim)))
    return q, ref.pack(make_targets(synthesize(1.0, seed=2).slice(0, B), kinematics_of(twoarm)))


def test_compiled_graph_equals_the_virtual_machine(twoarm, compiling):
    ref = _refiner(twoarm)
    assert ref.compiler.wait(300), ref.compiler.error
    assert list(compiling.glob("gauss_newton-*.so"))
    q, params = _inputs(twoarm, ref)
    compiled = ref._outputs(q, params)
    assert ref.has_collision and ref.compiler.others  # the capsule Jacobians: the same library
    caps = [ref._cap_jacobians(x) for x in q]
    ref.compiler.function = None  # back to the virtual machine
    interpreted = ref._outputs(q, params)
    for a, b in zip(compiled, interpreted):
        if a is not None:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    for a, x in zip(caps, q):
        np.testing.assert_allclose(a, ref._cap_jacobians(x), rtol=1e-12, atol=1e-12)


def test_second_refiner_loads_the_cached_library_without_compiling(twoarm, compiling, monkeypatch):
    assert _refiner(twoarm).compiler.wait(300)

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled again instead of loading the cached library")

    monkeypatch.setattr(subprocess, "Popen", no_compiler)
    assert _refiner(twoarm).compiler.wait(60)


def test_no_compiler_warns_and_keeps_the_virtual_machine(twoarm, compiling, monkeypatch):
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ref = _refiner(twoarm)
        assert not ref.compiler.wait(60)
    assert "no C compiler" in ref.compiler.error
    assert any("code generation off" in str(w.message) for w in caught)
    q, params = _inputs(twoarm, ref)
    assert np.isfinite(ref._outputs(q, params)[2]).all()


def test_codegen_off_by_environment(twoarm, monkeypatch):
    monkeypatch.setenv("DEXTELE_CODEGEN", "0")
    ref = _refiner(twoarm)
    assert not codegen.enabled() and ref.compiler._thread is None and not ref.compiler.wait(0)


def test_a_compile_outlives_the_process_that_started_it(twoarm, compiling):
    """A short command that exits while the compiler runs still leaves the library for the next one."""
    import subprocess as sp
    import sys
    import textwrap
    import time

    script = textwrap.dedent(f"""
        import os
        os.environ["DEXTELE_CODEGEN"] = "1"
        from dextele.retarget.losses import SAG_WEIGHTS, RetargetLoss
        from dextele.retarget.refine import GaussNewtonRefiner
        from dextele.robot import load_descriptor
        from dextele.robot.kinematics import kinematics_of
        kin = kinematics_of(load_descriptor({str(twoarm.folder)!r}))
        GaussNewtonRefiner(RetargetLoss(kin), kin, SAG_WEIGHTS)
        import time; time.sleep(0.5)  # the compiler has started; exit long before it is done
        os._exit(0)
        """)
    sp.run([sys.executable, "-c", script], check=True, timeout=120)
    deadline = time.time() + 120
    while not list(compiling.glob("gauss_newton-*.so")) and time.time() < deadline:
        time.sleep(0.5)
    assert list(compiling.glob("gauss_newton-*.so")), "the detached compile left no library"
    time.sleep(0.5)
    assert not list(compiling.glob("*.c")) and not list(compiling.glob("*.tmp")) and not list(compiling.glob("*.log"))
    assert _refiner(twoarm).compiler.wait(60)  # and the next process loads it


def test_a_failing_compiler_warns_and_keeps_the_virtual_machine(twoarm, compiling, monkeypatch):
    monkeypatch.setattr(codegen, "find_compiler", lambda: "/bin/false")
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        ref = _refiner(twoarm)
        assert not ref.compiler.wait(60)
    assert ref.compiler.error.startswith("false failed")
    assert not list(compiling.glob("*"))  # nothing half-written left in the cache


def test_a_compiler_refusing_march_native_still_compiles(twoarm, compiling, monkeypatch, tmp_path):
    """``-march=native`` is tried first; a compiler that refuses it (as some do on some processors) gets the
    portable flags, and the library gives the virtual machine's numbers."""
    real = codegen.find_compiler()
    seen = tmp_path / "flags"
    picky = tmp_path / "picky-cc"
    picky.write_text(f'#!/bin/sh\necho "$@" >> {seen}\nfor a in "$@"; do [ "$a" = -march=native ] && '
                     f'{{ echo "error: unknown target CPU" >&2; exit 1; }}; done\nexec {real} "$@"\n')
    picky.chmod(0o755)
    monkeypatch.setattr(codegen, "find_compiler", lambda: str(picky))
    ref = _refiner(twoarm)
    assert ref.compiler.wait(300), ref.compiler.error
    calls = seen.read_text().splitlines()
    assert len(calls) == 2 and calls[0].startswith("-march=native") and "-march=native" not in calls[1]
    assert "-O2" in calls[1] and "-ffp-contract=off" in calls[1]
    q, params = _inputs(twoarm, ref)
    compiled = ref._outputs(q, params)
    ref.compiler.function = None
    for a, b in zip(compiled, ref._outputs(q, params)):
        if a is not None:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)

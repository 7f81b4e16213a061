"""The streaming encoder–decoder compiled ahead of time (dextele/retarget/aot.py): it gives the trace's numbers,
is cached, and falls back to the trace when its package is broken or compilation is off."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dextele.retarget import aot


@pytest.fixture
def compiling(native_cache):
    if not hasattr(getattr(torch._C, "_aoti", None), "AOTIModelPackageLoader"):
        pytest.skip("this torch has no AOTInductor package loader")
    return native_cache / "aoti"


def _retargeter(twoarm):
    from dextele.retarget.latent import SAGGCNRetargeter

    return SAGGCNRetargeter(twoarm, checkpoint=False)


def _graphs():
    from dextele.motion.synth import synthesize
    from dextele.retarget.graphs import human_graphs

    return human_graphs(synthesize(1.0, seed=4).frame(7))


def test_compiled_network_decodes_as_the_trace_and_is_cached(twoarm, compiling):
    rt = _retargeter(twoarm)
    assert rt.ready(timeout=600), (rt.refiner.compiler.error, rt._traced[2].error)
    assert [p.name for p in compiling.iterdir() if p.suffix != ".pt2"] == []  # its spec, log and staging gone
    assert len(list(compiling.glob("net-*.pt2"))) == 1
    g = _graphs()
    compiled = rt._decode_frame(g)
    _, traced, network = rt._traced
    fn = network.runner((g.arm, g.hand))
    with torch.inference_mode():
        np.testing.assert_array_equal(compiled, fn(g.arm, g.hand)[0].double().numpy())  # the stream runs it
        want = traced(g.arm, g.hand)[0].double().numpy()
    np.testing.assert_allclose(compiled, want, atol=1e-5, rtol=1e-4)
    # a second retargeter with the same weights loads the package at its first frame, without compiling
    again = _retargeter(twoarm)
    again._decode_frame(g)
    network = again._traced[2]
    assert network._proc is None and network.runner((g.arm, g.hand)) is not None
    np.testing.assert_array_equal(again._decode_frame(g), compiled)


def test_broken_package_falls_back_to_the_trace_with_a_warning(twoarm, compiling):
    rt = _retargeter(twoarm)
    g = _graphs()
    from dextele.retarget.latent import _EncodeDecode, _trace

    module = _EncodeDecode(rt.encoder, rt.decoder).eval()
    traced = _trace(rt.encoder, rt.decoder, g.arm, g.hand)
    package = aot.cache_dir() / f"net-{aot._digest(module, (g.arm, g.hand))}.pt2"
    package.parent.mkdir(parents=True)
    package.write_bytes(b"not a package")
    with pytest.warns(RuntimeWarning, match="could not load net-.*pt2.*the TorchScript trace"):
        network = aot.CompiledNetwork(module, (g.arm, g.hand), traced)
    assert network.runner((g.arm, g.hand)) is None and network._proc is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        q = rt._decode_frame(g)
    with torch.inference_mode():
        np.testing.assert_array_equal(q, traced(g.arm, g.hand)[0].double().numpy())


def test_weights_change_the_package_name(twoarm):
    rt = _retargeter(twoarm)
    g = _graphs()
    from dextele.retarget.latent import _EncodeDecode

    module = _EncodeDecode(rt.encoder, rt.decoder).eval()
    before = aot._digest(module, (g.arm, g.hand))
    assert aot._digest(module, (g.arm, g.hand)) == before
    with torch.no_grad():
        next(rt.decoder.parameters()).add_(1e-3)
    assert aot._digest(module, (g.arm, g.hand)) != before
    assert aot._digest(module, (g.arm[:, :3], g.hand)) != aot._digest(module, (g.arm, g.hand))


def test_nothing_compiled_when_codegen_is_off(twoarm, monkeypatch, tmp_path):
    monkeypatch.setenv("DEXTELE_CODEGEN", "0")
    monkeypatch.setenv("DEXTELE_CACHE", str(tmp_path / "cache"))
    rt = _retargeter(twoarm)
    assert rt.ready(timeout=1) is False
    assert rt._traced[2] is None and not (tmp_path / "cache" / "aoti").exists()


def test_prune_keeps_the_most_recently_used_packages(tmp_path):
    import os

    for k in range(5):
        package = tmp_path / f"net-{k}.pt2"
        package.write_bytes(b"x")
        os.utime(package, (1000 + k, 1000 + k))
    (tmp_path / "net-9-123.tmp.pt2").write_bytes(b"x")  # being written by a compiler process
    os.utime(tmp_path / "net-9-123.tmp.pt2", (0, 0))
    aot._prune(tmp_path, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["net-3.pt2", "net-4.pt2", "net-9-123.tmp.pt2"]


def test_a_failed_compile_warns_and_keeps_the_trace(twoarm, compiling, monkeypatch):
    rt = _retargeter(twoarm)
    g = _graphs()
    from dextele.retarget.latent import _EncodeDecode, _trace

    monkeypatch.setattr(aot.sys, "executable", "/bin/false")  # a compiler process that fails at once
    module = _EncodeDecode(rt.encoder, rt.decoder).eval()
    traced = _trace(rt.encoder, rt.decoder, g.arm, g.hand)
    network = aot.CompiledNetwork(module, (g.arm, g.hand), traced)
    assert not network.wait(60)
    with pytest.warns(RuntimeWarning, match="compiler process exited with 1"):
        assert not network.check((g.arm, g.hand))
    assert network.runner((g.arm, g.hand)) is None
    assert list(aot.cache_dir().iterdir()) == []  # its spec and log removed, no package

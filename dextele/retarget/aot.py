"""Compiling the encoder–decoder ahead of time for streaming, cached on disk, without making the caller wait.

At batch 1 the encoder–decoder's time goes to dispatching its ~250 small tensor operations, not to
arithmetic: the TorchScript trace the stream runs (:meth:`~dextele.retarget.latent.LatentRetargeter._decode_frame`)
takes about 0.6 ms a frame on yumi. The same modules exported (``torch.export``) and compiled by
AOTInductor into one native library (fused loops, one call) take about 0.18 ms. Compiling takes 20–40 s,
so :class:`CompiledNetwork` runs it in a separate process (low priority, one thread: the stream keeps the
other cores) while the caller goes on with the trace, and swaps the library in when it is ready, after
checking it against the trace on the frame at hand. The library is cached by the hash of the weights, the
module's structure and source, the input shapes, torch's version and the host's processor
(:func:`~dextele.retarget.codegen.cache_root`, subfolder ``aoti``): a robot's bundled checkpoint compiles
once per machine, and the compiler process moves its package into the cache itself, so a command that
ends first still leaves it for the next. The cache keeps the :data:`MAX_PACKAGES` most recently used
packages.

Off with ``DEXTELE_CODEGEN=0``, as the CasADi code generation (:mod:`dextele.retarget.codegen`). A torch
without AOTInductor, no compiler, a failed compile or a library that disagrees with the trace: the trace
stays, with one warning naming the reason. The two differ by float32 rounding (fused loops sum in
another order): up to about 1e-6 rad in the decoded pose, which the refinement after it then minimises from.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import pickle
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import torch

from dextele.retarget import codegen

#: how often (in calls) :meth:`CompiledNetwork.runner` looks whether the compiler process has finished
POLL_EVERY = 16
#: packages kept in the cache (about 3 MB each); a new one removes the least recently used beyond this
MAX_PACKAGES = 32


def enabled() -> bool:
    """Whether compilation is on (:func:`dextele.retarget.codegen.enabled`: ``DEXTELE_CODEGEN``)."""
    return codegen.enabled()


def cache_dir() -> Path:
    """Where compiled encoder–decoder packages are kept."""
    return codegen.cache_root() / "aoti"


def _digest(module: torch.nn.Module, inputs: tuple) -> str:
    """The cache key of ``module`` run on inputs shaped like ``inputs``."""
    h = hashlib.sha256()
    sources = {type(m).__module__ for m in module.modules()}
    for name in sorted(sources):
        try:
            h.update(inspect.getsource(sys.modules[name]).encode())
        except (KeyError, OSError, TypeError):
            h.update(name.encode())
    h.update(repr(module).encode())
    for name, tensor in module.state_dict().items():
        h.update(f"{name}{tuple(tensor.shape)}{tensor.dtype}".encode())
        h.update(tensor.detach().contiguous().cpu().numpy().tobytes())
    h.update(repr([(tuple(x.shape), x.dtype) for x in inputs]).encode())
    h.update(torch.__version__.encode())
    h.update(codegen._host_processor().encode())
    return h.hexdigest()[:20]


def _load(package: Path):
    """The compiled package's loader (its ``run([inputs]) -> [outputs]``).

    Uses torch's C++ loader directly: the public ``torch._inductor.aoti_load_package`` imports all of
    Inductor first (about 1 s, which a live stream would wait for)."""
    return torch._C._aoti.AOTIModelPackageLoader(str(package), "model", False, 1, -1)


class CompiledNetwork:
    """The AOTInductor-compiled ``module`` for inputs shaped like ``inputs``: :meth:`runner` is it once
    ready (and checked), else None.

    Args:
        module: The module (in eval mode; its forward takes ``inputs`` and returns one tensor).
        inputs: Example inputs (their shapes and dtypes are compiled for).
        reference: ``reference(*inputs) -> tensor``: what the compiled module must agree with (the trace).
        start: Begin compiling when the package is not cached (when :func:`~codegen.enabled`).
    """

    def __init__(self, module: torch.nn.Module, inputs: tuple, reference, start: bool = True):
        self._reference, self._inputs = reference, inputs
        self._fn = None
        self._proc: subprocess.Popen | None = None
        self._calls = 0
        self.error: str | None = None
        self.package = cache_dir() / f"net-{_digest(module, inputs)}.pt2"
        if self.package.is_file():
            self._swap_in(inputs)
        elif start and codegen.enabled():
            self._start(module, inputs)

    def _start(self, module: torch.nn.Module, inputs: tuple) -> None:
        """Write the module and its inputs to a private file and start the compiler process on it."""
        spec = None
        try:
            self.package.parent.mkdir(parents=True, exist_ok=True)
            fd, spec = tempfile.mkstemp(prefix=self.package.stem + "-", suffix=".spec", dir=self.package.parent)
            with os.fdopen(fd, "wb") as f:
                torch.save({"module": module, "inputs": tuple(x.detach().clone() for x in inputs)}, f)
            self._spec, self._log = Path(spec), Path(spec).with_suffix(".log")
            with open(self._log, "wb") as err:
                self._proc = subprocess.Popen([sys.executable, "-m", "dextele.retarget.aot", spec, str(self.package),
                                               str(self._log)],
                                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                                              start_new_session=True)
        except (OSError, RuntimeError, TypeError, AttributeError, pickle.PicklingError) as exc:  # (or does not pickle)
            if spec is not None:
                Path(spec).unlink(missing_ok=True)
            self._fail(f"could not start the compiler process: {exc}")

    def _fail(self, reason: str) -> None:
        self.error = reason
        warnings.warn(f"encoder–decoder compilation off ({reason}); streaming decodes with the TorchScript trace",
                      RuntimeWarning, stacklevel=3)

    def _swap_in(self, inputs: tuple) -> None:
        """Load the cached package and take it if it agrees with the reference on ``inputs``."""
        try:
            fn = _load(self.package)
            with torch.inference_mode():
                got, want = fn.run(list(inputs))[0], self._reference(*inputs)
        except (AttributeError, RuntimeError, TypeError, IndexError) as exc:
            self._fail(f"could not load {self.package.name}: {exc}")
            return
        if got.shape != want.shape or not torch.allclose(got, want, atol=1e-5, rtol=1e-4):
            err = float((got - want).abs().max()) if got.shape == want.shape else float("nan")
            self._fail(f"{self.package.name} differs from the trace by {err:.2g}")
            return
        self._fn = lambda *xs: fn.run(list(xs))[0]
        try:
            os.utime(self.package)  # used now: the last a full cache removes
        except OSError:
            pass

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a running compile ended (at most ``timeout`` s); True when the package is ready. The
        package is loaded at the next :meth:`check` (every :data:`POLL_EVERY` calls of :meth:`runner`)."""
        if self._proc is not None:
            try:
                self._proc.wait(timeout)
            except subprocess.TimeoutExpired:
                return False
        return self.package.is_file() and self.error is None

    def runner(self, inputs: tuple):
        """``f(*inputs) -> tensor``, the compiled module, once ready; None until then (or when off). ``inputs``
        (this call's, shaped as compiled for) check a package that has just finished; whether it has is
        looked at every :data:`POLL_EVERY` calls."""
        if self._fn is None and self._proc is not None:
            self._calls += 1
            if self._calls % POLL_EVERY == 1:
                self.check(inputs)
        return self._fn

    def check(self, inputs: tuple | None = None) -> bool:
        """Look now whether the compile has finished; if so, load the package and check it on ``inputs``
        (default the example inputs it was made for). True when the compiled module is in use."""
        inputs = self._inputs if inputs is None else inputs
        if self._fn is None and self._proc is not None and self._proc.poll() is not None:
            proc, self._proc = self._proc, None
            message = self._log.read_text(errors="replace") if self._log.exists() else ""
            self._log.unlink(missing_ok=True)
            self._spec.unlink(missing_ok=True)  # (the process removes it, unless it died before it could)
            if self.package.is_file():
                self._swap_in(inputs)
            else:
                lines = [ln for ln in message.splitlines() if ln.strip()]
                self._fail(f"compiler process exited with {proc.returncode}: {lines[-1] if lines else 'no message'}")
        return self._fn is not None


def _prune(folder: Path, keep: int = MAX_PACKAGES) -> None:
    """Remove the least recently used packages of ``folder`` beyond the ``keep`` newest."""
    packages = []
    for p in folder.glob("net-*.pt2"):
        if p.name.endswith(".tmp.pt2"):  # another compiler process's package being written
            continue
        try:
            packages.append((p.stat().st_mtime, p))
        except OSError:  # (removed meanwhile by another process)
            pass
    for _, p in sorted(packages, reverse=True)[keep:]:
        p.unlink(missing_ok=True)


def _compile(spec: str, package: str, log: str) -> None:
    """The compiler process: export the module in ``spec`` and compile it into ``package`` (atomically);
    its ``log`` (its own stderr) removed once the package is in place, kept for the parent otherwise."""
    import torch._inductor

    torch.set_num_threads(1)
    try:
        os.nice(10)
    except (AttributeError, OSError):
        pass
    target = Path(package)
    staged = target.with_name(f"{target.stem}-{os.getpid()}.tmp.pt2")
    try:
        data = torch.load(spec, weights_only=False)  # written by the parent just now, in its own cache folder
        module, inputs = data["module"].eval(), data["inputs"]
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.export.export(module, inputs)
            torch._inductor.aoti_compile_and_package(program, package_path=str(staged),
                                                     inductor_configs={"cpp.threads": 1})
        os.replace(staged, target)
        Path(log).unlink(missing_ok=True)
        _prune(target.parent)
    finally:
        Path(spec).unlink(missing_ok=True)
        staged.unlink(missing_ok=True)


if __name__ == "__main__":
    _compile(sys.argv[1], sys.argv[2], sys.argv[3])

"""Compiling a CasADi function to native code, cached on disk, without ever making the caller wait.

CasADi evaluates an SX function with its virtual machine; the same function generated as C and compiled
with the system's C compiler runs about 4x faster (the Gauss–Newton refiner's normal equations, 3 frames at
once: 0.29 ms -> 0.07 ms on one core). It is built for the processor it runs on (``-O2 -march=native``,
15–20 % faster than a generic ``-O1`` build; ``-ffp-contract=off`` keeps the virtual machine's rounding: no
fused multiply-adds), and without ``-march=native`` where the compiler refuses it. Compiling takes
seconds, so :class:`BackgroundCompiler` does it in a thread (the compiler is a separate process, so Python
keeps running) while the caller goes on with the virtual machine, and swaps the compiled function in when
it is ready. The library is cached by the hash of its C source, CasADi's version, the flags and the host's
processor, so each robot compiles once per machine (a cache folder shared by different processors keeps
one library for each); the compiler runs in a session of its own and moves its library into the cache
itself, so a command that ends first still leaves it for the next.

Off with ``DEXTELE_CODEGEN=0``. No compiler (``$CC``, else ``cc``/``gcc``/``clang`` on the PATH) or a
failed compile: the virtual machine stays, with one warning naming the reason. The cache folder is
``$DEXTELE_CACHE`` or ``$XDG_CACHE_HOME/dextele`` (default ``~/.cache/dextele``), subfolder ``casadi``.
Both paths give the same numbers (the generated code performs the virtual machine's operations).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

ENV = "DEXTELE_CODEGEN"
COMPILE_FLAGS = ("-O2", "-ffp-contract=off", "-shared", "-fPIC")
NATIVE_FLAG = "-march=native"  # tried first; dropped when the compiler refuses it
COMPILE_TIMEOUT_S = 300


def enabled() -> bool:
    """Whether compilation is on (``DEXTELE_CODEGEN`` is not ``0``/``false``/``off``/``no``)."""
    return os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "off", "no")


def cache_root() -> Path:
    """DexTele's cache folder: ``$DEXTELE_CACHE``, else ``$XDG_CACHE_HOME/dextele`` (``~/.cache/dextele``)."""
    root = os.environ.get("DEXTELE_CACHE") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dextele"
    return Path(root)


def cache_dir() -> Path:
    """Where compiled libraries are kept."""
    return cache_root() / "casadi"


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC``, else the first of ``cc``, ``gcc``, ``clang`` on the PATH."""
    for name in ([os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]):
        path = shutil.which(name)
        if path:
            return path
    return None


def _host_processor() -> str:
    """The host's processor, as far as the OS names it (the cache key of a ``-march=native`` build): the
    machine type and, on Linux, the first core's model and instruction-set lines of ``/proc/cpuinfo``."""
    import platform

    keys = ("model name", "flags", "Features", "CPU implementer", "CPU architecture", "CPU part")
    seen: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as info:
            for ln in info:
                key, _, value = ln.partition(":")
                if key.strip() in keys:
                    seen.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return " ".join([platform.machine(), platform.processor(), *(f"{k}={v}" for k, v in sorted(seen.items()))])


def compile_function(f, compiler: str | None = None):
    """``f`` (a CasADi Function, or a list of them: one library) as a compiled external Function (a list
    of them), from the cache when it holds it.

    The compiler runs as a process of its own session that also moves the finished library into the cache:
    a short command that exits while it compiles (a ``retarget`` of a few seconds) still leaves the library
    for the next one, which then runs compiled from its first frame.

    Raises:
        RuntimeError: no compiler, or the compiler failed (its first error line).
    """
    import casadi as ca

    compiler = compiler or find_compiler()
    functions = list(f) if isinstance(f, (list, tuple)) else [f]
    name = functions[0].name()
    with tempfile.TemporaryDirectory(prefix="dextele-codegen-") as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for fn in functions:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        code = (Path(tmp) / f"{name}.c").read_bytes()
    key = "\n".join([ca.__version__, NATIVE_FLAG, *COMPILE_FLAGS, _host_processor()]).encode()
    digest = hashlib.sha256(code + key).hexdigest()[:20]
    library = cache_dir() / f"{name}-{digest}.so"
    if not library.is_file():
        if compiler is None:
            raise RuntimeError("no C compiler found (set CC, or install cc/gcc/clang)")
        library.parent.mkdir(parents=True, exist_ok=True)
        stem = f"{library.stem}-{os.getpid()}-{threading.get_ident()}"  # one per compiling thread
        source, staged, log = (library.with_name(stem + x) for x in (".c", ".so.tmp", ".log"))
        source.write_bytes(code)
        # compile, then rename into place (atomic: a concurrent process sees the whole library or none)
        script = ('cc="$1"; shift; { "$cc" "$NATIVE" "$@" 2>/dev/null || "$cc" "$@"; } '
                  '&& mv -f "$STAGED" "$LIBRARY" && rm -f "$LOG"; status=$?; rm -f "$SOURCE" "$STAGED"; exit $status')
        with open(log, "wb") as err:
            proc = subprocess.Popen(["sh", "-c", script, "sh", compiler, *COMPILE_FLAGS, str(source), "-o", str(staged)],
                                    stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
                                    env=os.environ | {"STAGED": str(staged), "LIBRARY": str(library), "NATIVE": NATIVE_FLAG,
                                                      "SOURCE": str(source), "LOG": str(log)})
        try:
            proc.wait(timeout=COMPILE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise RuntimeError(f"{Path(compiler).name} took over {COMPILE_TIMEOUT_S} s") from None
        message = log.read_text(errors="replace") if log.exists() else ""
        log.unlink(missing_ok=True)
        if not library.is_file():  # (a concurrent compile of the same source may have put it there first)
            first = next((ln for ln in message.splitlines() if "error" in ln), message.strip()[:200])
            raise RuntimeError(f"{Path(compiler).name} failed: {first}")
    compiled = [ca.external(fn.name(), str(library)) for fn in functions]
    return compiled if isinstance(f, (list, tuple)) else compiled[0]


class BackgroundCompiler:
    """Compiles a CasADi function in a thread; :attr:`function` is the compiled one once ready, else None.

    Args:
        f: The CasADi Function.
        start: Begin at once (when :func:`enabled`); otherwise call :meth:`start`.
        more: Further functions compiled into the same library (:attr:`others`: theirs, once ready).
    """

    def __init__(self, f, start: bool = True, more: tuple = ()):
        self._f, self._more = f, tuple(more)
        self.function = None
        self.others: list | None = None
        self.error: str | None = None
        self._thread: threading.Thread | None = None
        if start and enabled():
            self.start()

    def start(self) -> None:
        """Begin compiling (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"codegen-{self._f.name()}", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        try:
            first, *others = compile_function([self._f, *self._more])
            self.others, self.function = others, first  # (function last: it says all are ready)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            self.error = str(exc)
            warnings.warn(f"CasADi code generation off ({self.error}); using its virtual machine "
                          f"(about 4x slower)", RuntimeWarning, stacklevel=1)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the compile ended (or ``timeout`` s passed); True when the compiled function is ready."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self.function is not None

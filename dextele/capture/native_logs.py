"""Keep MediaPipe's native log lines off the terminal unless ``--verbose``.

MediaPipe's C++ graphs (and TensorFlow Lite inside them) write to file descriptor 2 directly, from their
own threads, as they load and first run a model: "INFO: Created TensorFlow Lite XNNPACK delegate...",
"WARNING: All log messages before absl::InitializeLog()...", and absl/glog lines such as
``W0000 00:00:... inference_feedback_manager.cc:114] Feedback manager requires...``. None of the usual
switches reaches them here (``GLOG_minloglevel``, ``TF_CPP_MIN_LOG_LEVEL``, Python's absl logging: checked
with mediapipe 0.10.21), so :func:`native_log_filter` puts a pipe on fd 2 for the duration of a capture and
forwards everything except those info and warning lines; native errors (``E``/``F`` lines), Python
tracebacks and progress bars still get through.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
from typing import Iterator

import click

NATIVE_NOISE = re.compile(
    rb"^(INFO: Created TensorFlow Lite|WARNING: All log messages before absl::InitializeLog"
    rb"|[IW]\d{4} \d\d:\d\d:\d+\.\d+\s+\d+ [^\s:]+:\d+\])")
"""Lines of MediaPipe / TensorFlow Lite / absl that :func:`native_log_filter` drops (info and warnings)."""

_verbose = False


def set_verbose(verbose: bool) -> None:
    """Let MediaPipe's native log lines through (True) or filter them (False, the default)."""
    global _verbose
    _verbose = bool(verbose)


def verbose_option(func):
    """``--verbose``: show MediaPipe's native log lines (model loading, TensorFlow Lite delegates)."""
    return click.option("--verbose", is_flag=True, expose_value=False, is_eager=True,
                        callback=lambda ctx, param, value: set_verbose(value),
                        help="Show MediaPipe's own log lines (hidden by default).")(func)


def _forward(read_fd: int, write_fd: int) -> None:
    """Copy ``read_fd`` to ``write_fd`` until EOF, dropping :data:`NATIVE_NOISE` lines. Text without a
    newline yet (a progress bar's ``\\r`` update) is forwarded at once unless it may start a noise line."""
    pending = b""
    while True:
        chunk = os.read(read_fd, 65536)
        if not chunk:
            break
        pending += chunk
        *lines, pending = pending.split(b"\n")
        out = b"".join(line + b"\n" for line in lines if not NATIVE_NOISE.match(line))
        if b"\r" in pending:  # a progress bar's redraw, not a log line: send it now
            out, pending = out + pending, b""
        if out:
            os.write(write_fd, out)
    if pending and not NATIVE_NOISE.match(pending):
        os.write(write_fd, pending)


@contextlib.contextmanager
def native_log_filter(enabled: bool | None = None) -> Iterator[None]:
    """Filter fd 2 (see the module docstring) inside the ``with`` block.

    Args:
        enabled: Filter (True) or not (False); None: unless ``--verbose`` (:func:`set_verbose`).
    """
    if enabled is None:
        enabled = not _verbose
    try:
        saved = os.dup(2) if enabled else None
    except OSError:  # no fd 2 at all: nothing to filter
        saved = None
    if saved is None:
        yield
        return
    read_fd, write_fd = os.pipe()
    sys.stderr.flush()
    os.dup2(write_fd, 2)
    os.close(write_fd)
    thread = threading.Thread(target=_forward, args=(read_fd, saved), name="native-log-filter", daemon=True)
    thread.start()
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)  # closes the pipe's last write end: the thread drains it and stops
        thread.join(timeout=5.0)
        os.close(read_fd)
        os.close(saved)

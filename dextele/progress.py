"""Progress of long per-frame work (offline retargeting, evaluation), shown on stderr.

A command opens a bar with :func:`progress_bar`; the code doing the work calls :func:`advance` as frames
are done, without knowing whether a bar is open (it is a no-op otherwise), so retargeting methods need no
progress parameter and wrappers around them (e.g. the motion limiter) pass nothing along. The bar is a
``tqdm`` bar on stderr, shown only when stderr is a terminal, so piped or ``--json`` output stays clean.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

from tqdm import tqdm

_bars: list[tqdm] = []
_silent = False


def silence() -> None:
    """No bars in this process from now on (worker processes: only the parent draws on the terminal)."""
    global _silent
    _silent = True


@contextlib.contextmanager
def progress_bar(total: int, desc: str) -> Iterator[tqdm]:
    """Open a bar of ``total`` frames for the duration of the ``with`` block (nested bars stack).

    Args:
        total: Frames the block will process.
        desc: Label, e.g. ``"retarget ik"``.
    """
    bar = tqdm(total=total, desc=desc, unit="frame", disable=True if _silent else None,  # None: on a terminal
               leave=False)
    _bars.append(bar)
    try:
        yield bar
    finally:
        _bars.remove(bar)
        bar.close()


def advance(frames: int = 1) -> None:
    """Count ``frames`` as done on the innermost open bar (nothing happens when none is open)."""
    if _bars:
        _bars[-1].update(frames)

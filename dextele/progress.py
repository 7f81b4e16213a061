"""Progress of long work (offline retargeting, evaluation, rendering, capture, grasp benchmarks), on stderr.

A command opens a bar with :func:`progress_bar`; the code doing the work calls :func:`advance` as frames
are done, without knowing whether a bar is open (it is a no-op otherwise), so retargeting methods need no
progress parameter and wrappers around them (e.g. the motion limiter) pass nothing along. The bar is a
``tqdm`` bar on stderr, shown only when stderr is a terminal, so piped or ``--json`` output stays clean;
``--quiet`` (:func:`quiet_option`, on every command that shows progress) turns the bars off on a terminal
too. Commands made of several steps (``dextele demo``) show them with :func:`stages`.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import click
from tqdm import tqdm

_bars: list[tqdm] = []   # bars that advance() counts on (the innermost)
_outer: list[tqdm] = []  # step bars of stages(), which advance() never counts on
_quiet = False


def set_quiet(quiet: bool) -> None:
    """Turn every bar off (True; ``--quiet``, and worker processes, where only the parent draws on the
    terminal) or back to "on a terminal only" (False)."""
    global _quiet
    _quiet = bool(quiet)


def quiet_option(func):
    """``--quiet``: no progress bars (they are on stderr, and only on a terminal, anyway)."""
    return click.option("--quiet", is_flag=True, expose_value=False, is_eager=True,
                        callback=lambda ctx, param, value: set_quiet(value),
                        help="No progress bars.")(func)


@contextlib.contextmanager
def progress_bar(total: int | None, desc: str, unit: str = "frame") -> Iterator[tqdm]:
    """Open a bar of ``total`` units for the duration of the ``with`` block (nested bars stack).

    Args:
        total: Units the block will process (None: unknown, e.g. a camera; the bar counts up).
        desc: Label, e.g. ``"retarget ik"``.
        unit: What is counted (``"frame"``, ``"trial"``, ``"step"``...).
    """
    bar = _new_bar(total, desc, unit)
    _bars.append(bar)
    try:
        yield bar
    finally:
        _bars.remove(bar)
        bar.close()


@contextlib.contextmanager
def printing() -> Iterator[None]:
    """Print (to stdout) inside this block without tearing the open bars: they are cleared first and
    redrawn after (tqdm's external write mode)."""
    with tqdm.external_write_mode():
        yield


def echo(message: str = "") -> None:
    """``click.echo(message)`` inside :func:`printing`."""
    with printing():
        click.echo(message)


def _new_bar(total: int | None, desc: str, unit: str) -> tqdm:
    # disable=None: only on a terminal; each open bar on its own line
    return tqdm(total=total, desc=desc, unit=unit, disable=True if _quiet else None, leave=False,
                position=len(_outer) + len(_bars))


def advance(frames: int = 1) -> None:
    """Count ``frames`` as done on the innermost open bar (nothing happens when none is open)."""
    if _bars:
        _bars[-1].update(frames)


@contextlib.contextmanager
def stages(names: list[str], desc: str) -> Iterator["Stages"]:
    """An outer bar over the named steps of a command; call ``.start(name)`` as each begins (the work
    inside may open its own bars, shown below this one)."""
    bar = _new_bar(len(names), desc, "step")
    _outer.append(bar)
    try:
        yield Stages(bar)
    finally:
        _outer.remove(bar)
        bar.close()


class Stages:
    """The handle of :func:`stages`."""

    def __init__(self, bar: tqdm):
        self._bar = bar
        self._started = False

    def start(self, name: str) -> None:
        """Mark the previous step done and show ``name`` as the current one."""
        if self._started:
            self._bar.update(1)
        self._started = True
        self._bar.set_postfix_str(name, refresh=True)

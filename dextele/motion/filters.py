"""Temporal filtering of noisy landmark streams: the One-Euro filter (Casiez, Roussel, Vogel, CHI 2012).

A first-order low-pass filter whose cutoff rises with the signal's speed: slow motion is smoothed hard
(jitter removed), fast motion passes with little lag. Per scalar component ``x`` at time ``t``:

    dt      = t - t_prev
    a(fc)   = 1 / (1 + 1 / (2 pi fc dt))
    dx      = (x - x_hat_prev) / dt
    dx_hat  = a(d_cutoff) dx + (1 - a(d_cutoff)) dx_hat_prev
    fc      = min_cutoff + beta |dx_hat|
    x_hat   = a(fc) x + (1 - a(fc)) x_hat_prev

The first sample passes unchanged. NaN marks a missing sample: it is passed through as NaN and that
component starts afresh when it reappears (no smoothing across a gap).
"""

from __future__ import annotations

import math

import numpy as np


def smoothing_factor(cutoff_hz: np.ndarray | float, dt_s: float) -> np.ndarray | float:
    """Exponential smoothing factor of a first-order low-pass filter.

    Args:
        cutoff_hz: Cutoff frequency [Hz] (> 0).
        dt_s: Sample period [s] (> 0).

    Returns:
        ``1 / (1 + tau / dt)`` with ``tau = 1 / (2 pi cutoff)``, in (0, 1).
    """
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff_hz, dtype=float))
    return 1.0 / (1.0 + tau / dt_s)


class OneEuroFilter:
    """One-Euro filter over an array of any shape; every component is filtered independently.

    Args:
        min_cutoff: Cutoff at rest [Hz]. Lower removes more jitter from a still signal.
        beta: Speed coefficient [Hz per unit/s] (e.g. per m/s for positions). Higher cuts lag in fast motion.
        d_cutoff: Cutoff of the derivative estimate [Hz].
    """

    def __init__(self, min_cutoff: float = 1.0, beta: float = 10.0, d_cutoff: float = 1.0):
        if min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise ValueError(f"One-Euro parameters: min_cutoff {min_cutoff} and d_cutoff {d_cutoff} must be > 0, "
                             f"beta {beta} >= 0")
        self.min_cutoff = float(min_cutoff)
        self.beta = float(beta)
        self.d_cutoff = float(d_cutoff)
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next sample passes unchanged."""
        self._x_hat: np.ndarray | None = None
        self._dx_hat: np.ndarray | None = None
        self._t_prev: float | None = None

    def __call__(self, x: np.ndarray, t_s: float) -> np.ndarray:
        """Filter one sample.

        Args:
            x: The sample, any shape (the same for every call until :meth:`reset`); NaN = missing.
            t_s: Its time stamp [s], strictly increasing.

        Returns:
            The filtered sample, same shape; NaN where ``x`` is NaN.

        Raises:
            ValueError: the shape changed or time did not increase.
        """
        x = np.asarray(x, dtype=float)
        if self._x_hat is None:
            self._x_hat = x.copy()
            self._dx_hat = np.zeros_like(x)
            self._t_prev = float(t_s)
            return x.copy()
        if x.shape != self._x_hat.shape:
            raise ValueError(f"One-Euro filter: sample shape {x.shape} differs from {self._x_hat.shape}")
        dt = float(t_s) - self._t_prev
        if not dt > 0:
            raise ValueError(f"One-Euro filter: time stamps must increase, got {t_s} after {self._t_prev}")
        self._t_prev = float(t_s)

        present = np.isfinite(x)
        fresh = present & ~np.isfinite(self._x_hat)  # reappearing after a gap: restart there
        dx = (x - self._x_hat) / dt
        a_d = smoothing_factor(self.d_cutoff, dt)
        dx_hat = a_d * dx + (1.0 - a_d) * self._dx_hat
        cutoff = self.min_cutoff + self.beta * np.abs(dx_hat)
        a = smoothing_factor(np.where(np.isfinite(cutoff), cutoff, self.min_cutoff), dt)
        x_hat = a * x + (1.0 - a) * self._x_hat

        x_hat = np.where(fresh, x, x_hat)
        dx_hat = np.where(fresh, 0.0, dx_hat)
        self._x_hat = np.where(present, x_hat, np.nan)
        self._dx_hat = np.where(present, dx_hat, 0.0)
        return self._x_hat.copy()

    def filter_sequence(self, xs: np.ndarray, fps: float) -> np.ndarray:
        """Filter a whole sequence sampled at a fixed rate (resets first).

        Args:
            xs: Samples ``[T, ...]``.
            fps: Sample rate [1/s].

        Returns:
            Filtered samples ``[T, ...]``.
        """
        self.reset()
        out = np.empty(np.shape(xs), dtype=float)
        for k, x in enumerate(xs):
            out[k] = self(x, k / fps)
        return out

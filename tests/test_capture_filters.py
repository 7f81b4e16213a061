"""The One-Euro filter: hand-computed steps, smoothing, lag, NaN gaps."""

import math

import numpy as np
import pytest

from dextele.motion.filters import OneEuroFilter, smoothing_factor


def test_smoothing_factor_matches_definition():
    # tau = 1 / (2 pi fc); alpha = 1 / (1 + tau / dt)
    fc, dt = 2.0, 0.1
    tau = 1 / (2 * math.pi * fc)
    assert smoothing_factor(fc, dt) == pytest.approx(1 / (1 + tau / dt))


def test_two_steps_by_hand():
    f = OneEuroFilter(min_cutoff=1.0, beta=0.5, d_cutoff=1.0)
    assert f(np.array([1.0]), 0.0)[0] == 1.0  # the first sample passes unchanged
    dt = 0.1
    a_d = 1 / (1 + 1 / (2 * math.pi * 1.0 * dt))
    dx = (2.0 - 1.0) / dt
    dx_hat = a_d * dx
    fc = 1.0 + 0.5 * abs(dx_hat)
    a = 1 / (1 + 1 / (2 * math.pi * fc * dt))
    expected = a * 2.0 + (1 - a) * 1.0
    assert f(np.array([2.0]), dt)[0] == pytest.approx(expected, rel=1e-12)


def test_constant_signal_is_unchanged_and_noise_is_reduced():
    rng = np.random.default_rng(0)
    fps = 30.0
    still = np.full((90, 21, 3), 0.25)
    out = OneEuroFilter().filter_sequence(still, fps)
    np.testing.assert_allclose(out, still)

    noisy = still + rng.normal(0, 0.005, still.shape)
    out = OneEuroFilter(min_cutoff=1.0, beta=0.0).filter_sequence(noisy, fps)
    # after the first second the jitter (std about the true value) drops by more than half
    assert np.std(out[30:] - 0.25) < 0.5 * np.std(noisy[30:] - 0.25)


def test_beta_reduces_lag_on_fast_motion():
    fps = 30.0
    t = np.arange(60) / fps
    ramp = (1.0 * t)[:, None]  # 1 m/s
    slow = OneEuroFilter(min_cutoff=0.5, beta=0.0).filter_sequence(ramp, fps)
    fast = OneEuroFilter(min_cutoff=0.5, beta=20.0).filter_sequence(ramp, fps)
    lag_slow = np.abs(ramp[-1] - slow[-1])[0]
    lag_fast = np.abs(ramp[-1] - fast[-1])[0]
    assert lag_fast < 0.3 * lag_slow
    assert lag_fast < 0.05  # [m]


def test_nan_passes_through_and_restarts_the_component():
    f = OneEuroFilter(min_cutoff=1.0, beta=0.0)
    f(np.array([0.0, 0.0]), 0.0)
    f(np.array([0.0, 0.0]), 0.1)
    out = f(np.array([np.nan, 1.0]), 0.2)
    assert np.isnan(out[0]) and 0.0 < out[1] < 1.0
    out = f(np.array([5.0, 1.0]), 0.3)
    assert out[0] == 5.0  # reappeared after a gap: restarts there, no smoothing across the gap


def test_bad_time_and_shape_are_refused():
    f = OneEuroFilter()
    f(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="increase"):
        f(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="shape"):
        f(np.zeros(4), 2.0)
    with pytest.raises(ValueError, match="min_cutoff"):
        OneEuroFilter(min_cutoff=0.0)

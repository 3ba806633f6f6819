"""The period search's spectrum against an independent oracle: scipy's Lomb–Scargle.

`trainer/periods.py` fits c + a cos ωt + b sin ωt to the residual over the
observed bins, weighted by their covered fractions (the generalised,
floating-mean periodogram of Zechmeister and Kürster); scipy.signal.lombscargle
computes the same thing its own way. Both are compared on gappy, weighted
samples like a robot's: a few hours watched a day, a daily rhythm, noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lombscargle

from whyte.trainer.periods import (
    amplitude_spectrum,
    candidate_periods,
    power_spectrum,
    strongest_period,
)

DAY_S = 86_400.0


def robot_sample(seed: int, watched_h: float):
    """Half-hour bins of two weeks watched `watched_h` hours a day from 08:00, their
    covered fractions and a residual with a daily rhythm, an offset and noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 14 * DAY_S, 1800.0) + 900.0
    hour = (t % DAY_S) / 3600.0
    t = t[(hour >= 8.0) & (hour < 8.0 + watched_h)]
    weight = rng.uniform(0.3, 1.0, t.size)
    phase = rng.uniform(0, 2 * np.pi)
    residual = 2.0 + 3.0 * np.cos(2 * np.pi * t / DAY_S + phase) + rng.normal(0, 1, t.size)
    return t, residual, weight


@pytest.mark.parametrize(("seed", "watched_h"), [(0, 9.0), (1, 4.0), (2, 24.0)])
def test_amplitudes_and_powers_are_scipys_floating_mean_lomb_scargle(seed, watched_h):
    t, residual, weight = robot_sample(seed, watched_h)
    periods = candidate_periods(2 * 3600.0, 14 * DAY_S, t[-1] - t[0])
    omega = 2 * np.pi / periods
    kwargs = {"weights": weight, "floating_mean": True}
    # normalize=True: the share of the weighted variance around the mean explained;
    # "amplitude": complex, |a + ib| the sinusoid's amplitude. The search's ridge
    # (1e-9 of the weights) moves values by ~1e-9: hence atol 1e-8.
    power = lombscargle(t, residual, omega, normalize=True, **kwargs)
    amplitude = np.abs(lombscargle(t, residual, omega, normalize="amplitude", **kwargs))
    np.testing.assert_allclose(
        amplitude_spectrum(t, residual, weight, periods), amplitude, rtol=1e-6, atol=1e-8
    )
    np.testing.assert_allclose(
        power_spectrum(t, residual, weight, periods), power, rtol=1e-6, atol=1e-8
    )


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_the_strongest_period_is_the_oracles_highest_amplitude(seed):
    t, residual, weight = robot_sample(seed, 9.0)
    periods = candidate_periods(2 * 3600.0, 14 * DAY_S, t[-1] - t[0])
    found, _ = strongest_period(t, residual, weight, periods)
    oracle = np.abs(
        lombscargle(
            t, residual, 2 * np.pi / periods, weights=weight, floating_mean=True,
            normalize="amplitude",
        )
    )  # fmt: skip
    assert found == pytest.approx(DAY_S)
    assert oracle[np.argmin(np.abs(periods - found))] >= 0.95 * oracle.max()  # a near-tie at most

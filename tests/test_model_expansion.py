"""The disc kernel: stencil moments, weight preservation, bad input."""

import numpy as np
import pytest

from whyte.query.disc import disc_covariance, disc_stencil
from whyte.store.expansion import expand


@pytest.mark.parametrize("points", [3, 4, 7, 8, 19, 20, 37])
def test_stencil_has_zero_mean_and_the_uniform_discs_second_moment(points):
    dx, dy = disc_stencil(0.5, points)
    assert dx.size == dy.size == points
    assert abs(dx.mean()) < 1e-12 and abs(dy.mean()) < 1e-12
    assert np.mean(dx * dx) == pytest.approx(disc_covariance(0.5), rel=1e-12)
    assert np.mean(dy * dy) == pytest.approx(disc_covariance(0.5), rel=1e-12)
    assert abs(np.mean(dx * dy)) < 1e-12
    assert np.all(np.hypot(dx, dy) <= 0.25 + 1e-12)  # inside the disc


def test_disc_covariance_is_r_squared_over_four_like_a_sampled_disc():
    rng = np.random.default_rng(0)
    r = 0.25 * np.sqrt(rng.random(400_000))
    phi = rng.uniform(0, 2 * np.pi, r.size)
    assert np.var(r * np.cos(phi)) == pytest.approx(disc_covariance(0.5), rel=0.01)
    assert disc_covariance(0.5) == 0.25**2 / 4


def test_expand_preserves_weight_and_keeps_copies_together():
    t, x, y = np.array([1.0, 2.0]), np.array([0.0, 3.0]), np.array([1.0, -1.0])
    te, xe, ye, we = expand(t, x, y, weights=[2.0, 5.0], diameter_m=0.5, points=7)
    assert te.size == 14 and we.sum() == pytest.approx(7.0)
    assert np.allclose(xe[:7].mean(), 0.0) and np.allclose(ye[7:].mean(), -1.0)
    assert np.all(te[:7] == 1.0) and np.allclose(we[:7], 2.0 / 7)


def test_zero_diameter_or_one_point_is_no_expansion():
    dx, dy = disc_stencil(0.0, 19)
    assert np.all(dx == 0) and np.all(dy == 0)
    assert disc_stencil(0.5, 1)[0].tolist() == [0.0]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"diameter_m": -1.0}, "diameter_m"),
        ({"diameter_m": float("nan")}, "diameter_m"),
        ({"diameter_m": 0.5, "points": 2}, "points"),
        ({"diameter_m": 0.5, "points": 0}, "points"),
    ],
)
def test_bad_stencil_arguments_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        disc_stencil(**kwargs)


def test_expand_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="same length"):
        expand([1.0, 2.0], [0.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="weights"):
        expand([1.0], [0.0], [0.0], weights=[1.0, 2.0])

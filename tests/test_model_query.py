"""The numpy evaluator: projection, point/grid/box consistency, units, and its imports."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import random_model

from whyte.query.model import WhyteModel, project_time

REPO = Path(__file__).resolve().parents[1]
PERIODS = [86_400.0, 604_800.0, 12 * 3600.0, 4.8 * 3600.0]


@settings(max_examples=200, deadline=None)
@given(t=st.floats(1.2e9, 2.2e9), k=st.integers(0, 3), cycles=st.integers(-50, 50))
def test_t_and_t_plus_a_period_project_to_the_same_hypertime_point(t, k, cycles):
    period = PERIODS[k]
    a = project_time(t, PERIODS)
    b = project_time(t + cycles * period, PERIODS)
    assert np.allclose(a[2 * k : 2 * k + 2], b[2 * k : 2 * k + 2], atol=1e-6)
    assert np.allclose(np.hypot(a[0::2], a[1::2]), 1.0)


def test_projection_is_cos_sin_of_the_phase():
    z = project_time(np.array([0.0, 21_600.0, 43_200.0]), [86_400.0])
    assert np.allclose(z, [[1, 0], [0, 1], [-1, 0]], atol=1e-12)


@pytest.fixture(scope="module")
def model():
    return random_model(np.random.default_rng(3), clusters=3, periods=2)


def test_density_is_the_sum_of_weighted_unnormalised_kernels(model):
    x, y, t = 0.3, -1.2, 1.7e9
    z = model.project(x, y, t)
    expect = sum(
        a * np.exp(-0.5 * (z - mu) @ np.linalg.inv(cov) @ (z - mu))
        for a, mu, cov in zip(model.alphas_, model.means_, model.covariances_, strict=True)
    )
    assert model.density(x, y, t) == pytest.approx(expect, rel=1e-12)
    assert model.rate(x, y, t) == pytest.approx(expect / (0.25 * 0.5), rel=1e-12)


def test_factorised_grid_equals_pointwise_density(model):
    xc, yc = np.linspace(-6, 6, 23), np.linspace(-4, 7, 19)
    tc = 1.7e9 + np.arange(24) * 3600.0
    grid = model.grid_density(xc, yc, tc)
    points = model.density(xc[None, :, None], yc[None, None, :], tc[:, None, None])
    assert grid.shape == (24, 23, 19)
    assert np.allclose(grid, points, rtol=1e-10, atol=1e-14)
    maps = model.map(np.linspace(-6, 6, 24), np.linspace(-4, 7, 20), tc)
    assert maps.shape == (24, 23, 19) and model.map([0, 1], [0, 1], tc[0]).shape == (1, 1)


def test_grid_counts_and_box_counts_integrate_the_density(model):
    xe, ye = np.linspace(-3, 3, 5), np.linspace(-2, 2, 4)
    te = 1.7e9 + np.array([0.0, 1800.0, 7200.0])
    counts = model.grid_counts(xe, ye, te)
    assert counts.shape == (2, 4, 3)
    # brute force: a fine midpoint rule over one box
    fx = np.linspace(xe[1], xe[2], 81)
    fy = np.linspace(ye[0], ye[1], 81)
    ft = np.linspace(te[1], te[2], 121)
    mid = lambda e: 0.5 * (e[1:] + e[:-1])  # noqa: E731
    dens = model.density(mid(fx)[:, None, None], mid(fy)[None, :, None], mid(ft)[None, None, :])
    brute = (
        dens.mean() * (xe[2] - xe[1]) * (ye[1] - ye[0]) * (te[2] - te[1]) / model.basic_volume_m2_s
    )
    assert counts[1, 1, 0] == pytest.approx(brute, rel=2e-3)
    boxes = model.box_counts(xe[1], xe[2], ye[0], ye[1], te[1], te[2])
    assert boxes == pytest.approx(brute, rel=2e-3)
    many = model.box_counts(xe[:-1, None], xe[1:, None], ye[None, :-1], ye[None, 1:], te[0], te[1])
    assert np.allclose(many, counts[0], rtol=2e-3)


def test_counts_are_additive_over_splits(model):
    whole = model.box_counts(-4, 4, -3, 3, 1.7e9, 1.7e9 + 3 * 3600)
    parts = model.grid_counts(
        np.linspace(-4, 4, 9), np.linspace(-3, 3, 7), 1.7e9 + np.arange(0, 3 * 3600 + 1, 900.0)
    ).sum()
    assert parts == pytest.approx(float(whole), rel=5e-3)


def test_model_arrays_are_read_only_and_shapes_are_checked(model):
    with pytest.raises(ValueError):
        model.means_[0, 0] = 1.0
    with pytest.raises(ValueError, match="columns"):
        WhyteModel([86_400.0], np.zeros((2, 2)), np.stack([np.eye(2)] * 2), [1, 1], 0.5, 1800)
    with pytest.raises(ValueError, match="positive definite"):
        WhyteModel([], np.zeros((1, 2)), -np.eye(2)[None], [1.0], 0.5, 1800)
    with pytest.raises(ValueError, match="finite"):
        model.density(np.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="increasing"):
        model.grid_counts([0, 0], [0, 1], [0, 1])

"""The spatial layer under the mixture (query/spatial.py, trainer/spatial.py)."""

import zlib

import msgpack
import numpy as np
import pytest
from model_helpers import DAY_S, MONDAY

from whyte.query.snapshot import SnapshotError, dumps, loads
from whyte.query.spatial import MAX_CELLS, SpatialLayer
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit

AREA = (0.0, 10.0, 0.0, 10.0)
WATCH_H = (8.0, 18.0)


def _cross_day(rng: np.random.Generator, day: int, n: int = 6000):
    """One watched day at a crossing: a wide crowd and two corridors 0.3 m wide (a '+'),
    all busiest at 13:00."""
    start = MONDAY + day * DAY_S + WATCH_H[0] * 3600.0
    hours = rng.triangular(0.0, 5.0, WATCH_H[1] - WATCH_H[0], n)
    kind = rng.integers(0, 3, n)
    along, across = rng.uniform(0.5, 9.5, n), rng.normal(5.0, 0.15, n)
    x = np.select([kind == 0, kind == 1], [along, across], rng.normal(5.0, 2.0, n))
    y = np.select([kind == 0, kind == 1], [across, along], rng.normal(5.0, 2.0, n))
    keep = (x > AREA[0]) & (x < AREA[1]) & (y > AREA[2]) & (y < AREA[3])
    return start + hours[keep] * 3600.0, x[keep], y[keep]


@pytest.fixture(scope="module")
def crossing():
    rng = np.random.default_rng(7)
    days = [_cross_day(rng, d) for d in range(5)]
    t, x, y = (np.concatenate([d[i] for d in days[:4]]) for i in range(3))
    watch = [
        (MONDAY + d * DAY_S + WATCH_H[0] * 3600.0, MONDAY + d * DAY_S + WATCH_H[1] * 3600.0)
        for d in range(4)
    ]
    return t, x, y, Domain.from_coverage(watch, AREA), days[4]


def _fit(crossing, **options):
    t, x, y, domain, _ = crossing
    base = dict(clusters=2, periods_s=(DAY_S,), disc_diameter_m=0.0, select=False)
    return fit(t, x, y, domain=domain, options=FitOptions(**{**base, **options}))


def _day_map(model, test):
    """Predicted and observed counts over the held-out day's watch in 0.5 m cells."""
    edges = np.linspace(0.0, 10.0, 21)
    t0 = MONDAY + 4 * DAY_S + WATCH_H[0] * 3600.0
    times = t0 + 3600.0 * np.arange(WATCH_H[1] - WATCH_H[0] + 1)
    predicted = model.grid_counts(edges, edges, times).sum(axis=0)
    observed = np.histogram2d(test[1], test[2], bins=[edges, edges])[0]
    return predicted, observed


def test_the_layer_recovers_a_planted_corridor_the_mixture_blurs(crossing):
    test = crossing[4]
    plain, layered = _fit(crossing), _fit(crossing, spatial_prior=3.0)
    assert plain.spatial is None and layered.spatial is not None
    errors = {}
    for name, model in (("plain", plain), ("layered", layered)):
        predicted, observed = _day_map(model, test)
        corridor = observed >= np.quantile(observed, 0.9)  # the corridors' cells
        errors[name] = float(np.sum((predicted - observed) ** 2))
        share = predicted[corridor].sum() / observed[corridor].sum()
        errors[name + " corridor share"] = float(share)
    # the mixture draws well under three quarters of the corridors' traffic there; the
    # layer nearly all, and the squared error over the map falls by more than half
    assert errors["plain corridor share"] < 0.75, errors
    assert 0.85 < errors["layered corridor share"] < 1.15, errors
    assert errors["layered"] < 0.5 * errors["plain"], errors


def test_the_selection_lays_the_layer_where_the_data_need_it(crossing):
    t, x, y, domain, _ = crossing
    options = FitOptions(
        clusters=2, periods_s=(DAY_S,), disc_diameter_m=0.0, select_stages=("spatial",)
    )
    model = fit(t, x, y, domain=domain, options=options)
    assert " s" in model.metadata["selection"]["chosen"], model.metadata["selection"]
    assert model.spatial is not None


def test_a_snapshot_keeps_the_layer_exactly_and_stays_small(crossing):
    model = _fit(crossing, spatial_prior=3.0)
    data = dumps(model, 3)
    assert len(data) <= 16 * 1024
    back = loads(data)
    assert np.array_equal(back.spatial.codes, model.spatial.codes)
    xe = np.linspace(0.0, 10.0, 11)
    te = MONDAY + 12 * 3600.0 + np.arange(3) * 1800.0
    assert np.array_equal(back.grid_counts(xe, xe, te), model.grid_counts(xe, xe, te))
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 11, 40), rng.uniform(-1, 11, 40)
    assert np.array_equal(back.density(x, y, te[0]), model.density(x, y, te[0]))
    plain = loads(dumps(_fit(crossing), 3))
    assert plain.spatial is None


def test_the_factor_is_one_outside_the_grid_and_the_codes_step_in_sixteenths():
    layer = SpatialLayer.from_factors(0.0, 0.0, 1.0, [[2.0, 0.5], [1.0, 1e-9]])
    assert layer.at([0.5, 0.5, 1.5, -0.1, 2.5], [0.5, 1.5, 0.5, 0.5, 0.5]).tolist() == [
        2.0,
        0.5,
        1.0,
        1.0,
        1.0,
    ]
    assert layer.codes.tolist() == [[16, -16], [0, -128]]  # clipped at 2**-8
    assert layer.on_grid([0.5, 5.0], [1.5]).tolist() == [[0.5], [1.0]]


def _with_layer_field(data: bytes, **changes) -> bytes:
    outer = msgpack.unpackb(data, raw=False)
    body = msgpack.unpackb(outer["body"], raw=False)
    body["sp"] = {**body["sp"], **changes}
    packed = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb(
        {"whyte": outer["whyte"], "body": packed, "crc32": zlib.crc32(packed)}, use_bin_type=True
    )


@pytest.mark.parametrize(
    "changes",
    [
        {"nx": 0},
        {"nx": True},
        {"nx": MAX_CELLS, "ny": 2},
        {"q": b"not zlib"},
        {"q": zlib.compress(bytes(10**6))},  # inflates far past nx * ny
        {"q": "text"},
        {"cell": 0.0},
        {"x0": float("nan")},
        {"y0": "0"},
    ],
)
def test_a_hostile_layer_field_is_refused_with_a_clear_error(crossing, changes):
    data = dumps(_fit(crossing, spatial_prior=3.0), 1)
    with pytest.raises(SnapshotError, match="spatial layer"):
        loads(_with_layer_field(data, **changes))

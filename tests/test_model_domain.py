"""The observed domain: span arithmetic, closed hours, bins, estimation from data."""

import numpy as np
import pytest

from whyte.trainer.domain import (
    Domain,
    closed_spans,
    in_spans,
    intersect_spans,
    merge_spans,
    parse_closed_hours,
    subtract_spans,
)

H = 3600.0
MONDAY = 1_700_438_400.0


def test_span_arithmetic():
    assert merge_spans([(3, 4), (0, 1), (0.5, 2), (2, 2)]).tolist() == [[0, 2], [3, 4]]
    assert subtract_spans([(0, 10)], [(2, 3), (5, 6)]).tolist() == [[0, 2], [3, 5], [6, 10]]
    assert intersect_spans([(0, 5), (7, 9)], [(4, 8)]).tolist() == [[4, 5], [7, 8]]
    assert in_spans([0, 1.99, 2, 3.5, 9], [(0, 2), (3, 4)]).tolist() == [
        True,
        True,
        False,
        True,
        False,
    ]


def test_closed_hours_cover_each_local_night_and_never_the_observed_time():
    observed = [(MONDAY + 9 * H, MONDAY + 18 * H), (MONDAY + 33 * H, MONDAY + 42 * H)]
    domain = Domain.from_coverage(observed, (0, 1, 0, 1), closed_hours="19:00-07:00")
    hours = (domain.closed - MONDAY) / H
    assert hours.tolist() == [[0, 7], [19, 31], [43, 48]]
    both = intersect_spans(domain.closed, domain.observed)
    assert both.size == 0


def test_closed_hours_follow_the_local_time_zone():
    spans = closed_spans("19:00-07:00", MONDAY, MONDAY + 1.0, tz="Europe/Berlin")
    # the local day starts at 23:00 UTC; 07:00 CET is 06:00 UTC
    assert ((spans - MONDAY) / H).tolist()[0] == [-1.0, 6.0]


@pytest.mark.parametrize("text", ["19-07", "25:00-07:00", "07:00-07:00", "x", ""])
def test_bad_closed_hours_are_rejected(text):
    with pytest.raises(ValueError, match="closed hours"):
        parse_closed_hours(text)


def test_time_bins_count_partial_bins_by_their_covered_fraction():
    domain = Domain.from_coverage([(MONDAY + 9 * H + 900, MONDAY + 11 * H)], (0, 1, 0, 1))
    centres, frac = domain.time_bins(1800.0)
    assert centres.size == 4
    assert frac.tolist() == [0.5, 1.0, 1.0, 1.0]
    assert frac.sum() * 1800 == pytest.approx(domain.summary()["obs_s"])


def test_from_data_unites_neighbourhoods_in_time_and_near_cells_in_space():
    t = MONDAY + np.array([0.0, 600.0, 1200.0, 5 * H])
    x = np.array([0.0, 0.1, 0.2, 5.0])
    y = np.zeros(4)
    domain = Domain.from_data(t, x, y, neighbourhood_s=900.0, neighbourhood_m=1.0)
    assert ((domain.observed - MONDAY) / 60).tolist() == [[-15, 35], [285, 315]]
    assert domain.in_space(0.0, 0.9) and domain.in_space(5.0, -0.9)
    assert not domain.in_space(2.6, 0.0)  # between the two groups, > 1 m from both


def test_bad_domains_are_rejected():
    with pytest.raises(ValueError, match="bounds"):
        Domain.from_coverage([(0, 1)], (1, 0, 0, 1))
    with pytest.raises(ValueError, match="no observed"):
        Domain.from_coverage([], (0, 1, 0, 1))
    with pytest.raises(ValueError, match="pairs"):
        Domain.from_coverage([(2, 1)], (0, 1, 0, 1))
    with pytest.raises(ValueError, match="no detections"):
        Domain.from_data([], [], [])
    with pytest.raises(ValueError, match="finite"):
        Domain.from_data([0.0, np.nan], [0, 1], [0, 1])

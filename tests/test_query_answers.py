"""Answers people can trust: coverage travels with the model, and every count has its spread."""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from query_helpers import handmade_model

from whyte.query import questions, snapshot
from whyte.query.cli import main
from whyte.query.coverage import WEEK_S, WeekCoverage
from whyte.query.model import WhyteModel
from whyte.query.peer import QueryPeer

V1_SNAPSHOT = Path(__file__).parent / "data" / "snapshot_v1.snap"  # written by format-1 code
TZ = "Europe/London"
ZONE = ZoneInfo(TZ)


def local(text: str) -> float:
    return datetime.fromisoformat(text).replace(tzinfo=ZONE).timestamp()


# A robot that arrived at 10:53 and left at 18:20 on Thursday 2017-05-25 (the Lincoln day).
WATCHED = [(local("2017-05-25T10:53"), local("2017-05-25T18:20"))]


def covered_model(closed: list[tuple[float, float]] | None = None) -> WhyteModel:
    model = handmade_model(utc_offset_h=1.0, tz=TZ)
    week = WeekCoverage.from_spans(WATCHED, TZ, closed or [])
    meta = {
        **model.metadata,
        "site": "lincoln",
        "area": "corridor",
        "training_span": list(WATCHED[0]),
        "week": week.to_plain(),
    }
    return snapshot.loads(snapshot.dumps(model, 3, **meta))


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# -- the format ------------------------------------------------------------------


def test_a_format_1_snapshot_still_loads_and_says_coverage_is_unknown():
    data = V1_SNAPSHOT.read_bytes()
    assert msgpack_format(data) == 1
    model = snapshot.loads(data)
    assert model.metadata["version"] == 7 and model.n_clusters == 2
    assert "week" not in model.metadata and "site" not in model.metadata
    answer = questions.expected_near(model, -4.5, 0.0, 1.4957e9, 1.4957e9 + 3600)
    assert answer.exposure is None and answer.unobserved is None
    ranking = questions.best_times(model, -4.5, 0.0, 1.4957e9, 1.4957e9 + 86400, 1800)
    assert not ranking.coverage_known and len(ranking.ranked()) == ranking.starts.size


def msgpack_format(data: bytes) -> int:
    import msgpack

    return msgpack.unpackb(data, raw=False)["whyte"]


def test_format_3_records_site_area_zone_span_and_the_week_bitmap():
    model = covered_model()
    data = snapshot.dumps(model, 4)
    assert msgpack_format(data) == snapshot.FORMAT_VERSION == 3
    back = snapshot.loads(data)
    assert (back.metadata["site"], back.metadata["area"], back.metadata["tz"]) == (
        "lincoln",
        "corridor",
        TZ,
    )
    assert back.metadata["training_span"] == list(WATCHED[0])
    week = WeekCoverage.from_plain(back.metadata["week"])
    assert week.n_bins == 672 and len(back.metadata["week"]["observed"]) == 84
    # 10:53-18:20 on a Thursday: 11:00..18:15 in 15 min bins (10:45 is 47 % watched)
    assert week.hours()["observed"] == pytest.approx(7.25)
    assert len(data) <= 1024


def test_bad_coverage_fields_are_refused_with_one_clear_error():
    model = covered_model()
    with pytest.raises(ValueError, match="time zone"):
        snapshot.dumps(model, 1, tz="Mars/Olympus")
    with pytest.raises(ValueError, match="training span"):
        snapshot.dumps(model, 1, training_span=[2.0, 1.0])
    week = dict(model.metadata["week"], observed=b"\x00" * 3)
    with pytest.raises(ValueError, match="84 bytes"):
        snapshot.dumps(model, 1, week=week)


# -- coverage in every answer ---------------------------------------------------------


def test_an_hour_before_the_robot_came_is_flagged_unobserved():
    model = covered_model()
    before = questions.expected_near(
        model, -4.5, 0.0, local("2017-06-01T08:00"), local("2017-06-01T09:00")
    )
    watched = questions.expected_near(
        model, -4.5, 0.0, local("2017-06-01T12:00"), local("2017-06-01T13:00")
    )
    half = questions.expected_near(
        model, -4.5, 0.0, local("2017-06-01T10:00"), local("2017-06-01T12:00")
    )
    assert before.unobserved and before.exposure.unobserved == pytest.approx(1.0)
    assert watched.unobserved is False and watched.exposure.observed == pytest.approx(1.0)
    assert half.exposure.unobserved == pytest.approx(0.5)  # 10:00-11:00 of 2 h
    friday = questions.expected_near(
        model, -4.5, 0.0, local("2017-06-02T12:00"), local("2017-06-02T13:00")
    )
    # a daily model predicts Friday noon as Thursday noon, which was watched
    assert friday.unobserved is False
    weekly = WhyteModel(
        [86_400.0, 7 * 86_400.0],
        [[-4.5, 0.0, 1.0, 0.0, 1.0, 0.0]],
        [np.eye(6)],
        [1.0],
        0.5,
        600.0,
        {"tz": TZ, "week": WeekCoverage.from_spans(WATCHED, TZ).to_plain()},
    )
    noon = (local("2017-06-02T12:00"), local("2017-06-02T13:00"))
    assert questions.expected_near(weekly, -4.5, 0.0, *noon).unobserved  # only a Thursday


def test_best_time_least_never_proposes_the_unwatched_morning(capsys, tmp_path):
    model = covered_model()
    ranking = questions.best_times(
        model,
        -4.5,
        0.0,
        local("2017-06-01T06:00"),
        local("2017-06-01T20:00"),
        1800,
        least=True,
    )
    starts = [s for s, _ in ranking.ranked()]
    # a week later, the watched bins are 11:00-18:15: starts 11:00 to 17:45
    assert sorted(starts) == list(
        np.arange(local("2017-06-01T11:00"), local("2017-06-01T17:46"), 900)
    )
    # without the coverage every start is ranked, the unwatched ones too
    blind = questions.best_times(
        handmade_model(1.0, TZ),
        -4.5,
        0.0,
        local("2017-06-01T06:00"),
        local("2017-06-01T20:00"),
        1800,
        least=True,
    )
    assert len(blind.ranked()) == blind.starts.size == 55
    path = tmp_path / "m.snap"
    path.write_bytes(snapshot.dumps(model, 3))
    code, out, err = run(
        capsys,
        "--snapshot",
        str(path),
        "best-time",
        "-4.5",
        "0",
        "--between",
        "2017-06-01T06:00",
        "2017-06-01T20:00",
        "--duration",
        "30m",
        "--least",
        "--json",
    )
    assert code == 0, err
    result = json.loads(out)
    assert result["candidates"] == 55 and result["unobserved_candidates"] == 55 - 28
    assert all(item["unobserved"] is False for item in result["best"])
    assert result["best"][0]["start"].startswith("2017-06-01T1")  # 11:00 or later, local


def test_closed_hours_are_known_and_may_be_proposed():
    closed = [(local("2017-05-25T19:00"), local("2017-05-26T07:00"))]
    model = covered_model(closed)
    ranking = questions.best_times(
        model, -4.5, 0.0, local("2017-06-01T19:00"), local("2017-06-01T23:00"), 1800, least=True
    )
    assert len(ranking.ranked()) == ranking.starts.size  # all in closed hours
    answer = ranking.count(ranking.best[0])
    assert answer.exposure.closed == pytest.approx(1.0) and not answer.unobserved


def test_the_map_says_when_its_time_was_never_observed():
    model = covered_model()
    night = questions.presence_map(model, local("2017-06-01T03:00"), 1.0)
    noon = questions.presence_map(model, local("2017-06-01T12:30"), 1.0)
    assert night.exposure.any_unobserved and not noon.exposure.any_unobserved


def test_query_peer_answers_carry_coverage_and_spread(tmp_path):
    path = tmp_path / "m.snap"
    path.write_bytes(snapshot.dumps(covered_model(), 3))
    peer = QueryPeer.from_file(path)
    answer = peer.expected_near(-4.5, 0.0, local("2017-06-01T08:00"), local("2017-06-01T09:00"))
    assert answer.unobserved and answer.low <= answer.expected <= answer.high
    assert peer.presence_map(local("2017-06-01T08:30")).exposure.any_unobserved


def test_offline_info_shows_the_models_site_area_and_zone(capsys, tmp_path):
    path = tmp_path / "m.snap"
    path.write_bytes(snapshot.dumps(covered_model(), 3))
    code, out, err = run(capsys, "--snapshot", str(path), "info", "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["key"] == "whyte/lincoln/models/corridor"
    assert (info["site"], info["area"], info["tz"]) == ("lincoln", "corridor", TZ)
    assert info["week_coverage_h"]["observed"] == pytest.approx(7.25)
    code, out, err = run(capsys, "--snapshot", str(path), "at", "-4.5", "0", "--from",
                         "2017-06-01T08:00", "--to", "2017-06-01T09:00")  # fmt: skip
    assert code == 0, err
    assert "Europe/London" in out and "never observed" in out
    assert "90% interval" in out and "(Poisson)" in out and "P(at least one)" in out


def test_from_now_to_now_is_refused(capsys):
    code, _, err = run(
        capsys, "--snapshot", str(V1_SNAPSHOT), "at", "0", "0", "--from", "now", "--to", "now"
    )
    assert code == 2 and "must be after" in err and "Traceback" not in err


# -- uncertainty -----------------------------------------------------------------------


@pytest.mark.parametrize("mean", [0.0, 0.02, 0.4, 1.0, 3.7, 12.0, 80.0, 2500.0])
def test_poisson_interval_holds_at_least_ninety_percent_with_equal_tails(mean):
    low, high = questions.poisson_interval(mean, 0.9)
    draws = np.random.default_rng(7).poisson(mean, 100_000)
    inside = np.mean((draws >= low) & (draws <= high))
    assert inside >= 0.895  # integer counts: at least the level (sampling error ~0.001)
    assert np.mean(draws < low) <= 0.053 and np.mean(draws > high) <= 0.053
    if mean >= 80:  # large means: no longer conservative
        assert inside < 0.92


def test_poisson_interval_refuses_nonsense():
    with pytest.raises(ValueError):
        questions.poisson_interval(-1.0)
    with pytest.raises(ValueError):
        questions.poisson_interval(1.0, level=1.0)


def test_map_quantities_count_and_p_any(capsys, tmp_path):
    model = covered_model()
    grid = questions.presence_map(model, local("2017-06-01T12:30"), 0.5)
    count = grid.quantity("count")
    assert np.allclose(count, grid.rate * 0.25)
    assert np.allclose(grid.quantity("p-any"), 1 - np.exp(-count))
    path = tmp_path / "m.snap"
    path.write_bytes(snapshot.dumps(model, 3))
    code, out, err = run(capsys, "--snapshot", str(path), "map", "--at", "2017-06-01T12:30",
                         "--quantity", "p-any", "--cell", "1", "--json")  # fmt: skip
    assert code == 0, err
    result = json.loads(out)
    assert result["quantity"] == "p-any" and 0 < result["max"] <= 1
    code, out, err = run(capsys, "--snapshot", str(path), "map", "--at", "2017-06-01T12:30",
                         "--quantity", "count", "--cell", "1")  # fmt: skip
    assert code == 0 and "expected detections per cell in one hour" in out.splitlines()[-1]


def test_week_time_is_local_and_wraps():
    week = WeekCoverage.from_spans(WATCHED, TZ)
    seen, _, never = week.fractions(WATCHED[0][0] + 7 * 60, WATCHED[0][0] + 67 * 60)
    assert seen == pytest.approx(1.0) and never == pytest.approx(0.0)
    # the same hour four weeks later (still summer time), and one week spans all of it
    later = WATCHED[0][0] + 4 * WEEK_S
    assert week.exposure(later + 7 * 60, later + 67 * 60).observed == pytest.approx(1.0)
    whole = week.exposure(0.0, WEEK_S)
    assert whole.observed == pytest.approx(7.25 / 168)


def test_the_vectorised_intervals_are_the_scalar_ones():
    means = np.concatenate(
        [[0.0, 1e-4, 0.02, 0.3, 1.0, 2.5, 7.0, 30.0, 150.0, 900.0],
         np.random.default_rng(1).exponential(5.0, 200)]
    )  # fmt: skip
    low, high = questions.poisson_intervals(means.reshape(15, 14), 0.9)
    expected = np.array([questions.poisson_interval(m, 0.9) for m in means])
    assert low.shape == (15, 14)
    assert np.array_equal(low.ravel(), expected[:, 0])
    assert np.array_equal(high.ravel(), expected[:, 1])


@pytest.mark.parametrize(
    "field, value",
    [
        ("week", {"tz": TZ, "bin_s": 900.0, "observed": b"\x00", "closed": b"\x00"}),
        ("week", {"tz": "Nowhere/X", "bin_s": 900.0, "observed": b"\0" * 84, "closed": b"\0" * 84}),
        ("week", {"tz": TZ, "bin_s": 0.0, "observed": b"", "closed": b""}),
        ("week", [1, 2]),
        ("tz", "../../etc/passwd"),
        ("site", 7),
        ("span", [5.0, 1.0]),
    ],
)
def test_a_snapshot_with_bad_coverage_fields_is_refused(field, value):
    import zlib

    import msgpack

    outer = msgpack.unpackb(snapshot.dumps(covered_model(), 3), raw=False)
    body = msgpack.unpackb(outer["body"], raw=False)
    body[field] = value
    outer["body"] = msgpack.packb(body, use_bin_type=True)
    outer["crc32"] = zlib.crc32(outer["body"])
    with pytest.raises(snapshot.SnapshotError, match="malformed"):
        snapshot.loads(msgpack.packb(outer, use_bin_type=True))

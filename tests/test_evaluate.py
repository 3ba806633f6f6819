"""The text reader, the evaluation core and `whyte-trainer evaluate`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from query_helpers import handmade_model

import whyte.trainer.evaluation.scoring as ev
from whyte.formats.files import TextData, TextDataError, parse_lines, read_text
from whyte.ingest.sim import Simulator
from whyte.query.snapshot import load
from whyte.trainer.baselines import Hist
from whyte.trainer.cli import main
from whyte.trainer.evaluate import EvalOptions, EvaluationError, evaluate, format_report, sample_of
from whyte.trainer.evaluation.baseline_params import folds_of
from whyte.trainer.evaluation.output import write_outputs
from whyte.trainer.evaluation.protocols import rotations
from whyte.trainer.evaluation.samples import expanded
from whyte.trainer.select import Score, fold_days, winner

DAY = 86_400.0
MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC
LINCOLN = Path(__file__).resolve().parents[2] / "shared/data/lincoln"
FAST = EvalOptions(cells_m=(0.5, 1.0), bins_min=(30.0, 60.0))


# -- text files ---------------------------------------------------------------------
def test_reads_the_first_three_columns_and_ignores_the_rest():
    data = parse_lines(
        [
            "1495706022.77 2.5404 -0.8932 7.9005 1.1034 WP4\n",
            "\n",
            "# comment\n",
            "1495706023.31 -0.3481 5.1655 11.5 -4.5 WP11\n",
        ]
    )
    np.testing.assert_allclose(data.t, [1495706022.77, 1495706023.31])
    np.testing.assert_allclose(data.x, [2.5404, -0.3481])
    np.testing.assert_allclose(data.w, [1.0, 1.0])
    assert data.span is None and data.bounds is None


def test_a_range_header_is_the_domain_and_weights_are_the_fourth_column():
    data = parse_lines(
        ["100 200\n", "-1 1\n", "0 5\n", "150 0.5 1.0 3\n", "160 0 2 1\n"], weighted=True
    )
    assert data.span == (100.0, 200.0)
    assert data.bounds == (-1.0, 1.0, 0.0, 5.0)
    np.testing.assert_allclose(data.w, [3.0, 1.0])


@pytest.mark.parametrize(
    ("lines", "weighted", "message"),
    [
        (["1 2 3\n", "4 five 6\n"], False, r"x\.txt:2: not a number: 'five'"),
        (["1 2 3\n", "4 nan 6\n"], False, r"x\.txt:2: value must be finite"),
        (["1 2 inf\n"], False, r"x\.txt:1: value must be finite"),
        (["1 2\n", "3 4\n"], False, r"range header has 2 of its 3 lines"),
        (["1 2 3\n", "4 5\n"], False, r"x\.txt:2: expected at least 3 columns"),
        (["1 2 3\n"], True, r"x\.txt:1: expected at least 4 columns \(t x y weight\)"),
        (["1 2 3 -1\n"], True, r"x\.txt:1: weight must be >= 0"),
        (["5 1\n", "0 1\n", "0 1\n"], False, r"x\.txt:1: range header 't0 t1' needs min < max"),
        (
            ["0 10\n", "0 1\n", "0 1\n", "5 0.5 2\n"],
            False,
            r"x\.txt:4: .* outside the range header",
        ),
    ],
)
def test_malformed_lines_name_the_file_and_line(lines, weighted, message):
    with pytest.raises(TextDataError, match=message):
        parse_lines(lines, "x.txt", weighted)


def test_missing_files_are_a_clear_error(tmp_path):
    with pytest.raises(TextDataError, match="no such file"):
        read_text(tmp_path / "absent.txt")


# -- samples and domains ------------------------------------------------------------
def _text(t, x, y, name="f", span=None, bounds=None) -> TextData:
    t = np.asarray(t, float)
    return TextData(
        t, np.asarray(x, float), np.asarray(y, float), np.ones(t.size), span, bounds, name
    )


def test_without_header_the_domain_is_whole_days_and_each_days_watch():
    t = MONDAY + np.array([9.5, 12.0, 17.0]) * 3600
    sample = sample_of([_text(t, [0, 1, 2], [0, 1, 2])], EvalOptions(disc_m=0.5), "train")
    np.testing.assert_allclose(sample.spans, [[MONDAY, MONDAY + DAY]])
    np.testing.assert_allclose(sample.watched, [[t[0], t[-1]]])
    np.testing.assert_allclose(sample.domain.observed, [[t[0], t[-1]]])
    assert sample.domain.bounds == (-0.25, 2.25, -0.25, 2.25)  # extent + disc radius


def test_closed_hours_count_as_observed_over_the_whole_days():
    t = MONDAY + np.array([9.5, 17.0]) * 3600
    options = EvalOptions(closed="19:00-07:00")
    sample = sample_of([_text(t, [0, 1], [0, 1])], options, "train")
    closed = sample.domain.closed
    np.testing.assert_allclose(
        closed, [[MONDAY, MONDAY + 7 * 3600], [MONDAY + 19 * 3600, MONDAY + DAY]]
    )


def test_a_header_span_is_observed_whole():
    data = _text([150.0], [0.5], [0.5], span=(100.0, 1000.0), bounds=(0.0, 1.0, 0.0, 1.0))
    sample = sample_of([data], EvalOptions(), "test")
    np.testing.assert_allclose(sample.domain.observed, [[100.0, 1000.0]])
    np.testing.assert_allclose(sample.spans, [[100.0, 1000.0]])


# -- the evaluation core --------------------------------------------------------------
def _sim_days(first_day: int, days: int, seed: int):
    sim = Simulator(seed=seed, detections_per_day=2500)
    return sim.sample(MONDAY + first_day * DAY, days, watch=(9.0, 18.0))


def _sample(d, options=FAST, name="s"):
    return sample_of([_text(d.t, d.x, d.y, name)], options, name)


class _StandIn:
    """A whyte stand-in for tests of the evaluation itself: a 0.5 m Hist."""

    def __init__(self, model):
        self.model = model

    def grid_counts(self, x_edges, y_edges, t_edges):
        return self.model.grid_counts(x_edges, y_edges, t_edges)


def _stand_in_fit(train, options, say):
    points = expanded(train, options.disc_m)
    hist = Hist(12, cell_m=0.5, bin_s=1800.0).fit(
        points.t, points.x, points.y, points.w, train.domain
    )
    return _StandIn(hist), {"clusters": 0, "periods_h": [24.0], "bytes": 123}


@pytest.fixture(scope="module")
def result():
    train = _sample(_sim_days(0, 2, seed=1), name="train")
    test = _sample(_sim_days(2, 1, seed=2), name="test")
    return evaluate(train, test, FAST, whyte_fit=_stand_in_fit)


def test_the_result_has_the_documented_shape(result):
    assert set(result) == {"methods", "grids", "trained_cycle_h"}
    assert set(result["methods"]) == {"whyte", "mean", "hist", "fremen"}
    for method in result["methods"].values():
        assert isinstance(method["fit_s"], float) and method["fit_s"] >= 0
        assert set(method["model_bytes"]) == {"1", "0.5", "0.2", "0.1"}
        assert all(isinstance(v, int) and v > 0 for v in method["model_bytes"].values())
        assert isinstance(method["params"], dict)
    assert len(result["grids"]) == 2 * 2 * 3
    for grid in result["grids"]:
        assert grid["scoring"] in ("domain", "watched", "trained")
        assert set(grid["rmsd"]) == set(grid["ratio"]) == {"whyte", "mean", "hist", "fremen"}
        assert grid["ratio"]["mean"] == 0.0
        assert grid["ratio"]["hist"] == pytest.approx(
            1 - grid["rmsd"]["hist"] / grid["rmsd"]["mean"]
        )
    json.dumps(result)  # plain values only


def test_watched_scoring_keeps_only_the_bins_of_the_robots_watch(result):
    by = {(g["cell_m"], g["bin_min"], g["scoring"]): g for g in result["grids"]}
    domain, watched = by[(1.0, 60.0, "domain")], by[(1.0, 60.0, "watched")]
    assert watched["boxes"] == pytest.approx(domain["boxes"] * 9 / 24, rel=0.01)


def test_trained_scoring_equals_watched_when_the_test_watch_is_the_trainings(result):
    by = {(g["cell_m"], g["bin_min"], g["scoring"]): g for g in result["grids"]}
    assert by[(1.0, 60.0, "trained")]["boxes"] == by[(1.0, 60.0, "watched")]["boxes"]
    assert result["trained_cycle_h"] == 24.0  # two training days: times of day


def test_trained_scoring_drops_test_hours_the_training_never_watched():
    sim = Simulator(seed=1, detections_per_day=2500)
    train = _sample(sim.sample(MONDAY, 2, watch=(10.0, 16.0)), name="train")
    test = _sample(sim.sample(MONDAY + 2 * DAY, 1, watch=(8.0, 18.0)), name="test")
    options = EvalOptions(cells_m=(1.0,), bins_min=(60.0,))
    out = evaluate(train, test, options, whyte_fit=_stand_in_fit)
    by = {g["scoring"]: g for g in out["grids"]}
    # about 08:xx-17:xx watched (10 bins); 10:00-16:00 trained (6 bins)
    assert by["trained"]["boxes"] == pytest.approx(by["watched"]["boxes"] * 6 / 10, rel=0.12)
    assert by["trained"]["boxes"] < by["watched"]["boxes"]


def test_a_bag_and_a_text_file_of_the_same_data_are_binned_and_scored_alike(result):
    """A bag's span starts at its first message, a text file's at local midnight: the bins
    start at local midnight for both (issue 19: watched RMSD 146.368 against 146.126)."""
    from dataclasses import replace

    from whyte.ros.bags import Origin

    train = _sample(_sim_days(0, 2, seed=1), name="train")
    d = _sim_days(2, 1, seed=2)
    text = _text(d.t, d.x, d.y, "test.txt")
    span = (float(d.t.min()), float(d.t.max()))  # 09:0x, not a bin boundary
    bag = replace(
        text, coverage=np.array([span]), origins=(Origin("rec", "/people", "map", *span),)
    )
    options = EvalOptions(cells_m=(1.0,), bins_min=(60.0, 25.0))
    scores = {}
    for name, data in (("text", text), ("bag", bag)):
        out = evaluate(train, sample_of([data], options, name), options, whyte_fit=_stand_in_fit)
        grids = [g for g in out["grids"] if g["scoring"] != "domain"]  # the domains differ
        scores[name] = {(g["bin_min"], g["scoring"]): g["rmsd"] for g in grids}
    assert scores["bag"] == scores["text"]
    edges = ev.time_edges(span[0], span[1], 1500.0, "Europe/London")
    assert (edges[0] - MONDAY - 2 * DAY) % 1500.0 == 0 and edges[0] <= span[0] < edges[1]


def test_the_baselines_beat_mean_on_rhythmic_data(result):
    watched = [g for g in result["grids"] if g["scoring"] == "watched"]
    assert all(g["ratio"]["hist"] > 0.2 for g in watched)
    assert all(g["ratio"]["fremen"] > 0.0 for g in watched)


def test_parameters_are_chosen_on_training_data_only():
    train = _sample(_sim_days(0, 2, seed=1), name="train")
    runs = [
        evaluate(
            train,
            _sample(_sim_days(first, 1, seed=seed), name="test"),
            FAST,
            whyte_fit=_stand_in_fit,
        )
        for first, seed in ((2, 2), (3, 9))
    ]
    for method in ("hist", "fremen"):
        a, b = (r["methods"][method]["params"] for r in runs)
        assert a == b
        assert a["selection"] == "forward"
        assert a["validation"] == {
            "folds": 1,
            "test_days": ["2023-11-21"],
            "not_validated": ["1 fold"],
        }
    scores = [[g["rmsd"]["hist"] for g in r["grids"]] for r in runs]
    assert scores[0] != scores[1]  # the test sets did differ


def test_one_training_day_keeps_the_baselines_defaults_and_says_so():
    train = _sample(_sim_days(0, 1, seed=1), name="train")
    test = _sample(_sim_days(1, 1, seed=2), name="test")
    out = evaluate(train, test, FAST, whyte_fit=_stand_in_fit)
    for method, key, default in (("hist", "h", 24), ("fremen", "f", 2)):
        params = out["methods"][method]["params"]
        assert params["selection"] == "defaults"
        assert params["validation"]["folds"] == 0
        assert "nothing validated" in params["validation"]["note"]
        assert {c[key] for c in params["by_grid"]} == {default}
    assert "hist: h chosen by one observed day: nothing validated" in format_report(out)


def test_the_test_day_never_reaches_the_baselines_chooser(monkeypatch):
    train = _sample(_sim_days(0, 3, seed=1), name="train")
    test = _sample(_sim_days(3, 1, seed=2), name="test")
    seen = []

    def spy(per_fold, *args):
        seen.extend(per_fold)
        return chooser(per_fold, *args)

    chooser = ev.select_parameter
    monkeypatch.setattr(ev, "select_parameter", spy)
    out = evaluate(train, test, FAST, whyte_fit=_stand_in_fit)
    assert len(seen) == 2 * 4 * 2  # two folds, four grids, Hist and FreMEn
    held_days = set()
    for fit_part, held in seen:
        assert held.starts.max() + held.bin_s <= test.spans[0, 0]  # training days only
        assert fit_part.starts.max() < held.starts.min()  # each fold trained on the days before
        held_days |= {float(d) for d in np.floor(held.starts / DAY) * DAY}
    assert held_days == {MONDAY + DAY, MONDAY + 2 * DAY}  # the newest two, rolling origin
    validation = out["methods"]["hist"]["params"]["validation"]
    assert validation == {"folds": 2, "test_days": ["2023-11-22", "2023-11-21"]}


def test_the_baselines_are_validated_on_whytes_folds():
    from whyte.trainer.fit import FitOptions, fit

    train = _sample(_sim_days(0, 3, seed=1), name="train")
    options = FitOptions(periods_s=(DAY,), select_stages=("floor",), disc_diameter_m=0.5)
    model = fit(train.t, train.x, train.y, weights=train.w, domain=train.domain, options=options)
    whyte = model.metadata["selection"]
    baselines = folds_of(train)
    assert baselines.days == tuple(fold_days(train.t, train.w, train.domain))
    assert baselines.record()["folds"] == whyte["folds"] == 2
    assert baselines.record()["test_days"] == whyte["test_days"]


def test_the_baselines_parameters_follow_whytes_rule():
    # the smallest model stands unless a larger one wins by the structure selection's rule
    small = Score(1.0, 1.0)
    assert winner(1, [24], {1: small, 24: Score(0.5, 1.01)}) == 1  # higher deviance loses
    assert winner(1, [24], {1: small, 24: Score(0.998, 0.998)}) == 1  # a near-tie too
    assert winner(1, [12, 24], {1: small, 12: Score(0.9, 0.9), 24: Score(1.01, 0.8)}) == 24


def test_test_before_train_is_refused():
    train = _sample(_sim_days(2, 1, seed=1), name="train")
    test = _sample(_sim_days(0, 1, seed=2), name="test")
    with pytest.raises(EvaluationError, match="test data must come after the training data"):
        evaluate(train, test, FAST, whyte_fit=_stand_in_fit)


def test_the_report_shows_every_table(result):
    text = format_report(result)
    for needle in (
        "scoring 'domain'",
        "scoring 'watched'",
        "Model size (Table I",
        "Fit time:",
        "whyte: 0 clusters, periods 24 h",
        "hist: h chosen by",
    ):
        assert needle in text


# -- the command line --------------------------------------------------------------------
def _write(path: Path, d) -> Path:
    path.write_text(
        "".join(f"{t:.3f} {x:.4f} {y:.4f} WP1\n" for t, x, y in zip(d.t, d.x, d.y, strict=True))
    )
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    return (
        _write(root / "mon.txt", _sim_days(0, 1, seed=1)),
        _write(root / "tue.txt", _sim_days(1, 1, seed=3)),
        _write(root / "wed.txt", _sim_days(2, 1, seed=2)),
    )


def test_json_prints_exactly_one_object(files, monkeypatch, capsys):
    monkeypatch.setattr(ev, "_default_whyte_fit", _stand_in_fit)
    code = main(
        [
            "evaluate",
            "--train",
            str(files[0]),
            str(files[1]),
            "--test",
            str(files[2]),
            "--cells",
            "1",
            "--bins",
            "60",
            "--json",
        ]
    )
    out = capsys.readouterr()
    assert code == 0
    result = json.loads(out.out)
    assert [g["scoring"] for g in result["grids"]] == ["domain", "watched", "trained"]
    assert "evaluate:" in out.err  # progress goes to stderr


def test_the_human_report_is_the_default(files, monkeypatch, capsys):
    monkeypatch.setattr(ev, "_default_whyte_fit", _stand_in_fit)
    assert (
        main(
            [
                "evaluate",
                "--train",
                str(files[0]),
                "--test",
                str(files[2]),
                "--cells",
                "1",
                "--bins",
                "60",
            ]
        )
        == 0
    )
    assert "Model size (Table I" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--cells", "0.1,x"], "--cells: expected"),
        (["--cells", "0,1"], "--cells: expected positive"),
        (["--bins", "-5"], "--bins: expected positive"),
        (["--bins", "2000"], "longer than a day"),
        (["--closed", "25:00-07:00"], "--closed:"),
        (["--closed", "evening"], "--closed:"),
        (["--tz", "Mars/Olympus"], "--tz: unknown time zone"),
        (["--disc", "-1"], "--disc:"),
        (["--clusters", "0"], "--clusters"),
        (["--periods", "24x"], "--periods: bad duration"),
        (["--periods", ","], "--periods: expected periods"),
    ],
)
def test_bad_options_are_one_line_and_exit_2(files, extra, message, capsys):
    code = main(["evaluate", "--train", str(files[0]), "--test", str(files[2]), *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_bad_files_are_one_line_and_exit_2(files, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n4 5 oops\n")
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    nan = tmp_path / "nan.txt"
    nan.write_text("1 2 3\nnan 1 1\n")
    cases = [
        (["--train", str(tmp_path / "absent.txt"), "--test", str(files[2])], "no such file"),
        (["--train", str(bad), "--test", str(files[2])], "bad.txt:2: not a number: 'oops'"),
        (["--train", str(nan), "--test", str(files[2])], "nan.txt:2: value must be finite"),
        (["--train", str(empty), "--test", str(files[2])], "empty.txt: no detections"),
        (["--train", str(files[2]), "--test", str(files[0])], "must come after the training"),
    ]
    for args, message in cases:
        code = main(["evaluate", *args])
        err = capsys.readouterr().err
        assert code == 2, args
        assert message in err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_missing_arguments_exit_2(capsys):
    assert main(["evaluate", "--train", "a.txt"]) == 2
    assert "--test" in capsys.readouterr().err
    assert main([]) == 2


# -- the Lincoln sample ----------------------------------------------------------------
@pytest.mark.lincoln
def test_lincoln_whyte_beats_mean_and_the_json_has_the_documented_shape(capsys):
    if not LINCOLN.is_dir():
        pytest.skip(f"Lincoln sample data set not found at {LINCOLN}")
    code = main(
        [
            "evaluate",
            "--train",
            str(LINCOLN / "2017-05-25.txt"),
            "--test",
            str(LINCOLN / "2017-05-26.txt"),
            "--clip=-8,12,-3,17",  # the runs' common extent (the data's README)
            "--cells",
            "0.5,1",
            "--bins",
            "30,60",
            "--json",
        ]
    )
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["methods"]) == {"whyte", "mean", "hist", "fremen"}
    assert len(result["grids"]) == 12  # 2 cells x 2 bins x 3 scorings
    sizes = result["methods"]["whyte"]["model_bytes"]
    assert len(set(sizes.values())) == 1  # one continuous model for every resolution
    assert sizes["0.1"] < result["methods"]["mean"]["model_bytes"]["0.1"]
    for grid in result["grids"]:  # every scoring, every grid
        assert grid["ratio"]["whyte"] > 0, grid


def test_weighted_files_train_on_their_weights(tmp_path, monkeypatch, capsys):
    seen = {}

    def recording_fit(train, options, say):
        seen["weight"] = float(train.w.sum())
        return _stand_in_fit(train, options, say)

    monkeypatch.setattr(ev, "_default_whyte_fit", recording_fit)
    d = _sim_days(0, 1, seed=1)
    train = tmp_path / "train.txt"
    train.write_text(
        "".join(f"{t:.3f} {x:.4f} {y:.4f} 2.5\n" for t, x, y in zip(d.t, d.x, d.y, strict=True))
    )
    e = _sim_days(1, 1, seed=2)
    test = tmp_path / "test.txt"
    test.write_text(
        "".join(f"{t:.3f} {x:.4f} {y:.4f} 1\n" for t, x, y in zip(e.t, e.x, e.y, strict=True))
    )
    assert (
        main(
            [
                "evaluate",
                "--train",
                str(train),
                "--test",
                str(test),
                "--weighted",
                "--cells",
                "1",
                "--bins",
                "60",
                "--json",
            ]
        )
        == 0
    )
    json.loads(capsys.readouterr().out)
    assert seen["weight"] == pytest.approx(2.5 * len(d))


def test_the_real_whyte_fit_takes_fixed_periods_and_clusters():
    train = _sample(_sim_days(0, 2, seed=1), name="train")
    test = _sample(_sim_days(2, 1, seed=2), name="test")
    options = EvalOptions(cells_m=(1.0,), bins_min=(60.0,), clusters=2, periods_s=(DAY,))
    out = evaluate(train, test, options)
    params = out["methods"]["whyte"]["params"]
    assert params["clusters"] == 2 and params["periods_h"] == [24.0]
    assert params["selection"]["stages"] == "fp"  # the user's clusters and periods are kept
    watched = next(g for g in out["grids"] if g["scoring"] == "watched")
    assert watched["ratio"]["whyte"] > 0.2  # the daily rhythm carries to the next day


def test_inputs_the_model_refuses_are_one_line_and_exit_2(tmp_path, capsys):
    d, e = _sim_days(0, 1, seed=1), _sim_days(1, 1, seed=2)
    train, test = tmp_path / "zero.txt", tmp_path / "test.txt"
    train.write_text(
        "".join(f"{t:.3f} {x:.4f} {y:.4f} 0\n" for t, x, y in zip(d.t, d.x, d.y, strict=True))
    )
    test.write_text(
        "".join(f"{t:.3f} {x:.4f} {y:.4f} 1\n" for t, x, y in zip(e.t, e.x, e.y, strict=True))
    )
    code = main(["evaluate", "--train", str(train), "--test", str(test), "--weighted"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1].startswith("whyte-trainer evaluate: error: whyte cannot be fitted:")
    assert not any("Traceback" in line for line in err)


def test_days_are_left_out_even_when_closed_hours_join_them():
    # Closed 17:00-10:00 overlaps the 09:00-18:00 watch: the counted time is one span.
    options = EvalOptions(cells_m=(1.0,), bins_min=(60.0,), closed="17:00-10:00")
    train = _sample(_sim_days(0, 2, seed=1), options, name="train")
    assert train.domain.counted.shape[0] == 1
    test = _sample(_sim_days(2, 1, seed=2), options, name="test")
    out = evaluate(train, test, options, whyte_fit=_stand_in_fit)
    assert out["methods"]["hist"]["params"]["selection"] == "forward"
    assert out["methods"]["hist"]["params"]["validation"]["folds"] == 1


# -- protocols and --out -------------------------------------------------------------------
def test_lodo_moves_an_earlier_test_day_on_by_whole_weeks_and_forward_trains_on_the_past():
    days = [_text(_sim_days(k, 1, seed=k).t, [0.0], [0.0], f"d{k}") for k in range(3)]
    days = [_text(d.t, np.zeros(d.t.size), np.zeros(d.t.size), d.name) for d in days]
    lodo = rotations(days, "lodo")
    assert [r.label for r in lodo] == ["2023-11-20 (+7 d)", "2023-11-21 (+7 d)", "2023-11-22"]
    assert lodo[0].test.t.min() == pytest.approx(days[0].t.min() + 7 * DAY)
    assert [d.name for d in lodo[1].train] == ["d0", "d2"]
    forward = rotations(days, "forward")
    assert [(len(r.train), r.label) for r in forward] == [(1, "2023-11-21"), (2, "2023-11-22")]
    with pytest.raises(EvaluationError, match="at least two"):
        rotations(days[:1], "lodo")


def test_protocol_summary_and_out_dir(files, monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(ev, "_default_whyte_fit", _stand_in_fit)
    out = tmp_path / "out"
    argv = ["evaluate", "--protocol", "forward", "--days", *map(str, files)]
    code = main([*argv, "--cells", "1", "--bins", "60", "--json", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    result = json.loads(captured.out)
    assert [r["test"] for r in result["rotations"]] == ["2023-11-21", "2023-11-22"]
    summary = result["summary"]
    assert summary["rotations"] == 2
    for row in summary["grids"]:
        ratios = [
            next(g for g in r["result"]["grids"] if g["scoring"] == row["scoring"])["ratio"]
            for r in result["rotations"]
        ]
        assert row["worst"]["hist"] == min(r["hist"] for r in ratios)
        assert row["median"]["hist"] == pytest.approx(np.median([r["hist"] for r in ratios]))
    assert "ETA" in captured.err
    folder = out / "2023-11-22"
    assert json.loads((folder / "result.json").read_text())["grids"]
    rows = (folder / "bins.csv").read_text().splitlines()
    assert rows[0] == "cell_m,bin_min,t0,t1,watched,trained,observed,whyte,mean,hist,fremen"
    observed = sum(float(r.split(",")[6]) for r in rows[1:])
    assert observed == pytest.approx(len(read_text(files[2])), rel=0.02)  # the test day's count
    assert json.loads((out / "summary.json").read_text())["rotations"] == 2
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert "plots skipped" in captured.err
    else:
        assert (folder / "ratios.png").read_bytes()[:4] == b"\x89PNG"
        assert (folder / "series.png").read_bytes()[:4] == b"\x89PNG"


def test_out_dir_keeps_the_fitted_model_as_a_snapshot(tmp_path):
    model = handmade_model()
    result = {"grids": []}
    write_outputs(tmp_path / "real", result, {"model": model, "series": []})
    back = load(tmp_path / "real" / "whyte.snap")
    np.testing.assert_array_equal(back.means_, model.means_)
    write_outputs(tmp_path / "stand-in", result, {"model": object(), "series": []})
    assert not (tmp_path / "stand-in" / "whyte.snap").exists()  # not a WhyteModel: no snapshot


def test_protocol_and_train_test_do_not_mix(files, capsys):
    code = main(["evaluate", "--protocol", "lodo", "--train", str(files[0])])
    assert code == 2 and "--days" in capsys.readouterr().err

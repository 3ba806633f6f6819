"""The public Python API: `import whyte; model = whyte.fit(t, x, y); model.rate(x, y, t)`."""

from __future__ import annotations

import doctest
import importlib.metadata
import inspect
import io
import json
import re
import subprocess
import sys
import tomllib
import warnings
from dataclasses import fields
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import sklearn.base
import sklearn.exceptions
import sklearn.utils.validation

import whyte
from whyte.ingest.sim import Simulator
from whyte.query.model import WhyteModel
from whyte.query.snapshot import SnapshotError
from whyte.trainer.domain import Domain, daily_watch
from whyte.trainer.estimator import PARAMS, WhyteEstimator
from whyte.trainer.fit import FitOptions

ROOT = Path(__file__).resolve().parents[1]
MONDAY = 1_796_601_600.0  # 2026-12-07 00:00 UTC, a Monday
DAY_S = 86_400.0
FAST = {"n_init": 1, "periods_s": (DAY_S,)}  # fixed periods: no search, for tests of plumbing


@lru_cache(maxsize=4)
def sim_day(seed: int = 1, per_day: float = 4000.0, watch=(9.0, 18.0)):
    sim = Simulator(seed=seed, detections_per_day=per_day)
    return sim, sim.sample(MONDAY + DAY_S, days=1, watch=watch)  # a Tuesday


@lru_cache(maxsize=1)
def fitted() -> WhyteEstimator:
    _, day = sim_day()
    return whyte.fit(day.t, day.x, day.y)


def run_python(code: str) -> str:
    """The standard output of `code` run by a fresh interpreter (which must succeed)."""
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return run.stdout


def probe_points():
    _, day = sim_day()
    x, y, t = np.meshgrid(
        np.linspace(-8, 10, 13), np.linspace(-2, 15, 11), np.linspace(day.t[0], day.t[-1], 7)
    )
    return x, y, t


# -- the three lines ------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1, 2])
def test_three_lines_recover_the_daily_period_and_the_lunch_crowd(seed):
    sim, day = sim_day(seed)
    model = whyte.fit(day.t, day.x, day.y)
    assert isinstance(model, WhyteEstimator)
    assert model.periods_.tolist() == [DAY_S]
    lunch = MONDAY + DAY_S + 12.5 * 3600
    rate = model.rate(0.0, 8.0, lunch)  # the stem of the T at its peak
    assert rate.shape == ()
    assert rate == pytest.approx(sim.intensity(0.0, 8.0, lunch), rel=0.25)
    quiet = model.rate(0.0, 8.0, lunch - 4 * 3600)
    assert quiet < 0.1 * rate


def test_rate_is_detections_per_square_metre_per_hour():
    model = fitted()
    x, y, t = probe_points()
    volume_m2_h = model.cell_m**2 * model.bin_s / 3600.0
    np.testing.assert_array_equal(model.rate(x, y, t), model.density(x, y, t) / volume_m2_h)
    np.testing.assert_array_equal(model.rate(x, y, t), model.model_.rate(x, y, t))
    assert model.rate(x, y, t).shape == x.shape


def test_same_seed_same_model():
    _, day = sim_day()
    a, b = (
        whyte.fit(day.t, day.x, day.y, random_state=4),
        whyte.fit(day.t, day.x, day.y, random_state=4),
    )
    for name in ("periods_", "means_", "covariances_", "alphas_"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_fitted_attributes_describe_the_model():
    model = fitted()
    c, d = model.n_clusters_, 2 + 2 * model.periods_.size
    assert c == 3
    assert model.means_.shape == (c, d)
    assert model.covariances_.shape == (c, d, d)
    assert model.alphas_.shape == (c,) and np.all(model.alphas_ >= 0)
    assert isinstance(model.domain_, Domain)
    assert model.rmsd_ == min(model.model_.metadata["rmsd"]) > 0
    assert isinstance(model.model_, WhyteModel)


# -- save and load --------------------------------------------------------------------
def test_saved_and_loaded_model_predicts_bit_identically(tmp_path):
    model = fitted()
    path = tmp_path / "junction.whyte"
    model.save(path)
    assert not list(tmp_path.glob("*.part"))
    x, y, t = probe_points()
    expected = model.rate(x, y, t)
    for source in (path, str(path), path.read_bytes(), io.BytesIO(path.read_bytes())):
        loaded = whyte.load(source)
        assert isinstance(loaded, WhyteModel)
        np.testing.assert_array_equal(loaded.rate(x, y, t), expected)
        np.testing.assert_array_equal(loaded.periods_, model.periods_)
    assert whyte.load(model.to_bytes(version=7)).metadata["version"] == 7
    boxes = (-1.0, 1.0, 6.0, 10.0, t.min(), t.min() + 3600.0)
    assert whyte.load(path).box_counts(*boxes) == model.box_counts(*boxes)


def test_a_loaded_model_answers_with_the_estimators_names():
    model = fitted()
    loaded = whyte.load(model.to_bytes())
    for name in ("periods_", "means_", "covariances_", "alphas_"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))
        np.testing.assert_array_equal(getattr(model.model_, name), getattr(model, name))
    for old in ("periods_s", "means", "covariances", "alpha"):
        assert not hasattr(loaded, old), old


def test_load_refuses_what_is_not_a_snapshot(tmp_path):
    bad = tmp_path / "notes.txt"
    bad.write_text("not a model")
    with pytest.raises(SnapshotError, match=r"notes.txt: .*not valid msgpack"):
        whyte.load(bad)
    big = tmp_path / "big.whyte"
    big.write_bytes(b"\0" * (2 << 20))
    with pytest.raises(SnapshotError, match="larger than"):
        whyte.load(big)
    with pytest.raises(FileNotFoundError):
        whyte.load(tmp_path / "absent.whyte")
    with pytest.raises(TypeError, match="bytes, a path or a binary file"):
        whyte.load(42)


# -- scikit-learn's conventions -------------------------------------------------------
def test_parameters_are_the_fit_options_with_their_defaults():
    signature = inspect.signature(WhyteEstimator)
    expected = {f.name: getattr(FitOptions(), f.name) for f in fields(FitOptions)}
    expected["random_state"] = expected.pop("seed")  # scikit-learn's name for the seed
    assert {name: p.default for name, p in signature.parameters.items()} == expected
    assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in signature.parameters.values())
    assert WhyteEstimator().get_params() == expected == PARAMS


def test_init_only_stores_and_fit_validates():
    estimator = WhyteEstimator(clusters=-1, init="random")  # stored, not checked
    assert estimator.get_params()["clusters"] == -1
    _, day = sim_day()
    with pytest.raises(ValueError, match="clusters must be a positive integer"):
        estimator.fit(day.t, day.x, day.y)
    with pytest.raises(TypeError, match=r"unknown parameter 'cluster'.*did you mean 'clusters'"):
        WhyteEstimator(cluster=3)


def test_get_params_set_params_and_clone():
    estimator = WhyteEstimator(clusters=2, random_state=5)
    assert estimator.set_params(bin_s=900.0, periods_s=(DAY_S,)) is estimator
    params = estimator.get_params()
    assert (params["clusters"], params["random_state"], params["bin_s"]) == (2, 5, 900.0)
    expected = "WhyteEstimator(clusters=2, periods_s=(86400.0,), bin_s=900.0, random_state=5)"
    assert repr(estimator) == expected
    assert repr(WhyteEstimator(periods_s=np.array([DAY_S]))).startswith("WhyteEstimator(periods_s=")
    with pytest.raises(ValueError, match=r"unknown parameter 'bins_s'.*'bin_s'"):
        estimator.set_params(bins_s=900.0)
    _, day = sim_day()
    estimator.fit(day.t, day.x, day.y)
    twin = sklearn.base.clone(estimator)
    assert twin is not estimator and twin.get_params() == estimator.get_params()
    assert not hasattr(twin, "model_")  # a clone is unfitted
    np.testing.assert_array_equal(twin.fit(day.t, day.x, day.y).means_, estimator.means_)
    assert estimator.bin_s == 900.0 and estimator.model_.bin_s == 900.0


def test_unfitted_estimator_says_so():
    estimator = WhyteEstimator()
    for use in (
        lambda: estimator.rate(0.0, 0.0, MONDAY),
        lambda: estimator.save("never-written.whyte"),
        lambda: estimator.periods_,
    ):
        with pytest.raises(whyte.NotFittedError, match=r"not fitted yet.*call fit"):
            use()
    assert issubclass(whyte.NotFittedError, ValueError | AttributeError)
    assert issubclass(whyte.NotFittedError, whyte.WhyteError)
    with pytest.raises(sklearn.exceptions.NotFittedError):
        sklearn.utils.validation.check_is_fitted(estimator)
    assert not Path("never-written.whyte").exists()
    with pytest.raises(AttributeError, match="no attribute 'colour'"):
        estimator.colour  # noqa: B018 (a plain typo is not "not fitted")


def test_check_is_fitted_and_random_state_follow_scikit_learn():
    assert isinstance(WhyteEstimator(), sklearn.base.BaseEstimator)
    sklearn.utils.validation.check_is_fitted(fitted())  # no exception: fitted
    _, day = sim_day()
    with pytest.raises(ValueError, match="random_state must be an int, got None"):
        whyte.fit(day.t, day.x, day.y, random_state=None)
    with pytest.raises(TypeError, match=r"unknown parameter 'seed'.*did you mean 'random_state'"):
        WhyteEstimator(seed=3)


# -- errors and the namespace ---------------------------------------------------------
def test_every_error_whyte_raises_is_one_tree():
    from whyte.core import errors, settings, signing
    from whyte.deploy.fleet import cli as fleet_cli
    from whyte.deploy.fleet import inventory
    from whyte.formats import files
    from whyte.ingest import spool
    from whyte.query import peer
    from whyte.store import errors as store_errors
    from whyte.trainer import day_source
    from whyte.trainer.evaluation import options

    tree = [
        errors.DataError,
        errors.WireError,
        errors.Rejected,
        store_errors.CorruptShard,
        errors.SnapshotError,
        errors.NotFittedError,
        settings.ConfigError,
        signing.SignatureError,
        files.TextDataError,
        peer.NoModelError,
        spool.SpoolError,
        day_source.SourceError,
        options.EvaluationError,
        inventory.InventoryError,
        fleet_cli.FleetError,
    ]
    drawn = errors.__doc__
    for error in tree:
        assert issubclass(error, whyte.WhyteError), error
        assert error.__name__ in drawn, error  # drawn at the top of core/errors.py
    assert whyte.SnapshotError is errors.SnapshotError is whyte.query.snapshot.SnapshotError


def test_catching_whyte_errors_on_a_robot_loads_no_scikit_learn():
    code = (
        "import sys, whyte\n"
        "try:\n"
        "    whyte.load(b'not a snapshot')\n"
        "except (whyte.NotFittedError, whyte.DataError, whyte.WhyteError) as exc:\n"
        "    assert isinstance(exc, whyte.SnapshotError), exc\n"
        "assert 'sklearn' not in sys.modules, 'scikit-learn was imported'\n"
        "print('ok')\n"
    )
    assert run_python(code).strip() == "ok"


def test_dir_shows_only_the_api():
    whyte.fit  # noqa: B018 (loads the trainer: its sub-packages must not show)
    assert dir(whyte) == sorted(whyte.__all__)
    assert {"fit", "load", "WhyteModel", "WhyteError", "__version__"} <= set(dir(whyte))
    assert not {"annotations", "import_module", "core", "trainer"} & set(dir(whyte))


def test_times_in_milliseconds_are_refused_by_the_fit_and_the_model():
    _, day = sim_day()
    with pytest.raises(ValueError, match=r"Unix seconds, got 1\.79.*e\+12.*milliseconds"):
        whyte.fit(day.t * 1000.0, day.x, day.y)
    noon_ms = (MONDAY + DAY_S + 12 * 3600) * 1000.0
    model, robot = fitted(), whyte.load(fitted().to_bytes())
    for answer in (
        lambda: model.rate(0.0, 8.0, noon_ms),
        lambda: robot.rate(0.0, 8.0, noon_ms),
        lambda: robot.map([0.0, 1.0], [0.0, 1.0], noon_ms),
        lambda: robot.box_counts(0.0, 1.0, 0.0, 1.0, noon_ms, noon_ms + 3.6e6),
    ):
        with pytest.raises(ValueError, match=r"Unix seconds.*milliseconds\? divide by 1000"):
            answer()
    assert model.rate(0.0, 8.0, noon_ms / 1000.0) > 0  # the same time in seconds answers


# -- inputs ---------------------------------------------------------------------------
class Columns:
    """A table with column access only, like a DataFrame (no pandas needed)."""

    def __init__(self, **columns):
        self._columns = columns
        self.columns = list(columns)

    def __getitem__(self, name):
        return self._columns[name]


def test_arrays_rows_and_tables_give_the_same_model():
    _, day = sim_day()
    t, x, y = day.t, day.x, day.y
    rows = np.column_stack([t, x, y])
    structured = np.rec.fromarrays([t, x, y], names="t,x,y")
    inputs = [
        (rows,),
        (rows.tolist(),),
        ({"t": t, "x": x, "y": y, "robot": day.robot},),
        (Columns(y=y, x=x, t=t),),
        (structured,),
        (list(t), list(x), list(y)),
    ]
    reference = whyte.fit(t, x, y, **FAST)
    for args in inputs:
        model = whyte.fit(*args, **FAST)
        np.testing.assert_array_equal(model.means_, reference.means_)
        np.testing.assert_array_equal(model.alphas_, reference.alphas_)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (([1.0, 2.0, 3.0], [0.0, 1.0], [0.0, 1.0]), r"same length, got 3, 2, 2"),
        (([1.0, np.nan], [0.0, 1.0], [0.0, 1.0]), r"t has 1 non-finite values"),
        (([1.0, 2.0], [0.0, 1.0], [0.0, np.inf]), r"y has 1 non-finite .* first at index 1"),
        (([], [], []), r"no detections to fit"),
        ((np.empty((0, 3)),), r"no detections to fit"),
        ((np.ones((4, 2)),), r"shape \(n, 3\) for t, x, y, got \(4, 2\)"),
        (({"t": [1.0], "x": [0.0]},), r"columns 't', 'x', 'y'; missing \['y'\]"),
        (([1.0], [0.0]), r"pass t, x and y"),
        (("detections.txt",), r"t, x, y arrays, an \(n, 3\) array .* got str"),
        (([["a", "b", "c"]],), r"got list"),
        ((np.array(["2026-12-08T12:00"], "datetime64[s]"), [0.0], [0.0]), r"Unix seconds"),
    ],
)
def test_bad_input_is_a_value_error_naming_what_was_expected(args, message):
    with pytest.raises(ValueError, match=message):
        whyte.fit(*args)


# -- the observed domain --------------------------------------------------------------
def test_default_domain_is_each_days_watch_with_every_detection_inside():
    sim = Simulator(seed=3, detections_per_day=2000)
    days = sim.sample(MONDAY, days=2)  # Monday and Tuesday, watched 09:00-18:00
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing dropped, nothing to warn about
        model = whyte.fit(days.t, days.x, days.y, **FAST)
    observed = model.domain_.observed
    assert observed.shape == (2, 2)  # the night between is not watched
    np.testing.assert_allclose(observed, daily_watch(days.t), atol=1e-6)
    assert model.model_.metadata["dropped"] == 0
    pad = 0.25  # the disc's radius, as `whyte-trainer fit` pads a file's detections
    assert model.domain_.bounds == pytest.approx(
        (days.x.min() - pad, days.x.max() + pad, days.y.min() - pad, days.y.max() + pad)
    )


def test_observed_spans_bounds_and_closed_hours_are_used():
    _, day = sim_day()
    morning = [(MONDAY + DAY_S + 9 * 3600, MONDAY + DAY_S + 13 * 3600)]
    with pytest.warns(UserWarning, match=r"fall outside the observed spans or bounds"):
        model = whyte.fit(day.t, day.x, day.y, observed=morning, bounds=(-8, 10, -2, 15), **FAST)
    np.testing.assert_array_equal(model.domain_.observed, np.array(morning))
    assert model.domain_.bounds == (-8.0, 10.0, -2.0, 15.0)
    inside = int(np.sum(day.t < morning[0][1]))
    assert model.model_.metadata["n"] == inside
    closed = whyte.fit(day.t, day.x, day.y, closed="19:00-07:00", **FAST)
    assert closed.domain_.closed.shape[0] > 0
    paper = whyte.fit(day.t, day.x, day.y, observed="detections", **FAST)
    assert paper.domain_.observed.shape[0] >= 1
    with pytest.raises(ValueError, match="observed must be None, 'detections'"):
        whyte.fit(day.t, day.x, day.y, observed="all")
    with pytest.raises(ValueError, match="unknown time zone"):
        whyte.fit(day.t, day.x, day.y, tz="Mars/Olympus")


def test_a_day_watched_round_the_clock_needs_its_coverage():
    # Nobody comes before 06:00: from the detections alone those hours look unwatched.
    _, day = sim_day(watch=None)
    assert whyte.fit(day.t, day.x, day.y, observed=day.coverage).periods_.tolist() == [DAY_S]


# -- the package ----------------------------------------------------------------------
def test_import_whyte_load_and_query_peer_stay_light(tmp_path):
    path = tmp_path / "m.whyte"
    fitted().save(path)
    code = (
        "import sys, json, whyte\n"
        "first = sorted(sys.modules)\n"
        f"model = whyte.load({str(path)!r}); whyte.QueryPeer, whyte.WhyteModel\n"
        "rate = float(model.rate(0.0, 8.0, 1796646600.0))\n"
        "light = sorted(sys.modules)\n"
        "whyte.fit\n"
        "print(json.dumps([first, light, sorted(sys.modules), rate]))\n"
    )
    first, light, after_fit, rate = json.loads(run_python(code))
    heavy = ("sklearn", "scipy", "whyte.trainer")
    assert not [m for m in first if m.startswith(heavy) or m == "numpy"]
    assert not [m for m in light if m.startswith(heavy)]
    assert {"numpy", "msgpack", "zenoh", "whyte.query.peer"} <= set(light)
    assert {"whyte.trainer.estimator", "sklearn"} <= set(after_fit)  # laziness, not absence
    assert rate > 0


def test_public_names():
    assert sorted(whyte.__all__) == sorted(
        [
            "ConfigError",
            "DataError",
            "NoModelError",
            "NotFittedError",
            "QueryPeer",
            "SnapshotError",
            "WhyteError",
            "WhyteEstimator",
            "WhyteModel",
            "__version__",
            "fit",
            "load",
        ]
    )
    for name in set(whyte.__all__) - {"__version__"}:
        assert getattr(whyte, name).__module__.startswith("whyte."), name
        assert name in dir(whyte)
    assert whyte.load is whyte.query.snapshot.load
    with pytest.raises(AttributeError, match="no attribute 'predict'"):
        whyte.predict  # noqa: B018


def test_version_has_one_source():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"]
    assert project["project"]["dynamic"] == ["version"]
    attr = project["tool"]["setuptools"]["dynamic"]["version"]["attr"]
    assert attr == "whyte.__version__"
    assert re.fullmatch(r"\d+\.\d+\.\d+", whyte.__version__)
    assert importlib.metadata.version("whyte") == whyte.__version__


# -- documentation ---------------------------------------------------------------------
def readme_example() -> tuple[str, int]:
    text = (ROOT / "README.md").read_text()
    part = text.split("## Python API\n", 1)[1].split("\n## ", 1)[0]
    block = part.split("```python\n", 1)[1].split("```", 1)[0]
    return block, text[: text.index(block)].count("\n")


def run_doctests(tests) -> doctest.TestResults:
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in tests:
        runner.run(test)
    return runner.summarize(verbose=False)


def test_readme_python_api_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the example saves a file
    block, line = readme_example()
    assert "whyte.fit(" in block and "whyte.load(" in block
    test = doctest.DocTestParser().get_doctest(block, {}, "README Python API", "README.md", line)
    result = run_doctests([test])
    assert result.attempted >= 10 and result.failed == 0
    assert (tmp_path / "junction.whyte").exists()


def test_whyte_docstring_example_runs():
    tests = doctest.DocTestFinder().find(whyte)
    result = run_doctests(tests)
    assert result.attempted >= 5 and result.failed == 0


# -- the API and the command agree -----------------------------------------------------
def test_whyte_fit_and_whyte_trainer_fit_give_the_same_model(tmp_path, capsys):
    from whyte.formats.files import read_detections
    from whyte.trainer.cli import main as trainer_main

    sim = Simulator(seed=6, detections_per_day=2500)
    days = sim.sample(MONDAY + DAY_S, days=2, watch=(8.0, 19.0))
    path = tmp_path / "two-days.txt"
    np.savetxt(path, np.column_stack([days.t, days.x, days.y]), fmt="%.6f")
    assert trainer_main(["fit", str(path), "--out", str(tmp_path / "cli.whyte")]) == 0
    capsys.readouterr()
    command = whyte.load(tmp_path / "cli.whyte")
    same = read_detections(path)  # the file's values, as the command read them
    api = whyte.load(whyte.fit(same.t, same.x, same.y).to_bytes())
    assert command.metadata["selection"]["chosen"] == api.metadata["selection"]["chosen"]
    for name in ("periods_", "means_", "covariances_", "alphas_"):
        np.testing.assert_array_equal(getattr(command, name), getattr(api, name), err_msg=name)
    assert command.metadata["coverage"] == api.metadata["coverage"]

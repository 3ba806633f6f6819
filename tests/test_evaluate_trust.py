"""An evaluation users can trust: pro rata bins, where the error is, how sure the ratio is,
shifted test days, the site's zone by default, the common extent."""

from __future__ import annotations

import json

import numpy as np
import pytest

import whyte.trainer.evaluation.scoring as ev
from whyte.formats.files import TextData, read_detections
from whyte.ingest.sim import Simulator
from whyte.trainer.baselines import Hist
from whyte.trainer.cli import main
from whyte.trainer.evaluate import EvaluationError
from whyte.trainer.evaluation.protocols import rotations
from whyte.trainer.evaluation.samples import expanded

MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC
DAY = 86_400.0


class _Always:
    """`TrainedTimes` stand-in: every time of day was trained."""

    tz = "UTC"

    def contains(self, t):
        return np.ones(np.asarray(t).size, bool)


def test_a_half_watched_bin_is_scored_as_half_a_bin():
    edges = np.array([0.0, 600.0, 1200.0, 1800.0])
    watched, trained = ev.scored_shares(edges, np.array([[300.0, 1200.0]]), _Always())
    np.testing.assert_allclose(watched, [0.5, 1.0, 0.0])
    np.testing.assert_allclose(trained, watched)


def test_the_worst_cells_share_and_the_bootstrap_interval():
    errors = ev.GridErrors(["whyte", "mean"], "UTC")
    rng = np.random.default_rng(0)
    for day in range(6):
        edges = MONDAY + day * DAY + np.array([0.0, 3600.0, 7200.0])
        sq = rng.uniform(0, 1, (2, 10, 10))
        sq[:, 3, 4] += 1000.0  # one cell holds nearly all of whyte's error
        errors.add("whyte", edges, np.ones(2), sq)
        errors.add("mean", edges, np.ones(2), np.full((2, 10, 10), 20.0 + day))
    out = errors.summary()
    assert out["worst_share"]["whyte"]["cells"] > 0.95
    assert out["worst_share"]["mean"]["cells"] == pytest.approx(0.05)  # 5 of 100 equal cells
    low, high = out["ratio_interval"]["whyte"]
    assert low < out["ratio"]["whyte"] < high
    assert out["per_day"]["days"][0] == "2023-11-20" and len(out["per_day"]["boxes"]) == 6
    assert out["ratio_interval"]["mean"] == [0.0, 0.0]
    one_day = ev.bootstrap_ratio({"whyte": np.ones(1), "mean": np.ones(1)}, np.ones(1))
    assert one_day is None  # nothing to resample


def _day(k: int, seed: int) -> TextData:
    d = Simulator(seed=seed, detections_per_day=2500).sample(MONDAY + k * DAY, 1)
    return TextData(d.t, d.x, d.y, np.ones(d.t.size), name=f"d{k}")


def test_shift_moves_lodos_test_days_and_only_lodos():
    days = [_day(k, k) for k in range(3)]
    plain, early = rotations(days, "lodo"), rotations(days, "lodo", shift_s=-3600.0)
    for a, b in zip(plain, early, strict=True):
        np.testing.assert_allclose(b.test.t, a.test.t - 3600.0)
        assert b.label == a.label + " shifted -1 h"
        assert b.test.t.min() > max(d.t.max() for d in b.train)  # still the future
    with pytest.raises(EvaluationError, match="only the lodo"):
        rotations(days, "forward", shift_s=3600.0)
    with pytest.raises(EvaluationError, match="12 h"):
        rotations(days, "lodo", shift_s=DAY)


def _stand_in_fit(train, options, say):
    points = expanded(train, options.disc_m)
    hist = Hist(12, cell_m=0.5, bin_s=1800.0, tz=options.tz)
    return hist.fit(points.t, points.x, points.y, points.w, train.domain), {"bytes": 1}


def _write(path, data: TextData):
    rows = zip(data.t, data.x, data.y, strict=True)
    path.write_text("".join(f"{t:.3f} {x:.4f} {y:.4f}\n" for t, x, y in rows))
    return str(path)


def _export(path, data: TextData, tz: str):
    doc = {"t": data.t.tolist(), "x": data.x.tolist(), "y": data.y.tolist(), "tz": tz}
    path.write_text(json.dumps(doc))
    return str(path)


def _evaluate(capsys, *argv: str) -> tuple[int, dict, str]:
    code = main(["evaluate", "--cells", "1", "--bins", "60", "--json", *argv])
    out = capsys.readouterr()
    return code, (json.loads(out.out) if code == 0 else {}), out.err


def test_the_zone_defaults_to_the_files_then_the_config(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(ev, "_default_whyte_fit", _stand_in_fit)
    days = [_day(k, k) for k in range(3)]
    exports = [_export(tmp_path / f"d{k}.json", d, "America/New_York") for k, d in enumerate(days)]
    code, _, err = _evaluate(capsys, "--train", *exports[:2], "--test", exports[2])
    assert code == 0 and "zone America/New_York" in err, err
    texts = [_write(tmp_path / f"d{k}.txt", d) for k, d in enumerate(days)]
    config = tmp_path / "whyte.toml"
    config.write_text('[site]\ntz = "Europe/London"\n')
    argv = ["--train", *texts[:2], "--test", texts[2], "--config", str(config)]
    code, _, err = _evaluate(capsys, *argv)
    assert code == 0 and "zone Europe/London" in err, err
    code, _, err = _evaluate(capsys, *argv, "--tz", "Asia/Kolkata")
    assert code == 0 and "zone Asia/Kolkata" in err
    other = _export(tmp_path / "other.json", days[2], "Europe/Paris")
    code, _, err = _evaluate(capsys, "--train", *exports[:2], "--test", other)
    assert code == 2 and "different zones" in err


def test_clip_keeps_the_common_extent_and_makes_it_the_area(tmp_path, monkeypatch, capsys):
    data = _day(0, 1)
    wide = read_detections(_write(tmp_path / "d.txt", data)).clipped((-2.0, 3.0, 0.0, 5.0))
    assert wide.bounds == (-2.0, 3.0, 0.0, 5.0) and len(wide) < len(data)
    assert np.all((wide.x >= -2) & (wide.x <= 3) & (wide.y >= 0) & (wide.y <= 5))
    monkeypatch.setattr(ev, "_default_whyte_fit", _stand_in_fit)
    texts = [_write(tmp_path / f"d{k}.txt", _day(k, k)) for k in range(3)]
    code, result, err = _evaluate(capsys, "--protocol", "lodo", "--days", *texts,
                                  "--clip=-2,3,0,5", "--shift=-1h")  # fmt: skip
    assert code == 0, err
    assert all(r["test"].endswith("shifted -1 h") for r in result["rotations"])
    summary = result["summary"]["grids"][0]
    assert "pooled" in summary and len(summary["pooled_interval"]["whyte"]) == 2
    for rot in result["summary"]["per_rotation"]:  # the paper's claim, counted
        assert rot["above_both_by_5"]["trained"] <= rot["above_both"]["trained"]
    code, _, err = _evaluate(capsys, "--train", *texts[:2], "--test", texts[2], "--shift", "1h")
    assert code == 2 and "--shift" in err
    code, _, err = _evaluate(capsys, "--train", *texts[:2], "--test", texts[2], "--clip", "1,0,0,1")
    assert code == 2 and "XMIN < XMAX" in err


def test_the_report_puts_trained_first(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(ev, "_default_whyte_fit", _stand_in_fit)
    texts = [_write(tmp_path / f"d{k}.txt", _day(k, k)) for k in range(3)]
    code = main(["evaluate", "--cells", "1", "--bins", "60", "--train", *texts[:2],
                 "--test", texts[2]])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0
    scorings = [line.split("'")[1] for line in out.splitlines() if "scoring '" in line]
    assert scorings == ["trained", "watched", "domain"]
    assert "headline" in out and "worst cells / time bins" in out

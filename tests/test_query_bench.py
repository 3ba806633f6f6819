"""bench/bench_query.py runs and reports every figure (a few repetitions only)."""

import importlib.util
import json

import pytest
from query_helpers import REPO, handmade_model

from whyte.query import snapshot


@pytest.mark.bus
def test_bench_query_reports_in_process_and_zenoh_figures(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_query", REPO / "bench" / "bench_query.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    path = tmp_path / "m.snap"
    path.write_bytes(snapshot.dumps(handmade_model(), 1))
    assert bench.main(["--snapshot", str(path), "--repeat", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["in_process"]) == {
        "at_1h_2m_square",
        "map_200x200",
        "map_36x34_terminal",
        "best_time_55_windows",
        "decode_snapshot",
    }
    assert set(result["over_zenoh"]) == {
        "get_latest_round_trip",
        "get_latest_and_decode",
        "at_fetched_over_zenoh",
        "map_200x200_fetched_over_zenoh",
        "put_to_peer_holding",
    }
    for section in ("in_process", "over_zenoh"):
        for figures in result[section].values():
            assert 0 < figures["median_ms"] <= figures["p90_ms"] < 5000

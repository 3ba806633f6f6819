"""`whyte.fit` as people run it: a script without a main guard, `python -c`, a guarded script.

Each runs in a fresh interpreter on a simulated week (about 43,000 detections:
enough for the structure selection to want its worker processes).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from whyte.trainer.select import PARALLEL_MIN
from whyte.trainer.workers import inside_main_block

DEADLINE_S = 600.0  # generous: two busy cores shared; a hang is the failure looked for
WEEK = """\
import whyte
from whyte.ingest.sim import Simulator

week = Simulator(seed=5, detections_per_day=12000).sample(1_796_601_600, days=7)
assert week.t.size >= {parallel_min}, week.t.size
"""
FIT = """\
model = whyte.fit(week.t, week.x, week.y)
print("periods_h", [round(p / 3600, 1) for p in model.periods_])
"""


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(
            args, cwd=cwd, capture_output=True, text=True, timeout=DEADLINE_S, check=False
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"{args[1:]} did not finish within {DEADLINE_S:g} s")


def _week() -> str:
    return WEEK.format(parallel_min=PARALLEL_MIN)


THREADED = "import threading\n\ndef fit_week():\n{body}\n" + (
    "worker = threading.Thread(target=fit_week)\nworker.start()\nworker.join()\n"
)


@pytest.mark.parametrize("how", ["at its top level", "in a thread"])
def test_a_script_without_a_main_guard_fits_a_week(tmp_path, how):
    script = tmp_path / "plain.py"
    call = FIT if how == "at its top level" else THREADED.format(body=textwrap.indent(FIT, "    "))
    # Flushed at once: a spawned child ends with os._exit, which would drop a buffered line.
    script.write_text('print("started", flush=True)\n' + _week() + call)
    run = _run([sys.executable, str(script)], tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.count("started") == 1  # no child ran the script again
    assert "periods_h" in run.stdout and "24.0" in run.stdout


def test_python_dash_c_fits_a_week(tmp_path):
    run = _run([sys.executable, "-c", _week() + FIT], tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "24.0" in run.stdout


def test_a_guarded_script_fits_with_two_workers(tmp_path):
    script = tmp_path / "guarded.py"
    body = textwrap.indent(
        "from whyte.trainer.fit import fit\n"
        "fit(week.t, week.x, week.y, progress=print)\n"
        'print("done")\n',
        "    ",
    )
    script.write_text(_week() + 'if __name__ == "__main__":\n' + body)
    run = _run([sys.executable, str(script)], tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "2 worker(s)" in run.stdout
    assert run.stdout.count("done") == 1


def test_inside_main_block_finds_the_guard_in_either_spelling(tmp_path):
    script = tmp_path / "s.py"
    script.write_text(
        "import os\n"  # 1
        "fit()\n"  # 2
        "if __name__ == '__main__':\n"  # 3
        "    fit()\n"  # 4
        "    more()\n"  # 5
        "if '__main__' == __name__:\n"  # 6
        "    fit()\n"  # 7
        "if __name__ != '__main__':\n"  # 8
        "    fit()\n"  # 9
    )
    found = [line for line in range(1, 10) if inside_main_block(str(script), line)]
    assert found == [4, 5, 7]
    assert not inside_main_block(str(tmp_path / "missing.py"), 1)

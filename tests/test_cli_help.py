"""Every whyte command line answers --help without loading the heavy libraries."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("sklearn", "scipy", "matplotlib")

# In a fresh interpreter: every help path of the CLI (the top and each subcommand,
# found in its parser), then which heavy modules got imported.
PROBE = """
import argparse, contextlib, importlib, io, json, sys
module = importlib.import_module(sys.argv[1])
extra = [[name, "--help"] for name in sys.argv[3:]]

def helps(parser, prefix):
    yield [*prefix, "--help"]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from helps(child, [*prefix, name])

found = list(helps(module.build_parser(), [])) if hasattr(module, "build_parser") else []
shown = []
for argv in (found or [["--help"]]) + extra:
    with contextlib.redirect_stdout(io.StringIO()) as out:
        try:
            code = module.main(argv)
        except SystemExit as exc:
            code = exc.code
    assert code in (0, None) and out.getvalue().startswith("usage:"), (argv, code)
    shown.append(argv)
heavy = sorted(name for name in sys.argv[2].split(",") if name in sys.modules)
print(json.dumps({"shown": shown, "heavy": heavy}))
"""

CLIS = {
    "whyte.ingest.cli": [],
    "whyte.store.cli": [],
    "whyte.trainer.cli": [],
    "whyte.query.cli": [],
    "whyte.deploy.stack": [],
    "whyte.deploy.fleet.cli": ["generate", "check", "refusals"],
    "whyte.deploy.router": [],
}


@pytest.mark.parametrize("module", sorted(CLIS))
def test_help_of_every_subcommand_imports_no_heavy_library(module):
    done = subprocess.run(
        [sys.executable, "-c", PROBE, module, ",".join(HEAVY), *CLIS[module]],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.splitlines()[-1])
    assert result["heavy"] == [], f"{module} --help imported {result['heavy']}"
    assert ["--help"] in result["shown"]
    if module in ("whyte.trainer.cli", "whyte.query.cli", "whyte.store.cli"):
        assert len(result["shown"]) > 2  # the subcommands were found and shown too


def test_the_probe_would_see_scikit_learn():
    code = "import whyte.trainer.estimator, sys; print('sklearn' in sys.modules)"
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert done.stdout.strip() == "True"  # so an empty list above means something

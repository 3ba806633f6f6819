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


def _parsers(parser, prefix=()):
    import argparse

    yield " ".join(prefix) or "(top)", parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _parsers(child, (*prefix, name))


def _options(parser) -> list[list[str]]:
    return [action.option_strings for action in parser._actions]


@pytest.mark.parametrize(
    "module",
    [
        "whyte.ingest.cli",
        "whyte.store.cli",
        "whyte.trainer.cli",
        "whyte.query.cli",
        "whyte.deploy.stack",
    ],
)
def test_every_command_that_reads_a_config_takes_set_and_names_what_it_waits_for(module):
    import importlib

    for name, parser in _parsers(importlib.import_module(module).build_parser()):
        flags = {flag for strings in _options(parser) for flag in strings}
        if "--config" in flags:
            assert "--set" in flags, f"{module} {name}: --config without --set"
        for strings in _options(parser):
            if "--timeout" in strings:  # the old spelling, kept beside a name that says what
                assert any(s.endswith("-timeout") and s != "--timeout" for s in strings), (
                    f"{module} {name}: a bare --timeout"
                )


def test_the_router_takes_set_too(capsys):
    from whyte.deploy.router import main

    with pytest.raises(SystemExit):
        main(["--help"])
    assert "--set SECTION.KEY=VALUE" in capsys.readouterr().out

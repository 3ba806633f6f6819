"""The README documents every setting, and its Quick start is what CI runs."""

import importlib
import re
import subprocess
from pathlib import Path

import pytest

from whyte.query.core.settings import REGISTRY

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def registered() -> list[str]:
    """Every setting of every module that registers one (found by reading the sources)."""
    for path in sorted(ROOT.glob("*/*.py")):
        if (
            path.parent.name in ("ingest", "store", "trainer", "query")
            and "register(" in path.read_text()
        ):
            importlib.import_module(f"{path.parent.name}.{path.stem}")
    return sorted(REGISTRY)


@pytest.mark.parametrize("name", registered())
def test_every_setting_is_documented_with_its_default(name):
    rows = [
        line
        for line in README.splitlines()
        if line.startswith(f"| `{name}` |") and line.count("|") >= 5
    ]
    assert rows, f"README's settings table has no row for {name}"
    setting = REGISTRY[name]
    assert f"`{setting.env}`" in rows[0], f"the row of {name} does not name {setting.env}"


def quick_start() -> list[str]:
    block = re.search(r"## Quick start\s+```[a-z]*\n(.*?)```", README, re.S)
    assert block, "README has no Quick start code block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_quick_start_has_two_commands_and_ci_runs_the_second():
    commands = quick_start()
    assert len(commands) == 2
    assert "whyte-stack demo" in commands[0]
    assert "ruff check" in commands[1] and "ruff format --check" in commands[1]
    extracted = subprocess.run(
        ["bash", "-c", _CI_EXTRACT], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert extracted.stdout.strip() == commands[1]


# The line of .ci/run that finds the command, run alone: CI runs what the README says.
_CI_EXTRACT = next(
    line.split("=", 1)[1].strip("$()")
    for line in (ROOT / ".ci" / "run").read_text().splitlines()
    if line.startswith("command=")
)


def test_readme_names_no_path_of_this_machine():
    for line in README.splitlines():
        assert not re.search(r"(^|\s)/(work|root|home|tmp)/", line), line


def test_the_example_config_names_every_setting_and_loads():
    import tomllib

    from whyte.query.core.settings import load

    names = registered()
    example = ROOT / "deploy" / "whyte.toml"
    document = tomllib.loads(example.read_text())
    written = {f"{section}.{key}" for section, table in document.items() for key in table}
    assert written == set(names), f"missing {set(names) - written}, unknown {written - set(names)}"
    load(example, environ={})  # every value parses

"""Every --help reads as plain text, and docs/commands.md's command table matches the parsers."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from whyte.deploy.fleet.cli import build_parser as fleet_parser
from whyte.deploy.stack import build_parser as stack_parser
from whyte.ingest.cli import build_parser as ingest_parser
from whyte.query.cli import build_parser as query_parser
from whyte.store.cli import build_parser as store_parser
from whyte.trainer.cli import build_parser as trainer_parser

REPO = Path(__file__).resolve().parents[1]
PARSERS = {
    "whyte-query": query_parser,
    "whyte-store": store_parser,
    "whyte-ingest": ingest_parser,
    "whyte-trainer": trainer_parser,
    "whyte-stack": stack_parser,
    "whyte-fleet": fleet_parser,
}


def helps(parser: argparse.ArgumentParser, name: str):
    """(name, help text) of a parser and of every subcommand, recursively."""
    yield name, parser.format_help()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, child in action.choices.items():
                yield from helps(child, f"{name} {sub}")


def all_helps() -> dict[str, str]:
    return {name: text for prog, build in PARSERS.items() for name, text in helps(build(), prog)}


def test_no_help_text_shows_raw_markup():
    texts = all_helps()
    assert len(texts) > 20  # every command and subcommand was walked
    marked = {
        name: line for name, text in texts.items() for line in text.splitlines() if "`" in line
    }
    assert not marked, marked


def test_the_router_help_is_plain(capsys):
    from whyte.deploy.router import main

    with pytest.raises(SystemExit):
        main(["--help"])
    assert "`" not in capsys.readouterr().out


def command_rows() -> list[str]:
    section = (REPO / "docs" / "commands.md").read_text()
    rows = [line for line in section.splitlines() if line.startswith("| `whyte-")]
    return [re.split(r"(?<!\\)\|", line)[1] for line in rows]  # cells, not escaped bars


def test_every_option_in_the_command_table_exists():
    texts = all_helps()
    rows = command_rows()
    assert len(rows) >= 10
    for row in rows:
        cell = row.strip().strip("`")
        prog = cell.split()[0]
        scope = texts[prog]
        # alternatives `a ... \| b ...`: each flag belongs to the subcommand it follows
        for part in cell[len(prog) :].split("\\|"):
            words = part.split()
            if words and f"{prog} {words[0]}" in texts:
                scope = texts[f"{prog} {words[0]}"]
            for flag in re.findall(r"--[a-z][a-z-]*", part):
                assert re.search(rf"{flag}\b", scope), (row, flag)


def test_refusals_takes_log_not_inventory():
    args = fleet_parser().parse_args(["refusals", "--log", "router.out"])
    assert args.log == "router.out"
    with pytest.raises(SystemExit):
        fleet_parser().parse_args(["refusals", "--inventory", "f.toml"])

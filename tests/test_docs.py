"""docs/settings.md documents every setting, and the README's Quick start is what CI runs."""

import re
from pathlib import Path

from whyte.core.settings import SETTINGS, markdown_table

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
SETTINGS_DOC = (ROOT / "docs" / "settings.md").read_text()


def test_the_documented_settings_table_is_the_settings_table():
    """Every setting with its default, variable and help, in the table's order."""
    start = SETTINGS_DOC.index("| setting | default | valid | environment | meaning |")
    written = SETTINGS_DOC[start:].split("\n\n", 1)[0].strip()
    assert written == markdown_table(), (
        "docs/settings.md's settings table differs from the settings table; paste the output of "
        "python -c 'from whyte.core.settings import markdown_table; print(markdown_table())'"
    )


def test_every_setting_has_help_and_a_default_its_own_check_accepts():
    for name, setting in SETTINGS.items():
        assert setting.help.strip().endswith("."), name
        assert setting.value(setting.default, "default") == setting.default, name


def quick_start() -> list[str]:
    block = re.search(r"## Quick start\s+```[a-z]*\n(.*?)```", README, re.S)
    assert block, "README has no Quick start code block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_quick_start_has_two_commands_and_ci_runs_the_second():
    commands = quick_start()
    assert len(commands) == 2
    assert "whyte-stack demo" in commands[0]
    assert "ruff check" in commands[1] and "ruff format --check" in commands[1]
    ci_lines = (ROOT / ".ci" / "run").read_text().splitlines()
    assert commands[1] in ci_lines, "CI must run the README's test command as it stands"


def test_readme_names_no_path_of_this_machine():
    for line in README.splitlines():
        assert not re.search(r"(^|\s)/(work|root|home|tmp)/", line), line


def test_the_example_config_names_every_setting_and_loads():
    import tomllib

    from whyte.core.settings import load

    names = list(SETTINGS)
    example = ROOT / "deploy" / "whyte.toml"
    document = tomllib.loads(example.read_text())
    written = {f"{section}.{key}" for section, table in document.items() for key in table}
    assert written == set(names), f"missing {set(names) - written}, unknown {written - set(names)}"
    load(example, environ={})  # every value parses

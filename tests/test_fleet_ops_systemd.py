"""deploy/systemd: every unit parses, and every ExecStart is a real command with real options."""

from __future__ import annotations

import contextlib
import importlib
import io
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "deploy" / "systemd"
PREFIX = "/opt/whyte/venv"  # where the units expect the venv; rewritten to this one for checks
SERVICES = ("whyte-router@", "whyte-ingest@", "whyte-store@", "whyte-trainer@", "whyte-robot@")
SPECIFIERS = {"%i": "site1", "%H": "host1", "%S": "/var/lib"}
ROBOT_SOURCE = "--file /var/lib/whyte/robot1/detections.txt --start now --speed 1"


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """A systemd unit as {section: {key: [values]}} (keys may repeat, e.g. Environment=)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path.name}: {line!r} before any section"
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not key=value: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def exec_argv(command: str) -> list[str]:
    for spec, value in SPECIFIERS.items():
        command = command.replace(spec, value)
    command = command.replace("$WHYTE_ROBOT_SOURCE", ROBOT_SOURCE)
    return [word for word in shlex.split(command) if not word.startswith("$")]


def scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def help_text(argv: list[str]) -> str:
    """`--help` of the command an ExecStart runs (its parser, called in this process)."""
    program = Path(argv[0]).name
    if program == "python":
        assert argv[1] == "-m", argv
        module, func, rest = argv[2], "main", argv[3:]
    else:
        module, func = scripts()[program].split(":")  # e.g. "store.cli:main"
        rest = argv[1:]
    main = getattr(importlib.import_module(module), func)
    sub = [w for w in rest[:1] if not w.startswith("-")]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        code = main([*sub, "--help"])
        assert code in (0, None), f"{argv[:3]} --help exited {code}"
    return out.getvalue()


@pytest.mark.parametrize("name", SERVICES)
def test_service_units_have_the_operations_settings(name):
    unit = parse_unit(UNITS / f"{name}.service")
    service = unit["Service"]
    assert service["Restart"] == ["on-failure"]
    assert service["KillSignal"] == ["SIGINT"]
    assert int(service["TimeoutStopSec"][0]) >= 10
    assert service["User"] == ["whyte"] and service["Group"] == ["whyte"]
    assert service["StateDirectory"][0].startswith("whyte/")
    assert service["EnvironmentFile"][0].lstrip("-").startswith("/etc/whyte/")
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]
    assert all(v.startswith("WHYTE_") for v in service.get("Environment", []))


@pytest.mark.parametrize("name", [*SERVICES, "whyte-retrain@"])
def test_every_execstart_names_a_real_command_and_options(name):
    (command,) = parse_unit(UNITS / f"{name}.service")["Service"]["ExecStart"]
    argv = exec_argv(command)
    assert argv[0].startswith(PREFIX + "/bin/"), argv
    text = help_text(argv)
    for word in argv[1:]:
        if word.startswith("--"):
            assert word in text, f"{name}: {word} is not an option of {argv[:3]}"


def test_the_retrain_timer_starts_the_retrain_service_overnight():
    timer = parse_unit(UNITS / "whyte-retrain@.timer")["Timer"]
    assert timer["Unit"] == ["whyte-retrain@%i.service"]
    assert timer["Persistent"] == ["true"] and timer["OnCalendar"] == ["*-*-* 03:30:00"]
    service = parse_unit(UNITS / "whyte-retrain@.service")["Service"]
    assert service["Type"] == ["oneshot"] and "--publish" in service["ExecStart"][0]
    assert "run-once" in service["ExecStart"][0]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify_accepts_every_instance(tmp_path):
    """The units with the venv prefix rewritten to this interpreter's, one instance each."""
    bindir = Path(sys.executable).parent
    for path in UNITS.glob("*@.*"):
        (tmp_path / path.name).write_text(path.read_text().replace(PREFIX + "/bin", str(bindir)))
    instances = []
    for path in tmp_path.glob("*@.*"):
        instance = tmp_path / path.name.replace("@.", "@site1.")
        instance.symlink_to(path.name)
        instances.append(str(instance))
    done = subprocess.run(
        ["systemd-analyze", "verify", *sorted(instances)],
        capture_output=True,
        text=True,
        timeout=60,
        env={"SYSTEMD_UNIT_PATH": f"{tmp_path}:", "PATH": "/usr/bin:/bin"},
    )
    assert done.returncode == 0 and not done.stderr.strip(), done.stderr + done.stdout
    calendar = subprocess.run(
        ["systemd-analyze", "calendar", "*-*-* 03:30:00"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert calendar.returncode == 0, calendar.stderr

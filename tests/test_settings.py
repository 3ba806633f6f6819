"""The settings loader: file, environment, overrides, and the writer tools use."""

import dataclasses
import json
import os
import subprocess
import sys
import tomllib
from dataclasses import FrozenInstanceError
from pathlib import Path
from zoneinfo import ZoneInfo

import pytest
from hypothesis import given
from hypothesis import strategies as st

from whyte.core.settings import (
    SECTIONS,
    BusSettings,
    ConfigError,
    IngestSettings,
    ModelSettings,
    Settings,
    Site,
    SiteSettings,
    StoreSettings,
    dumps,
    load,
    parse_overrides,
)


def test_a_written_config_loads_back_with_environment_and_overrides_on_top(tmp_path):
    path = tmp_path / "whyte.toml"
    path.write_text(
        dumps(
            {
                "site": {"id": "lab", "bounds": [0.0, 5.0, 0.0, 4.0]},
                "bus": {"connect": ["tcp/127.0.0.1:7447"], "multicast": False},
                "ingest": {"batch_size": 50, "spool_dir": 'a "quoted" dir'},
            },
            header="a test config",
        )
    )
    settings = load(path, environ={"WHYTE_INGEST_BATCH_SIZE": "70"}, overrides={"site.id": "lab2"})
    assert settings.site.bounds == (0.0, 5.0, 0.0, 4.0)
    assert settings.bus.connect == ["tcp/127.0.0.1:7447"]
    assert settings.ingest.spool_dir == 'a "quoted" dir'
    assert settings.ingest.batch_size == 70 and settings.site.id == "lab2"


def test_unknown_sections_and_keys_are_one_clear_error(tmp_path):
    path = tmp_path / "whyte.toml"
    path.write_text(dumps({"sight": {"id": "x"}}))
    with pytest.raises(ConfigError, match=r"unknown section \[sight\]"):
        load(path, environ={})
    path.write_text(dumps({"ingest": {"batch_sise": 5}}))
    with pytest.raises(ConfigError, match=r"unknown setting 'ingest\.batch_sise'"):
        load(path, environ={})
    with pytest.raises(TypeError):
        dumps({"site": {"id": object()}})


def _refusal(path, text: str, **kwargs) -> str:
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load(path, environ=kwargs.get("environ", {}))
    message = str(info.value)
    assert "\n" not in message
    return message


def test_a_typo_key_is_refused_with_the_nearest_name(tmp_path):
    message = _refusal(tmp_path / "typo.toml", '[store]\ndata_dirr = "x"\n')
    assert message.endswith("unknown setting 'store.data_dirr'; did you mean 'store.data_dir'?")
    assert message.startswith(str(tmp_path / "typo.toml"))


def test_an_unknown_section_is_refused_with_the_nearest_section(tmp_path):
    message = _refusal(tmp_path / "typo.toml", '[stroe]\ndata_dir = "x"\n')
    assert "unknown section [stroe]; did you mean [store]?" in message
    message = _refusal(tmp_path / "typo.toml", "[zzz]\nx = 1\n")
    assert "unknown section [zzz] (known: site, bus, router" in message


def test_an_unknown_override_is_refused_with_the_nearest_name():
    with pytest.raises(ConfigError, match=r"did you mean 'ingest\.batch_size'\?"):
        load(environ={}, overrides=parse_overrides(["ingest.batchsize=5"]))


# Run with nothing imported but the settings module: every section is checked all the same.
_EVERY_SECTION = """
import json, sys, tempfile
from pathlib import Path
from whyte.core.settings import SECTIONS, SETTINGS, ConfigError, load

refused = {}
for section in SECTIONS:
    key = next(name for name in SETTINGS if name.startswith(section + ".")).split(".")[1]
    path = Path(tempfile.mkdtemp()) / "typo.toml"
    path.write_text(f"[{section}]\\n{key}x = 1\\n")
    try:
        load(path, environ={})
    except ConfigError as exc:
        refused[section] = str(exc)
path.write_text("[store]\\nqueue = 0\\n")
try:
    load(path, environ={})
except ConfigError as exc:
    refused["store.queue"] = str(exc)
print(json.dumps({"refused": refused, "modules": sorted(sys.modules)}))
"""


def test_every_section_is_checked_with_only_the_settings_module_imported():
    done = subprocess.run(
        [sys.executable, "-c", _EVERY_SECTION], capture_output=True, text=True, check=True
    )
    report = json.loads(done.stdout)
    assert set(report["refused"]) == {*SECTIONS, "store.queue"}
    for section, message in report["refused"].items():
        if section != "store.queue":
            assert f"unknown setting '{section}." in message and "did you mean" in message
    assert "store.queue must be a positive integer, got 0" in report["refused"]["store.queue"]
    heavy = ("whyte.ingest", "whyte.store", "whyte.trainer", "sklearn", "scipy", "numpy", "zenoh")
    loaded = [m for m in report["modules"] if m.split(".")[0] in heavy or m.startswith(heavy)]
    assert not loaded, loaded


def test_defaults_then_file_then_environment_then_overrides(tmp_path):
    path = tmp_path / "whyte.toml"
    path.write_text(dumps({"store": {"queue": 10, "progress_s": 3.0}}))
    env = {"WHYTE_STORE_QUEUE": "20", "WHYTE_STORE_PROGRESS_S": "4"}
    flags = parse_overrides(["store.queue=30"])
    assert load(environ={}).store.queue == 512
    assert load(path, environ={}).store.queue == 10
    assert load(path, environ=env).store.queue == 20
    settings = load(path, environ=env, overrides=flags)
    assert settings.store.queue == 30 and settings.store.progress_s == 4.0
    assert load(environ=env, overrides=flags).store.queue == 30


@pytest.mark.parametrize(
    "name, value, words",
    [
        ("store.queue", "0", "must be a positive integer, got 0"),
        ("store.sync_every_records", "-1", "must be a positive integer, got -1"),
        ("store.sync_every_bytes", "0", "must be a positive integer"),
        ("ingest.queue", "-5", "must be a positive integer"),
        ("ingest.batch_size", "1.5", "expected an integer"),
        ("ingest.retransmit_s", "0", "must be a positive number"),
        ("ingest.max_past_s", "nan", "expected a finite number"),
        ("store.fsync", "maybe", "expected true or false"),
        ("site.id", "..", "must be one key segment"),
        ("site.id", ".", "must be one key segment"),
        ("site.id", "a/b", "must be one key segment"),
        ("site.id", "x" * 129, "at most 128 characters"),
        ("ingest.robot", "..", "must be one key segment"),
        ("trainer.area", "", "must be one key segment"),
        ("query.area", "a*", "must be one key segment"),
        ("store.ident", "..", "must be one key segment"),
        ("site.tz", "Mars/Olympus", "unknown time zone"),
        ("site.bounds", "[0, 1, 5, 2]", "min < max"),
        ("site.closed", "19-07", "HH:MM-HH:MM"),
        ("bus.mode", "router", "must be one of 'client', 'peer'"),
        ("bus.connect", "127.0.0.1:7447", "zenoh endpoints"),
        ("router.listen", '["tcp/127.0.0.1:7447", 5]', "zenoh endpoints"),
        ("store.data_dir", " ", "must be a path"),
        ("trainer.retrain_hour", "24", "0-23 or -1"),
        ("trainer.publish_if", "better", "must be one of"),
        ("trainer.source", "nfs", "must be one of 'bus', 'local'"),
        ("trainer.days", "0", "must be a positive integer"),
        ("model.clusters", "-1", "must be >= 0"),
        ("model.init", "random", "must be one of"),
        ("model.seed", "-3", "must be >= 0"),
        ("query.step", "-15m", "bad duration"),
        ("query.timeout", "0", "must be a positive number"),
    ],
)
def test_values_that_make_no_sense_are_refused_in_one_line(name, value, words):
    env = f"WHYTE_{name.upper().replace('.', '_')}"
    for kwargs, origin in (
        ({"overrides": {name: value}}, "command line: "),
        ({"environ": {env: value}}, f"environment {env}: "),
    ):
        with pytest.raises(ConfigError) as info:
            load(**{"environ": {}, **kwargs})
        message = str(info.value)
        assert message.startswith(f"{origin}{name} ") and words in message, message
        assert "\n" not in message


def test_sensible_edge_values_are_accepted():
    config = load(
        environ={},
        overrides={
            "trainer.retrain_hour": "0",
            "store.close_grace_s": "0",
            "store.sync_every_s": "0",
            "ingest.ack_timeout_s": "-1",  # wait forever
            "model.clusters": "0",  # choose on held-out days
            "site.closed": "19:00-07:00",
            "site.id": "lincoln.uk",
            "bus.connect": "tcp/10.0.0.1:7447,tls/[::1]:7448",
        },
    )
    assert config.bus.connect == ["tcp/10.0.0.1:7447", "tls/[::1]:7448"]
    assert config.ingest.ack_timeout_s == -1.0 and config.site.id == "lincoln.uk"
    assert config.site.closed_hours == (19.0, 7.0)


def test_rules_across_a_section_and_direct_construction_are_checked():
    with pytest.raises(ConfigError, match=r"settings \[model\]: min_period_s .* max_period_s"):
        load(environ={}, overrides={"model.min_period_s": "2e6"})
    with pytest.raises(ValueError, match="queue must be a positive integer"):
        StoreSettings(queue=0)


def test_variables_that_name_no_setting_are_left_alone():
    config = load(environ={"WHYTE_ROUTER_ARGS": "--connect tcp/10.0.2.1:7447", "WHYTE_CHAOS": "1"})
    assert config.router.listen == ["tcp/127.0.0.1:7447"]


TYPO = '[store]\ndata_dirr = "x"\n'


@pytest.mark.parametrize(
    "argv, env, words",
    [
        (["whyte.store", "ls", "--set", "store.queue=0"], {}, "store.queue must be a positive"),
        (
            ["whyte.store", "verify", "--set", "store.sync_every_records=-1"],
            {},
            "store.sync_every_records must be a positive integer, got -1",
        ),
        (["whyte.store", "ls", "--site", ".."], {}, "command line: site.id must be"),
        (["whyte.store", "ls"], {"WHYTE_SITE_ID": ".."}, "WHYTE_SITE_ID: site.id must be"),
        (["whyte.ingest", "serve", "--config", "typo.toml"], {}, "did you mean 'store.data_dir'"),
        (["whyte.ingest", "publish", "--sim", "--robot", ".."], {}, "ingest.robot must be"),
        (["whyte.query", "--site", "..", "info"], {}, "command line: site.id must be"),
        (["whyte.query", "status", "--site", "."], {}, "command line: site.id must be"),
        (["whyte.trainer", "fit", "x.txt", "--out", "m", "--tz", "Mars"], {}, "site.tz is"),
        (["whyte.deploy.router", "--config", "typo.toml"], {}, "did you mean"),
        (["whyte.trainer", "run-once", "--config", "typo.toml"], {}, "did you mean"),
    ],
)
def test_commands_refuse_bad_settings_in_one_line_with_exit_2(tmp_path, argv, env, words):
    (tmp_path / "typo.toml").write_text(TYPO)
    (tmp_path / "data").mkdir()  # store.data_dir's default: only the setting can be wrong
    clean = {k: v for k, v in os.environ.items() if not k.startswith("WHYTE_")}
    done = subprocess.run(
        [sys.executable, "-m", *argv],
        cwd=tmp_path,
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert words in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr


# -- typed settings: sections as attributes, the site resolved, each rule in one place --------


def test_load_returns_typed_sections_and_the_site_resolved(tmp_path):
    path = tmp_path / "whyte.toml"
    path.write_text(
        dumps({"site": {"id": "lincoln", "tz": "Europe/London", "closed": "22:00-06:30"}})
    )
    settings = load(path, environ={"WHYTE_STORE_DATA_DIR": "/srv/data"})
    assert isinstance(settings, Settings) and settings.source == str(path)
    assert isinstance(settings.store, StoreSettings) and settings.store.data_dir == "/srv/data"
    assert isinstance(settings.model, ModelSettings) and settings.model.clusters == 3
    site = settings.site
    assert isinstance(site, Site) and site.id == "lincoln"
    assert site.zone == ZoneInfo("Europe/London") and isinstance(site.zone, ZoneInfo)
    assert site.bounds == SiteSettings().bounds and site.closed_hours == (22.0, 6.5)
    assert site.keys_dir == Path("keys") and site.signed is True
    assert load(environ={}).site.closed_hours is None
    assert [f.name for f in dataclasses.fields(Settings)] == [*SECTIONS, "source"]
    with pytest.raises(FrozenInstanceError):
        settings.store = StoreSettings()  # type: ignore[misc]
    with pytest.raises(FrozenInstanceError):
        site.id = "x"  # type: ignore[misc]


ZONE_WORDS = (
    "site.tz is invalid: unknown time zone 'Mars/Olympus': expected an IANA name such as "
    "'Europe/London' or 'UTC'"
)


@pytest.mark.parametrize(
    "name, value, words",
    [
        ("site.tz", "Mars/Olympus", ZONE_WORDS),
        ("site.id", "a/b", "site.id must be one key segment"),
        ("bus.max_message_bytes", "1000", "bus.max_message_bytes must be at least 65536, got 1000"),
    ],
)
def test_each_rule_has_one_wording_from_file_environment_and_flags(tmp_path, name, value, words):
    section, key = name.split(".")
    path = tmp_path / "whyte.toml"
    path.write_text(dumps({section: {key: value}}))
    env = f"WHYTE_{name.upper().replace('.', '_')}"
    messages = []
    for kwargs in ({"path": path}, {"environ": {env: value}}, {"overrides": {name: value}}):
        with pytest.raises(ConfigError) as info:
            load(**{"environ": {}, **kwargs})
        messages.append(str(info.value).split(": ", 1)[1])  # less the origin
    assert messages == [messages[0]] * 3 and messages[0].startswith(words), messages


def test_a_zone_is_refused_in_the_same_words_wherever_it_is_read():
    from whyte.core.timeparse import site_zone

    with pytest.raises(ValueError) as info:
        site_zone("Mars/Olympus")  # what whyte-query --tz and snapshots' zones go through
    assert ZONE_WORDS.endswith(str(info.value))


def test_a_rule_across_sections_is_checked_once_in_the_settings():
    too_big = {"ingest.max_bytes": str(1 << 20), "bus.max_message_bytes": str(1 << 19)}
    words = r"settings: ingest\.max_bytes \(1048576\) must not exceed bus\.max_message_bytes"
    with pytest.raises(ConfigError, match=words):
        load(environ={}, overrides=too_big)
    fine = load(environ={})
    with pytest.raises(ConfigError, match=words):
        dataclasses.replace(
            fine,
            bus=BusSettings(max_message_bytes=1 << 19),
            ingest=IngestSettings(max_bytes=1 << 20),
        )


def test_fit_options_take_their_defaults_from_the_model_section():
    from whyte.trainer.fit import FitOptions

    model, options = ModelSettings(), FitOptions()
    for f in dataclasses.fields(ModelSettings):
        expected = getattr(model, f.name)
        if f.name == "clusters":
            expected = expected or None  # 0 = choose on held-out days
        assert getattr(options, f.name) == expected, f.name


@given(st.text())
def test_written_strings_read_back_through_tomllib_and_load(tmp_path_factory, text):
    document = dumps({"ingest": {"spool_dir": text, "frame": "map"}, "bus": {"connect": [text]}})
    assert tomllib.loads(document) == {
        "ingest": {"spool_dir": text, "frame": "map"},
        "bus": {"connect": [text]},
    }
    if text.strip():
        path = tmp_path_factory.mktemp("toml") / "whyte.toml"
        path.write_text(dumps({"ingest": {"spool_dir": text}}), encoding="utf-8")
        assert load(path, environ={}).ingest.spool_dir == text


def test_characters_outside_the_basic_plane_and_controls_are_valid_toml():
    text = 'smile \U0001f600, tab\t, nul\x00, del\x7f, quote " and \\'
    assert tomllib.loads(dumps({"ingest": {"frame": text}}))["ingest"]["frame"] == text
    assert "\\ud83d" not in dumps({"ingest": {"frame": text}})  # JSON's escape is not TOML
    with pytest.raises(ValueError, match="lone surrogate"):
        dumps({"ingest": {"frame": "\ud83d"}})

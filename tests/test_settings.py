"""The settings loader: file, environment, overrides, and the writer tools use."""

import pytest

import whyte.ingest.settings  # noqa: F401  (registers ingest.*)
from whyte.query.core.settings import ConfigError, dumps, load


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
    config = load(path, environ={"WHYTE_INGEST_BATCH_SIZE": "70"}, overrides={"site.id": "lab2"})
    assert config["site.bounds"] == (0.0, 5.0, 0.0, 4.0)
    assert config["bus.connect"] == ["tcp/127.0.0.1:7447"]
    assert config["ingest.spool_dir"] == 'a "quoted" dir'
    assert config["ingest.batch_size"] == 70 and config["site.id"] == "lab2"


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

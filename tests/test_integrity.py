"""Integrity, round two, without the bus (issue 18; docs/attacks.md): keys, versions and the
archive; the attacks over the bus are in tests/test_bus_integrity.py, closed days in
tests/test_store_damage.py, hostile files in tests/test_hostile_files.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_trainer_run_once import closed_shards

from whyte.core import signing
from whyte.core.processes import free_port, start_logged, stop, wait_until
from whyte.core.settings import ConfigError, load
from whyte.core.signing import SignatureError, Signer, Verifier
from whyte.query import snapshot
from whyte.query.floor import VersionFloor
from whyte.trainer.serve import ArchiveError, SnapshotArchive

REPO = Path(__file__).resolve().parents[1]
ACKS = "whyte/s1/acks/robot1"


def signer(directory: Path, role: str) -> Signer:
    return Signer(signing.ensure_key(directory, "s1", role)[0], role)


# -- 1. retired keys ------------------------------------------------------------------------
def test_a_retired_store_key_stops_verifying_acks_in_a_verifier_that_cached_it(tmp_path):
    old = signer(tmp_path, "store")
    robot = Verifier(tmp_path, "store")  # a robot's verifier, running since before
    robot.check(ACKS, b"ack", old.attachment(ACKS, b"ack"))
    old_id, _ = signing.rotate_key(tmp_path, "s1", "store")
    robot.check(ACKS, b"ack", old.attachment(ACKS, b"ack"))  # rotated, not yet retired
    (tmp_path / f"s1.store.{old_id.hex()}.pub").unlink()
    with pytest.raises(SignatureError, match=r"unknown key \w+ \(retired"):
        robot.check(ACKS, b"ack2", old.attachment(ACKS, b"ack2"))
    robot.check(ACKS, b"ack", signer(tmp_path, "store").attachment(ACKS, b"ack"))


# -- 2. versions never go back, the archive is never rewritten ----------------------------
def run_once_config(tmp_path: Path) -> Path:
    config = tmp_path / "whyte.toml"
    config.write_text(
        f'[site]\nkeys_dir = "{tmp_path / "keys"}"\n'
        '[bus]\nmode = "peer"\nconnect = []\n'  # published to nobody: the archive is the point
        f'[store]\ndata_dir = "{tmp_path / "data"}"\n'
        f'[trainer]\nsource = "local"\nsnapshot_dir = "{tmp_path / "snap"}"\n'
        'publish_if = "always"\n[model]\nmax_periods = 1\n'
    )
    return config


def test_after_a_key_retirement_the_next_version_is_above_every_archived_one(tmp_path):
    closed_shards(tmp_path / "data", 2)
    config = run_once_config(tmp_path)
    archive = SnapshotArchive.from_settings(load(config, environ={}))
    for version in (1, 2):
        archive.save(version, snapshot.dumps(_model(), version))
    with pytest.raises(ArchiveError, match="never rewritten"):
        archive.save(1, snapshot.dumps(_model(), 1))
    old_id, _ = signing.rotate_key(tmp_path / "keys", "site1", "trainer")
    (tmp_path / "keys" / f"site1.trainer.{old_id.hex()}.pub").unlink()  # retire-key
    v1 = (archive.directory / "v000001.whyte").read_bytes()
    done = subprocess.run(
        [sys.executable, "-m", "whyte.trainer", "run-once", "--config", str(config), "--publish"],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["version"] == 3
    assert archive.versions() == [1, 2, 3]
    assert (archive.directory / "v000001.whyte").read_bytes() == v1  # not overwritten
    assert archive.latest()[0] == 3  # signed by the new key


def _model():
    from query_helpers import handmade_model

    return handmade_model()


# -- 3. the floor on disk -------------------------------------------------------------------
def test_the_version_floor_survives_a_restart_and_refuses_a_hostile_file(tmp_path):
    path = tmp_path / "state" / "s1.router.versions.json"
    floor = VersionFloor(path)
    assert floor.admits("k", 1)
    floor.raise_to("k", 5)
    floor.raise_to("k", 3)  # never lowered
    again = VersionFloor(path)
    assert again.floor("k") == 5 and again.admits("k", 5) and not again.admits("k", 4)
    for hostile in ("[" * 100_000, '{"schema": "whyte/floor/1", "versions": {"k": -1}}', "{"):
        path.write_text(hostile)
        with pytest.raises(ConfigError):
            VersionFloor(path)


# -- 4. the keys directory's modes ----------------------------------------------------------
def router(config: Path) -> subprocess.Popen:
    argv = ["-m", "whyte.deploy.router", "--config", str(config)]
    argv += ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    return start_logged([sys.executable, *argv], config.with_suffix(".log"), cwd=REPO)


def keys_config(tmp_path: Path, *extra: str) -> Path:
    config = tmp_path / "whyte.toml"
    config.write_text("\n".join([f'[site]\nkeys_dir = "{tmp_path / "keys"}"', *extra]) + "\n")
    return config


@pytest.mark.parametrize("planted", ["directory", "file"])
def test_a_keys_directory_others_can_write_is_refused_at_start(tmp_path, planted):
    keys_dir = tmp_path / "keys"
    signing.ensure_key(keys_dir, "site1", "store")
    if planted == "directory":
        keys_dir.chmod(0o777)
    else:  # another user's key file, dropped where the store's ack key is looked for
        (keys_dir / "site1.store.0000000000000000.pub").write_text("x\n")
        (keys_dir / "site1.store.0000000000000000.pub").chmod(0o666)
    proc = router(keys_config(tmp_path))
    assert proc.wait(30) == 2
    lines = _log(tmp_path)
    assert len(lines) == 1 and "writable by group or others" in lines[0], lines
    assert "site.strict_key_modes" in lines[0]
    with pytest.raises(ConfigError, match="writable by group or others"):
        Verifier.for_site(load(keys_config(tmp_path), environ={}).site, "store")


def test_strict_key_modes_off_starts_anyway(tmp_path):
    signing.ensure_key(tmp_path / "keys", "site1", "trainer")
    (tmp_path / "keys").chmod(0o777)
    proc = router(keys_config(tmp_path, "strict_key_modes = false"))
    try:
        wait_until(lambda: "listening on" in "\n".join(_log(tmp_path)), 30, "the router")
    finally:
        stop(proc, 10)


def _log(tmp_path: Path) -> list[str]:
    return (tmp_path / "whyte.log").read_text().strip().splitlines()


class Recorder:
    """Stands in for the trainer's zenoh publisher."""

    def __init__(self) -> None:
        self.puts: list[bytes] = []

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        self.puts.append(payload)


def test_a_restarted_trainer_never_republishes_below_its_newest_archived_version(tmp_path, capsys):
    from whyte.trainer.serve import republish_latest

    keys_dir = tmp_path / "keys"
    old = signer(keys_dir, "trainer")
    archive = SnapshotArchive(tmp_path / "snap", "main", "whyte/s1/models/main", old)
    archive.verifier = Verifier(keys_dir, "trainer")
    archive.save(1, snapshot.dumps(_model(), 1))
    old_id, _ = signing.rotate_key(keys_dir, "s1", "trainer")
    archive.signer = signer(keys_dir, "trainer")
    archive.save(2, snapshot.dumps(_model(), 2))  # then the new key signs v1's successor
    (archive.directory / "v000002.whyte.sig").write_bytes(old.attachment(archive.key_expr, b"x"))
    publisher = Recorder()
    republish_latest(archive.latest(), archive, publisher)  # v1 verifies (old key), v2 not
    assert publisher.puts == [] and "not republishing v1: v2 is archived" in capsys.readouterr().err
    (keys_dir / f"s1.trainer.{old_id.hex()}.pub").unlink()
    assert archive.latest() is None and archive.next_version() == 3

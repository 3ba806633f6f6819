"""Signatures, key files, the robot's ack bounds, and one clear line for each hostile input
(no zenoh here; the attacks over the bus are in tests/test_bus_trust.py)."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from query_helpers import handmade_model, with_version

from whyte.core import signing
from whyte.core.bus import zenoh_error_text
from whyte.core.settings import ConfigError, load
from whyte.core.signing import SignatureError, Signer, Verifier
from whyte.deploy.fleet.cli import main as fleet_main
from whyte.deploy.router import exposure, is_loopback, router_config
from whyte.formats import wire
from whyte.ingest.publisher import Publisher, PublisherSettings
from whyte.ingest.spool import Spool
from whyte.query import snapshot

REPO = Path(__file__).resolve().parents[1]
KEY = "whyte/s1/models/main"


def signer(directory: Path, site: str = "s1", role: str = "trainer") -> Signer:
    return Signer(signing.ensure_key(directory, site, role)[0], role)


def test_keys_are_made_once_private_0600_and_reused(tmp_path):
    private, made = signing.ensure_key(tmp_path / "k", "s1", "store")
    again, made_again = signing.ensure_key(tmp_path / "k", "s1", "store")
    assert made and not made_again
    assert signing.key_id(private.public_key()) == signing.key_id(again.public_key())
    path = signing.private_path(tmp_path / "k", "s1", "store")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "k").stat().st_mode) == 0o700
    path.chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        signing.load_private(path)


def test_a_signature_binds_payload_key_and_role(tmp_path):
    sig = signer(tmp_path).attachment(KEY, b"model")
    verifier = Verifier(tmp_path, "trainer")
    verifier.check(KEY, b"model", sig)
    with pytest.raises(SignatureError, match="bad signature"):
        verifier.check(KEY, b"model!", sig)
    with pytest.raises(SignatureError, match="bad signature"):
        verifier.check("whyte/s1/models/other", b"model", sig)
    with pytest.raises(SignatureError, match="unknown key"):  # site s2 has its own trainer key
        verifier.check("whyte/s2/models/main", b"model", sig)
    with pytest.raises(SignatureError, match="unknown key"):  # a store key signs no model
        Verifier(tmp_path, "store").check(KEY, b"model", sig)
    for bad, reason in ((None, "unsigned"), (b"\xc1", "not valid msgpack"), (b"x" * 300, "bytes")):
        with pytest.raises(SignatureError, match=reason):
            verifier.check(KEY, b"model", bad)
    Verifier(tmp_path, "trainer", required=False).check(KEY, b"model", None)  # plain mode


def test_rotation_keeps_the_old_key_verifying_until_it_is_retired(tmp_path):
    old_sig = signer(tmp_path).attachment(KEY, b"m")
    old_id, new_id = signing.rotate_key(tmp_path, "s1", "trainer")
    assert old_id != new_id
    verifier = Verifier(tmp_path, "trainer")
    verifier.check(KEY, b"m", old_sig)
    verifier.check(KEY, b"m", signer(tmp_path).attachment(KEY, b"m"))  # the new key
    (tmp_path / f"s1.trainer.{old_id.hex()}.pub").unlink()
    with pytest.raises(SignatureError, match="unknown key"):
        Verifier(tmp_path, "trainer").check(KEY, b"m", old_sig)


def test_a_robot_trims_only_on_signed_acks_and_never_beyond_what_it_sent(tmp_path):
    spool = Spool(tmp_path / "spool")
    store_key = signer(tmp_path / "keys", role="store")
    spool.begin_source("test", 0.0)
    for seq in range(4):
        spool.append(seq, "detections", b"x" * 10)
    lines: list[str] = []
    publisher = Publisher(
        None,
        "s1",
        "r1",
        spool,
        PublisherSettings(),
        lines.append,
        Verifier(tmp_path / "keys", "store"),
    )
    for item in list(spool.pending.values())[:2]:  # seqs 0 and 1 are on the bus, 2 and 3 not yet
        publisher.note_sent(item, 0.0)
    key = "whyte/s1/acks/r1"
    huge = wire.encode(wire.Ack(site="s1", robot="r1", stored_through=10**12, stored=[3]))
    publisher.receive_ack(huge, None)  # forged: unsigned
    publisher.handle_acks()
    assert (publisher.counters.acks_forged, len(spool.pending)) == (1, 4)
    assert "nothing trimmed" in lines[-1]
    publisher.receive_ack(huge, store_key.attachment(key, huge))  # signed, but beyond what was sent
    publisher.handle_acks()
    assert sorted(spool.pending) == [2, 3] and publisher.counters.acks_beyond_sent == 1
    spool.close()


def test_snapshot_versions_are_bounded_on_load():
    data = snapshot.dumps(handmade_model(), 3)
    for version in (-5, 2**62):
        with pytest.raises(snapshot.SnapshotError, match="version must be an integer"):
            snapshot.loads(with_version(data, version))
    with pytest.raises(ValueError, match="version must be an integer"):
        snapshot.dumps(handmade_model(), -5)


# -- the router's exposure ---------------------------------------------------------------------
def test_loopback_endpoints_and_what_an_exposed_router_needs():
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tls/[::1]:7447#iface=lo")
    assert is_loopback("tcp/localhost:7447")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tcp/router.example:7447")
    plain = router_config(["tcp/127.0.0.1:7447"])
    assert exposure(["tcp/127.0.0.1:7447"], plain) is None
    assert "without TLS" in exposure(["tcp/10.0.0.2:7447"], plain)
    assert "without authentication" in exposure(["tls/10.0.0.2:7447"], plain)
    assert "tcp/[::]:7447" in exposure([], router_config([]))  # zenoh's default: everywhere
    plain.insert_json5("transport/link/tls/enable_mtls", "true")
    assert exposure(["tls/10.0.0.2:7447"], plain) is None


def test_every_session_bounds_the_messages_zenoh_reassembles():
    conf = router_config(["tcp/127.0.0.1:7447"], max_message_bytes=1 << 20)
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == 1 << 20
    with pytest.raises(ConfigError, match=r"bus\.max_message_bytes must be at least 65536"):
        load(environ={}, overrides={"bus.max_message_bytes": "10"})


def test_zenoh_errors_lose_their_rust_source_path():
    text = (
        "NoMatchingKey at /root/.cargo/git/checkouts/zenoh-9c/cc83980/zenoh/src/api/config.rs:98."
    )
    assert zenoh_error_text(Exception(text)) == "NoMatchingKey"


# -- one clear line, exit 2 (or the right behaviour) ------------------------------------------
def _run(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-W", "error", *argv],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)},
    )


@pytest.fixture
def robot_config(tmp_path) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(
        f'[site]\nid = "s1"\nkeys_dir = "{tmp_path / "keys"}"\n'
        '[bus]\nconnect = ["tcp/127.0.0.1:9"]\n'
        f'[ingest]\nspool_dir = "{tmp_path / "spool"}"\n'
    )
    return path


def test_a_robot_whose_source_is_empty_publishes_nothing_and_exits_0(robot_config, tmp_path):
    # the simulator started on a Saturday: one day with no detections and no watched span
    done = _run(
        "-m", "whyte.ingest", "publish", "--config", str(robot_config), "--robot", "robot1",
        "--sim", "--robots", "1", "--days", "1", "--start", "2026-12-12T00:00:00", cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "nothing to publish" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (bytes(range(256)) * 4, "not a text file"),
        (b"", "no detections"),
        (b"1 2 3\na b c\n", "not a number"),
    ],
)
def test_a_bad_file_to_publish_is_named_in_one_line(robot_config, tmp_path, content, message):
    bad = tmp_path / "bad.txt"
    bad.write_bytes(content)
    done = _run(
        "-m", "whyte.ingest", "publish", "--config", str(robot_config), "--robot", "robot1",
        "--file", str(bad), cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and str(bad) in done.stderr and message in done.stderr


def test_a_binary_inventory_is_one_line(tmp_path, capsys):
    binary = tmp_path / "inv.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    assert fleet_main(["check", "--inventory", str(binary)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not UTF-8 text" in err


def test_refusals_into_a_closed_pipe_end_quietly(tmp_path):
    log = tmp_path / "router.out"
    line = (
        "TRACE x: z on CertCommonName(r{0})+Username(r{0})+z is unauthorized to Put (ingress) on k"
    )
    log.write_text("\n".join(line.format(i) for i in range(20_000)) + "\n")
    done = subprocess.run(
        f"{sys.executable} -m whyte.deploy.fleet.cli refusals --log {log} | head -n 2",
        shell=True,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)},
    )
    assert len(done.stdout.splitlines()) == 2
    assert done.stderr == "", done.stderr


# -- the fleet's signing keys ------------------------------------------------------------------
def test_fleet_keys_are_generated_distributed_rotated_and_retired(tmp_path, capsys):
    example = REPO / "deploy" / "fleet.example.toml"
    out = tmp_path / "fleet"
    assert fleet_main(["generate", "--inventory", str(example), "--out", str(out)]) == 0
    site = "lincoln"
    services = out / site / "services"
    store = next(p for p in services.iterdir() if (p / "keys" / f"{site}.store.key").exists())
    trainer = next(p for p in services.iterdir() if (p / "keys" / f"{site}.trainer.key").exists())
    robot = next((out / site / "robots").iterdir())
    assert not list((robot / "keys").glob("*.key"))  # robots hold public keys only
    assert (robot / "keys" / f"{site}.store.pub").exists()
    assert stat.S_IMODE((store / "keys" / f"{site}.store.key").stat().st_mode) == 0o600
    toml = (robot / "whyte.toml").read_text()
    assert f'keys_dir = "{robot / "keys"}"' in toml and "max_message_bytes" in toml
    old = signer(store / "keys", site, "store").attachment(f"whyte/{site}/acks/r", b"a")
    capsys.readouterr()
    rotate = ["--inventory", str(example), "--out", str(out), "--site", site, "--role", "store"]
    assert fleet_main(["rotate-key", *rotate]) == 0
    old_id = capsys.readouterr().err.split("the old key ")[1].split()[0]
    Verifier(robot / "keys", "store").check(f"whyte/{site}/acks/r", b"a", old)  # still accepted
    assert fleet_main(["retire-key", *rotate, "--key-id", old_id]) == 0
    with pytest.raises(SignatureError, match="unknown key"):
        Verifier(robot / "keys", "store").check(f"whyte/{site}/acks/r", b"a", old)
    assert trainer.exists()


def test_the_trainer_takes_back_only_archived_snapshots_whose_signature_verifies(tmp_path):
    from whyte.trainer.serve import SnapshotArchive

    keys_dir = tmp_path / "keys"
    archive = SnapshotArchive(
        tmp_path / "snapshots", "main", KEY, signer(keys_dir), Verifier(keys_dir, "trainer")
    )
    v1 = snapshot.dumps(handmade_model(), 1)
    path = archive.save(1, v1)
    Verifier(keys_dir, "trainer").check(KEY, v1, (path.parent / "v000001.whyte.sig").read_bytes())
    (archive.directory / "v000099.whyte").write_bytes(snapshot.dumps(handmade_model(), 99))
    forged = snapshot.dumps(handmade_model(), 98)
    (archive.directory / "v000098.whyte").write_bytes(forged)
    stranger = signer(tmp_path / "stranger")
    (archive.directory / "v000098.whyte.sig").write_bytes(stranger.attachment(KEY, forged))
    assert archive.latest() == (1, v1)


def test_the_status_table_says_insecure_and_counts_forgeries():
    from whyte.query.status import status_rows

    rows = status_rows(
        {
            "whyte/s1/status/router/r": {
                "process": "router",
                "insecure": True,
                "models_forged": 2,
                "model_deletes_refused": 1,
            },
            "whyte/s1/status/robot/robot1": {"process": "robot", "acks_forged": 6},
        }
    )
    notes = {row["process"]: row["note"] for row in rows}
    assert notes["router"].startswith("INSECURE") and "3 forged" in notes["router"]
    assert notes["robot"] == "6 forged acks refused"

"""The generated fleet security, proven with real processes over loopback.

Three sites in a mesh (site1, site2, site3; site3 shares its detections with
site2), one Python router per site loaded with the generated router config
(TLS + mTLS, user/password dictionary, access control), and probe processes
(`tests/fleet_probe.py`) or the real whyte processes using the generated
client configs. Routers run with ``RUST_LOG=...access_control=trace`` so that
every refusal is visible in their log.
"""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.bus_stack import (
    REPO,
    START,
    START_T,
    Proc,
    assert_exactly_once,
    free_port,
    stored_detections,
    wait_until,
)
from tests.query_helpers import handmade_model
from whyte.deploy.fleet.cli import acl_decisions
from whyte.deploy.fleet.cli import main as fleet_main
from whyte.query import snapshot

pytestmark = pytest.mark.bus

ACL_LOG = "zenoh::net::routing::interceptor::access_control=trace"
PROBE = str(REPO / "tests" / "fleet_probe.py")
# a declaration must lie inside a grant: ingest may subscribe to these, not whyte/site1/robots/**
RAW1 = ("whyte/site1/robots/*/detections", "whyte/site1/robots/*/coverage")


def inventory(ports: dict[str, int]) -> str:
    return f"""
[fleet]
name = "test"
topology = "mesh"

[[site]]
id = "site1"
router = "127.0.0.1:{ports["site1"]}"
tz = "UTC"
robots = ["robot1", "robot2"]
service = [{{name = "s1-store", role = "store"}}, {{name = "s1-ingest", role = "ingest"}},
           {{name = "s1-trainer", role = "trainer"}}, {{name = "s1-user", role = "query"}}]

[[site]]
id = "site2"
router = "127.0.0.1:{ports["site2"]}"
tz = "UTC"
robots = ["s2-r1"]
service = [{{name = "s2-store", role = "store"}}, {{name = "s2-user", role = "query"}}]

[[site]]
id = "site3"
router = "127.0.0.1:{ports["site3"]}"
tz = "UTC"
robots = ["s3-r1"]
share_detections_with = ["site2"]
service = [{{name = "s3-ingest", role = "ingest"}}]
"""


class Fleet:
    """Generated configs in `root/out`, site routers as processes, probes on demand."""

    def __init__(self, root: Path, make_inventory=None) -> None:
        self.root = root
        self.ports = {s: free_port() for s in ("site1", "site2", "site3")}
        (root / "fleet.toml").write_text((make_inventory or inventory)(self.ports))
        self.out = root / "out"
        assert (
            fleet_main(
                ["generate", "--inventory", str(root / "fleet.toml"), "--out", str(self.out)]
            )
            == 0
        )
        self.env = {
            k: v
            for k, v in __import__("os").environ.items()
            if not k.startswith("WHYTE_") and k != "RUST_LOG"
        }
        self.env.update(PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        self.procs: dict[str, Proc] = {}
        self._n = 0

    def bundle(self, site: str, name: str) -> Path:
        kind = "robots" if name.startswith(("robot", "s2-r", "s3-r")) else "services"
        return self.out / site / kind / name

    def config(self, site: str, name: str) -> str:
        return str(self.bundle(site, name) / "zenoh.json5")

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Proc:
        self._n += 1
        proc = Proc(
            name, [sys.executable, *argv], self.root / f"{name}.{self._n}.log", env or self.env
        )
        self.procs[f"{name}.{self._n}"] = proc
        return proc

    def router(self, site: str, config: Path | None = None) -> Proc:
        env = {**self.env, "RUST_LOG": ACL_LOG}
        argv = [
            "-m",
            "whyte.deploy.router",
            "--config",
            str(self.out / site / "router" / "whyte.toml"),
        ]
        if config is not None:
            argv += ["--zenoh-config", str(config)]
        proc = self.start(f"router-{site}", argv, env)
        wait_until(
            lambda: "listening on" in proc.log() or not proc.alive(),
            20,
            f"router {site} to listen",
            proc.log,
        )
        assert proc.alive(), proc.log()
        return proc

    def probe(self, config: str, *args: str, timeout: float = 20.0) -> tuple[int, str]:
        done = subprocess.run(
            [sys.executable, PROBE, config, *args],
            cwd=REPO,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        return done.returncode, done.stdout + done.stderr

    def listen(self, config: str, *keys: str) -> tuple[Proc, Path]:
        self._n += 1
        out = self.root / f"received.{self._n}"
        out.touch()
        proc = self.start("listen", [PROBE, config, "listen", "--out", str(out), *keys])
        wait_until(lambda: "ready" in proc.log() or not proc.alive(), 20, "a listener", proc.log)
        assert proc.alive(), proc.log()
        return proc, out

    def close(self) -> None:
        for proc in self.procs.values():
            proc.close()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    f = Fleet(tmp_path_factory.mktemp("fleet"))
    try:
        f.routers = {s: f.router(s) for s in ("site1", "site2", "site3")}
        yield f
    finally:
        f.close()


def received(path: Path) -> list[str]:
    return [line.split()[1] for line in path.read_text().splitlines()]


def snapshot_file(root: Path, version: int, **meta: str) -> Path:
    path = root / f"model-v{version}.snapshot"
    path.write_bytes(snapshot.dumps(handmade_model(), version, **meta))
    return path


def expected_two_days(robots: list[str]) -> dict[str, np.ndarray]:
    """What the publishers below send: two simulated days of 2 robots (seed 7)."""
    from whyte.ingest.publisher import sim_source

    out = {}
    for robot in robots:
        src = sim_source(robot, len(robots), 2.0, 7, 9000.0, START_T, "UTC")
        out[robot] = np.column_stack([src.t, src.x, src.y])
    return out


def refusals(fleet: Fleet, site: str) -> list[str]:
    """The ACL refusals the site's router logged so far ("identity: Put (ingress) on key")."""
    return acl_decisions(fleet.routers[site].log().splitlines())


def put_until_received(
    fleet: Fleet, config: str, key: str, out: Path, *extra: str, timeout: float = 15.0
) -> None:
    """Repeat a put until the listener has it (declarations take a moment to propagate)."""

    def attempt() -> bool:
        rc, text = fleet.probe(config, "put", key, *extra)
        assert rc == 0, text
        return key in received(out)

    wait_until(attempt, timeout, f"{key} to be received")


# -- spoofing and refusals ---------------------------------------------------------------


def test_robot_publishes_its_own_detections_but_not_another_robots(fleet):
    ingest, out = fleet.listen(fleet.config("site1", "s1-ingest"), *RAW1)
    robot1 = fleet.config("site1", "robot1")
    put_until_received(fleet, robot1, "whyte/site1/robots/robot1/detections", out)
    # spoofs first, then a legitimate put in the same session: the legitimate one arriving
    # means the spoofs (sent before it, same priority) were not delivered
    rc, text = fleet.probe(
        robot1,
        "put",
        "whyte/site1/robots/robot2/detections",
        "whyte/site1/robots/robot2/coverage",
        "whyte/site1/robots/robot1/coverage",
    )
    assert rc == 0, text
    wait_until(
        lambda: "whyte/site1/robots/robot1/coverage" in received(out),
        10,
        "the legitimate coverage put",
    )
    assert not [k for k in received(out) if "/robot2/" in k]
    refused = refusals(fleet, "site1")
    assert "robot1: Put (ingress) on whyte/site1/robots/robot2/detections" in refused
    assert "robot1: Put (ingress) on whyte/site1/robots/robot2/coverage" in refused
    ingest.terminate()


def test_robot_cannot_publish_a_model_only_the_trainer_can(fleet, tmp_path):
    user, out = fleet.listen(fleet.config("site1", "s1-user"), "whyte/site1/models/*")
    # *valid* snapshots (version 99, a distinct size): refused for who sent them, not for
    # what they hold; then the trainer's version 1, which must be the only one received
    forged = snapshot_file(tmp_path, 99, area="forged")
    for who in ("robot1", "s1-user"):
        rc, text = fleet.probe(
            fleet.config("site1", who), "put", "whyte/site1/models/main", "--file", str(forged)
        )
        assert rc == 0, text
    good = snapshot_file(tmp_path, 1)
    assert good.stat().st_size != forged.stat().st_size
    put_until_received(
        fleet,
        fleet.config("site1", "s1-trainer"),
        "whyte/site1/models/main",
        out,
        "--file",
        str(good),
    )
    sizes = {line.split()[2] for line in out.read_text().splitlines()}
    assert sizes == {str(good.stat().st_size)}
    # the router's model cache answers with the trainer's snapshot, not the forged one
    rc, text = fleet.probe(fleet.config("site1", "s1-user"), "get", "whyte/site1/models/main")
    assert rc == 0, text
    assert f"reply whyte/site1/models/main {good.stat().st_size}" in text, text
    assert str(forged.stat().st_size) not in text
    # a declared publisher of the trainer matches the routers' model caches alone (no client
    # subscribes): it sees their wildcard subscriber through its `notice` grant
    user.terminate()
    rc, text = fleet.probe(
        fleet.config("site1", "s1-trainer"),
        "put",
        "whyte/site1/models/main",
        "--file",
        str(good),
        "--wait-matching",
    )
    assert rc == 0 and "matched" in text, text
    refused = refusals(fleet, "site1")
    assert "robot1: Put (ingress) on whyte/site1/models/main" in refused
    assert "s1-user: Put (ingress) on whyte/site1/models/main" in refused


def _edit(config: str, target: Path, change) -> str:
    data = json.loads(
        "\n".join(
            line for line in Path(config).read_text().splitlines() if not line.startswith("//")
        )
    )
    change(data)
    target.write_text(json.dumps(data))
    return str(target)


def test_clients_without_valid_credentials_cannot_open(fleet, tmp_path):
    good = fleet.config("site1", "robot1")
    tls = ["transport", "link", "tls"]

    def drop_auth(d):
        del d["transport"]["auth"]

    def wrong_password(d):
        d["transport"]["auth"]["usrpwd"]["password"] = "guess"

    def no_client_cert(d):
        t = d
        for k in tls:
            t = t[k]
        for k in ("connect_certificate_base64", "connect_private_key_base64", "enable_mtls"):
            t.pop(k)

    def other_user(d):  # robot2's password with robot1's certificate
        d["transport"]["auth"]["usrpwd"]["user"] = "robot2"
        d["transport"]["auth"]["usrpwd"]["password"] = (
            (fleet.bundle("site1", "robot2") / "password").read_text().strip()
        )

    cases = {
        "no user/password": _edit(good, tmp_path / "a.json5", drop_auth),
        "wrong password": _edit(good, tmp_path / "b.json5", wrong_password),
        "no client certificate": _edit(good, tmp_path / "c.json5", no_client_cert),
        "plain tcp, no credentials": f"none:tcp/127.0.0.1:{fleet.ports['site1']}",
    }
    for what, config in cases.items():
        rc, text = fleet.probe(config, "open")
        assert rc == 3 and "open failed" in text, f"{what}: {text}"
    # a certificate of robot1 with robot2's user name opens (both are valid) but matches no
    # ACL subject (a subject is CN *and* user name): nothing it puts is delivered
    listener, out = fleet.listen(fleet.config("site1", "s1-ingest"), *RAW1)
    mixed = _edit(good, tmp_path / "d.json5", other_user)
    rc, text = fleet.probe(
        mixed, "put", "whyte/site1/robots/robot2/detections", "whyte/site1/robots/robot1/detections"
    )
    assert rc == 0, text
    put_until_received(fleet, good, "whyte/site1/robots/robot1/coverage", out)
    assert received(out) == ["whyte/site1/robots/robot1/coverage"]
    listener.terminate()


def test_a_certificate_from_another_ca_is_refused(fleet, tmp_path):
    other = tmp_path / "other"
    assert (
        fleet_main(["generate", "--inventory", str(fleet.root / "fleet.toml"), "--out", str(other)])
        == 0
    )  # same names and passwords? no: new ones
    foreign = other / "site1" / "robots" / "robot1"

    def foreign_cert(d):
        t = d["transport"]["link"]["tls"]
        t["connect_certificate_base64"] = base64.b64encode(
            (foreign / "cert.pem").read_bytes()
        ).decode()
        t["connect_private_key_base64"] = base64.b64encode(
            (foreign / "key.pem").read_bytes()
        ).decode()

    # the right CA to trust the router and the right password: only the certificate is wrong
    config = _edit(fleet.config("site1", "robot1"), tmp_path / "x.json5", foreign_cert)
    rc, text = fleet.probe(config, "open")
    assert rc == 3 and "open failed" in text, text
    # the foreign fleet's own config (its CA does not know our router either)
    rc, text = fleet.probe(str(foreign / "zenoh.json5"), "open")
    assert rc == 3 and "open failed" in text, text


# -- across sites -------------------------------------------------------------------------


def test_site1_models_are_read_at_site2_through_the_router_link(fleet, tmp_path):
    user, out = fleet.listen(fleet.config("site2", "s2-user"), "whyte/site1/models/*")
    good = snapshot_file(tmp_path, 2)
    put_until_received(
        fleet,
        fleet.config("site1", "s1-trainer"),
        "whyte/site1/models/main",
        out,
        "--file",
        str(good),
        timeout=20,
    )
    # a late joiner at site2 gets it by query (the routers' caches answer)
    rc, text = fleet.probe(fleet.config("site2", "s2-user"), "get", "whyte/site1/models/main")
    assert rc == 0 and "reply whyte/site1/models/main" in text, text
    # a robot of site2 reads site1's models too (read_models_of = ["*"])
    rc, text = fleet.probe(fleet.config("site2", "s2-r1"), "get", "whyte/site1/models/*")
    assert rc == 0 and "reply whyte/site1/models/main" in text, text
    # and so does whyte-query with the user's generated whyte.toml
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "whyte.query",
            "--config",
            str(fleet.bundle("site2", "s2-user") / "whyte.toml"),
            "--site",
            "site1",
            "--json",
            "info",
        ],
        cwd=REPO,
        env=fleet.env,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert json.loads(done.stdout)["version"] == 2
    user.terminate()


def test_detections_stay_at_their_site_unless_shared(fleet):
    store2, out = fleet.listen(
        fleet.config("site2", "s2-store"), "whyte/site1/valid/**", "whyte/site3/valid/**"
    )
    user2, out_user = fleet.listen(
        fleet.config("site2", "s2-user"), "whyte/site1/robots/**", "whyte/site1/valid/**"
    )
    # site1's ingest forwards valid data and robot1 publishes raw detections at site1
    rc, text = fleet.probe(
        fleet.config("site1", "s1-ingest"),
        "put",
        "whyte/site1/valid/robot1/detections",
        "--count",
        "3",
    )
    assert rc == 0, text
    rc, text = fleet.probe(
        fleet.config("site1", "robot1"),
        "put",
        "whyte/site1/robots/robot1/detections",
        "--count",
        "3",
    )
    assert rc == 0, text
    # site3 shares with site2: its validated detections reach site2's store
    put_until_received(
        fleet,
        fleet.config("site3", "s3-ingest"),
        "whyte/site3/valid/s3-r1/detections",
        out,
        timeout=20,
    )
    rc, text = fleet.probe(
        fleet.config("site1", "s1-ingest"), "put", "whyte/site1/valid/robot1/detections"
    )
    assert rc == 0, text
    assert set(received(out)) == {"whyte/site3/valid/s3-r1/detections"}
    assert received(out_user) == []
    store2.terminate()
    user2.terminate()


# -- the whole stack under the generated configs ------------------------------------------


def test_robot_ingest_store_trainer_under_tls_and_acl(fleet, tmp_path):
    data = tmp_path / "data"

    def whyte(name: str, site: str, ident: str, *argv: str, **env: str) -> Proc:
        config = str(fleet.bundle(site, ident) / "whyte.toml")
        return fleet.start(name, ["-m", *argv, "--config", config], {**fleet.env, **env})

    store = whyte(
        "store",
        "site1",
        "s1-store",
        "store",
        "serve",
        "--set",
        f"store.data_dir={data}",
        "--set",
        "store.fsync=false",
        "--set",
        "store.ack_repeat_s=0.5",
        "--set",
        "store.close_grace_s=60.0",
    )
    ingest = whyte(
        "ingest",
        "site1",
        "s1-ingest",
        "ingest",
        "serve",
        "--set",
        f"ingest.dead_letter_dir={tmp_path / 'dead'}",
    )
    for proc in (store, ingest):
        wait_until(
            lambda p=proc: "serving site" in p.log() or not p.alive(),
            20,
            f"{proc.name} to serve",
            proc.log,
        )
        assert proc.alive(), proc.log()
    # paced (one simulated day in about 8 s) so that the robots are alive a while
    pubs = [
        whyte(
            f"pub-{r}",
            "site1",
            r,
            "ingest",
            "publish",
            "--robot",
            r,
            "--sim",
            "--robots",
            "2",
            "--days",
            "2",
            "--seed",
            "7",
            "--per-day",
            "9000",
            "--start",
            START,
            "--speed",
            "21600",
            "--set",
            f"ingest.spool_dir={tmp_path / r}",
            "--set",
            "ingest.spool_fsync=false",
            "--set",
            "ingest.batch_age_s=60.0",
            "--set",
            "ingest.retransmit_s=1.0",
            "--ack-timeout",
            "40",
        )
        for r in ("robot1", "robot2")
    ]
    user = str(fleet.bundle("site1", "s1-user") / "whyte.toml")

    def query(*argv: str) -> dict:
        done = subprocess.run(
            [sys.executable, "-m", "whyte.query", "--config", user, "--json", *argv],
            cwd=REPO,
            env=fleet.env,
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        return json.loads(done.stdout) if done.returncode == 0 else {"error": done.stderr}

    # an operator (query role) sees the robots alive and every process's counters
    fleet_view = wait_until(
        lambda: (lambda v: v if len(v.get("robots", [])) == 2 else None)(query("fleet")),
        20,
        "whyte-query fleet to list both robots",
    )
    assert {r["robot"] for r in fleet_view["robots"]} == {"robot1", "robot2"}
    status = query("status", "--expect", "router,ingest,store")  # the trainer starts below
    assert {"router", "ingest", "store", "robot"} <= {r["process"] for r in status["rows"]}, status
    for pub in pubs:
        assert pub.wait(60) == 0, pub.log()[-3000:]
    # the trainer (its own identity) reads the closed day from the store over the bus and
    # publishes a model, received at site2 through the router link
    remote, out = fleet.listen(fleet.config("site2", "s2-user"), "whyte/site1/models/*")
    trainer = whyte(
        "trainer",
        "site1",
        "s1-trainer",
        "trainer",
        "run-once",
        "--publish",
        WHYTE_TRAINER_SNAPSHOT_DIR=str(tmp_path / "snapshots"),
    )
    assert trainer.wait(120) == 0, trainer.log()[-3000:]
    assert '"published": true' in trainer.log(), trainer.log()[-3000:]
    published = [p for p in (tmp_path / "snapshots").rglob("*") if p.is_file()]
    assert published, trainer.log()[-3000:]
    sizes = {str(p.stat().st_size) for p in published}
    wait_until(
        lambda: any(line.split()[2] in sizes for line in out.read_text().splitlines()),
        15,
        "the trainer's snapshot at site2",
    )
    remote.terminate()
    store.terminate()
    ingest.terminate()
    assert_exactly_once(expected_two_days(["robot1", "robot2"]), stored_detections(data))
    # the real processes needed nothing the ACL refuses (robot1 is also the spoofer above)
    refused = [
        r
        for r in refusals(fleet, "site1")
        if r.split(":")[0] in ("s1-store", "s1-ingest", "robot2")
    ]
    assert refused == []


def test_a_site_router_without_acl_still_gets_no_detections_of_another_site(fleet, tmp_path):
    """Enforced at the source: site1's router exports only models over the link to site2.

    Site2's router is restarted with its access control switched off (a
    misconfigured or hostile site); a site2 client then subscribes to site1's
    raw and validated detections. Site1's router refuses the subscription and
    the samples on the link (its ACL), so only site1's model arrives.
    Runs last: it restarts site2's router.
    """

    def no_acl(d):
        d["access_control"]["enabled"] = False

    config = _edit(
        str(fleet.out / "site2" / "router" / "router.json5"), tmp_path / "r2.json5", no_acl
    )
    fleet.routers["site2"].terminate()
    fleet.routers["site2"] = fleet.router("site2", Path(config))
    user2, out = fleet.listen(
        fleet.config("site2", "s2-user"),
        "whyte/site1/valid/**",
        "whyte/site1/robots/*/detections",
        "whyte/site1/models/*",
    )
    for who, key in (
        ("s1-ingest", "whyte/site1/valid/robot1/detections"),
        ("robot1", "whyte/site1/robots/robot1/detections"),
    ):
        rc, text = fleet.probe(fleet.config("site1", who), "put", key, "--count", "3")
        assert rc == 0, text
    good = snapshot_file(tmp_path, 3)
    put_until_received(
        fleet,
        fleet.config("site1", "s1-trainer"),
        "whyte/site1/models/main",
        out,
        "--file",
        str(good),
        timeout=20,
    )
    assert set(received(out)) == {"whyte/site1/models/main"}
    refused = refusals(fleet, "site1")
    assert "router-site2: Declare Subscriber (ingress) on whyte/site1/valid/**" in refused
    user2.terminate()


# -- a hub: spoke to spoke through the hub router ------------------------------------------


def hub_inventory(ports: dict[str, int]) -> str:
    def site(name: str, extra: str = "") -> str:
        n = name[-1]
        return (
            f'[[site]]\nid = "{name}"\nrouter = "127.0.0.1:{ports[name]}"\n'
            f'robots = ["h{n}-r1"]\n{extra}'
            f'service = [{{name = "h{n}-ingest", role = "ingest"}}, '
            f'{{name = "h{n}-store", role = "store"}}, {{name = "h{n}-trainer", '
            f'role = "trainer"}}, {{name = "h{n}-user", role = "query"}}]\n\n'
        )

    return (
        '[fleet]\nname = "hub"\ntopology = "hub"\nhub = "site1"\n\n'
        + site("site1")
        + site("site2")
        + site("site3", 'share_detections_with = ["site2"]\n')
    )


def test_hub_topology_carries_models_and_shared_data_through_the_hub(tmp_path):
    hub = Fleet(tmp_path, hub_inventory)
    hub.bundle = lambda site, name: (
        hub.out / site / ("robots" if "-r" in name else "services") / name
    )
    try:
        hub.routers = {s: hub.router(s) for s in ("site1", "site2", "site3")}
        # site3 reads site2's models (two hops), site2's store gets site3's shared data
        user3, out3 = hub.listen(hub.config("site3", "h3-user"), "whyte/site2/models/*")
        store2, out2 = hub.listen(hub.config("site2", "h2-store"), "whyte/site3/valid/**")
        put_until_received(
            hub,
            hub.config("site2", "h2-trainer"),
            "whyte/site2/models/main",
            out3,
            "--file",
            str(snapshot_file(tmp_path, 1)),
            timeout=20,
        )
        put_until_received(
            hub,
            hub.config("site3", "h3-ingest"),
            "whyte/site3/valid/h3-r1/detections",
            out2,
            timeout=20,
        )
        for proc in (user3, store2):
            proc.terminate()
    finally:
        hub.close()

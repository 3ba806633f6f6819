"""The fleet inventory, the ACL and config generation as data (no zenoh; openssl for files)."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

from whyte.deploy.fleet import acl
from whyte.deploy.fleet.cli import acl_decisions, main
from whyte.deploy.fleet.inventory import InventoryError, load, parse

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "deploy" / "fleet.example.toml"


def three_sites(topology: str = "mesh", hub: str = "") -> dict:
    def site(i: int, **extra) -> dict:
        return {
            "id": f"s{i}",
            "router": f"10.0.0.{i}:7447",
            "robots": [f"r{i}a", f"r{i}b"],
            "service": [
                {"name": f"store{i}", "role": "store"},
                {"name": f"ingest{i}", "role": "ingest"},
                {"name": f"trainer{i}", "role": "trainer"},
                {"name": f"user{i}", "role": "query"},
            ],
            **extra,
        }

    fleet = {"name": "t", "topology": topology}
    if hub:
        fleet["hub"] = hub
    return {"fleet": fleet, "site": [site(1), site(2), site(3, share_detections_with=["s2"])]}


def grants_of(inv, site_id: str, name: str) -> dict[str, set[str]]:
    ident = next(i for i in acl.identities(inv, inv.site(site_id)) if i.name == name)
    out: dict[str, set[str]] = {}
    for g in ident.grants:
        out.setdefault(g.capability, set()).update(g.key_exprs)
    return out


# -- inventory ---------------------------------------------------------------------------


def test_the_example_inventory_parses():
    inv = load(EXAMPLE)
    assert [s.id for s in inv.sites] == ["lincoln", "brayford"]
    assert inv.links() == (("brayford", "lincoln"),)
    assert inv.site("lincoln").listen_host == "0.0.0.0"


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d["site"][0]["service"].append({"name": "x", "role": "admin"}), "unknown role"),
        (lambda d: d["site"][1]["robots"].append("r1a"), "duplicate name 'r1a'"),
        (lambda d: d["site"][0]["robots"].append("bad/name"), "invalid name"),
        (
            lambda d: d["site"][0]["service"].append({"name": "r2a", "role": "store"}),
            "duplicate name 'r2a'",
        ),
        (lambda d: d["site"][2].update(id="s1"), "duplicate site"),
        (lambda d: d["site"][0].update(router="nohost"), "host:port"),
        (lambda d: d["site"][0].update(share_detections_with=["mars"]), "unknown site 'mars'"),
        (lambda d: d["fleet"].update(topology="hub"), "fleet.hub"),
        (lambda d: d["site"][0].update(colour="red"), "unknown key 'colour'"),
        (
            lambda d: d["site"][0].update(bounds=[1, 0, 0, 1]),
            "site.bounds is invalid: expected .* min < max",
        ),
        (lambda d: d["site"][0].update(tz="Mars/Olympus"), "site.tz is invalid: unknown time zone"),
    ],
)
def test_bad_inventories_are_refused_with_one_clear_line(change, message):
    data = three_sites()
    change(data)
    with pytest.raises(InventoryError, match=message):
        parse(data)


def test_cli_exits_2_with_one_line_on_a_bad_inventory(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[[site]]\nid = "a"\nrouter = "h:1"\n[[site.service]]\nname = "x"\nrole = "janitor"\n'
    )
    assert main(["generate", "--inventory", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown role 'janitor'" in err[0]
    assert not (tmp_path / "o").exists()


# -- ACL ---------------------------------------------------------------------------------


def test_a_robot_speaks_only_under_its_own_prefix_and_reads_acks_and_models():
    inv = parse(three_sites())
    g = grants_of(inv, "s1", "r1a")
    assert all(
        k.startswith("whyte/s1/robots/r1a/")
        for k in g["publish"] | g["serve"]
        if "/status/" not in k
    )
    assert g["subscribe"] == {
        "whyte/s1/acks/r1a",
        "whyte/s1/models/*",
        "whyte/s2/models/*",
        "whyte/s3/models/*",
    }
    assert "notice" in g  # declarations only: it must see ingest's wildcard subscriber
    assert not any("valid" in k or "shards" in k for ks in g.values() for k in ks)


def test_only_the_trainer_publishes_models_and_only_store_ingest_read_raw_data():
    inv = parse(three_sites())
    for ident in acl.identities(inv, inv.site("s1")):
        g = {c: k for c, k in grants_of(inv, "s1", ident.name).items()}
        publishes_models = any("/models/" in k for k in g.get("publish", ()))
        assert publishes_models == (ident.name == "trainer1"), ident.name
        reads_raw = any("/robots/*/" in k or "/valid/" in k for k in g.get("subscribe", ()))
        assert reads_raw == (ident.name in ("store1", "ingest1")), ident.name


def test_links_carry_models_everywhere_and_detections_only_where_shared():
    inv = parse(three_sites())
    links = acl.link_grants(inv)
    # s3 shares with s2: s3's router exports s3's validated data to s2 only
    assert any(
        "whyte/s3/valid/**" in g.key_exprs for g in links[("s3", "s2")] if g.capability == "export"
    )
    assert not any("valid" in k for g in links[("s3", "s1")] for k in g.key_exprs)
    assert not any("valid" in k for g in links[("s1", "s2")] for k in g.key_exprs)
    assert not any("/robots/" in k for gs in links.values() for g in gs for k in g.key_exprs)
    exported = {k for g in links[("s1", "s2")] if g.capability == "export" for k in g.key_exprs}
    assert exported == {"whyte/s1/models/*"}


def test_hub_topology_routes_spoke_to_spoke_through_the_hub():
    inv = parse(three_sites("hub", hub="s1"))
    assert set(inv.links()) == {("s2", "s1"), ("s3", "s1")}
    assert inv.path("s3", "s2") == ("s3", "s1", "s2")
    links = acl.link_grants(inv)
    hub_to_s2 = {k for g in links[("s1", "s2")] if g.capability == "export" for k in g.key_exprs}
    assert {"whyte/s3/models/*", "whyte/s3/valid/**"} <= hub_to_s2  # transit
    assert ("s2", "s3") not in links


def test_access_control_section_is_default_deny_with_cn_and_user_subjects():
    inv = parse(three_sites())
    section = acl.access_control(acl.identities(inv, inv.site("s2")))
    assert section["enabled"] and section["default_permission"] == "deny"
    subjects = {s["id"]: s for s in section["subjects"]}
    assert subjects["r2a"] == {"id": "r2a", "cert_common_names": ["r2a"], "usernames": ["r2a"]}
    assert subjects["router-s1"] == {"id": "router-s1", "cert_common_names": ["router-s1"]}
    rule_ids = {r["id"] for r in section["rules"]}
    assert all(set(p["rules"]) <= rule_ids for p in section["policies"])
    assert len(rule_ids) == len(section["rules"])
    known = {m for cap in acl.CAPABILITIES.values() for ms in cap.values() for m in ms}
    assert all(
        set(r["messages"]) <= known and r["flows"] in (["ingress"], ["egress"])
        for r in section["rules"]
    )


def test_acl_decisions_skip_zenohs_permission_listings():
    lines = [
        "TRACE x: ACL (ingress): caching permissions for `whyte/a` ...",
        *[
            "TRACE x: z on Interface(lo)+CertCommonName(r1)+Username(r1)+Transport(Tls)+z "
            "is unauthorized to Put (ingress) on whyte/a"
        ]
        * 9,
        "TRACE x: z on Interface(lo)+CertCommonName(r1)+Username(r1)+Transport(Tls)+z "
        "is unauthorized to Put (ingress) on whyte/a/robots/r2/detections",
        "TRACE x: Msg intercepted!",
        "TRACE x: z on Interface(lo)+CertCommonName(r1)+Username(r1)+Transport(Tls)+z "
        "is authorized to Put (ingress) on whyte/a/robots/r1/detections",
    ]
    assert acl_decisions(lines) == ["r1: Put (ingress) on whyte/a/robots/r2/detections"]


# -- generation (cryptography.x509) -------------------------------------------------------


def _certificate(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _json5(path: Path) -> dict:
    return json.loads("\n".join(x for x in path.read_text().splitlines() if not x.startswith("//")))


def test_generate_writes_configs_certificates_and_private_files(tmp_path):
    out = tmp_path / "fleet"
    assert (
        main(["generate", "--inventory", str(EXAMPLE), "--out", str(out), "--prefix", "/etc/whyte"])
        == 0
    )
    robot = out / "lincoln" / "robots" / "lincoln-r1"
    router = out / "lincoln" / "router"
    for secret in (
        robot / "zenoh.json5",
        robot / "key.pem",
        robot / "password",
        router / "router.json5",
        router / "users.txt",
        out / "ca" / "ca.key",
    ):
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600, secret
    client = _json5(robot / "zenoh.json5")
    assert client["connect"]["endpoints"] == ["tls/router.lincoln.example.org:7447"]
    assert client["transport"]["auth"]["usrpwd"]["user"] == "lincoln-r1"
    assert client["transport"]["link"]["tls"]["enable_mtls"] is True
    conf = _json5(router / "router.json5")
    assert conf["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert (
        conf["transport"]["auth"]["usrpwd"]["dictionary_file"]
        == "/etc/whyte/lincoln/router/users.txt"
    )
    assert conf["access_control"]["default_permission"] == "deny"
    brayford = _json5(out / "brayford" / "router" / "router.json5")
    assert brayford["connect"]["endpoints"] == ["tls/router.lincoln.example.org:7447"]
    users = dict(line.split(":", 1) for line in (router / "users.txt").read_text().split())
    assert users["lincoln-r1"] == (robot / "password").read_text().strip()
    assert "router-brayford" in users and "brayford-r1" not in users
    assert (
        'zenoh_config = "/etc/whyte/lincoln/robots/lincoln-r1/zenoh.json5"'
        in (robot / "whyte.toml").read_text()
    )
    ca = _certificate(out / "ca" / "ca.crt")
    leaf, served = _certificate(robot / "cert.pem"), _certificate(router / "cert.pem")
    assert leaf.subject.rfc4514_string() == "CN=lincoln-r1"
    for cert in (leaf, served):
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    purposes = served.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.SERVER_AUTH in purposes
    names = served.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "router.lincoln.example.org" in names.get_values_for_type(x509.DNSName)
    key = serialization.load_pem_private_key((robot / "key.pem").read_bytes(), password=None)
    assert key.public_key() == leaf.public_key()
    assert "lincoln-r1" in (out / "README.md").read_text()


def test_generate_again_keeps_the_ca_keys_and_passwords(tmp_path):
    out = tmp_path / "fleet"
    assert main(["generate", "--inventory", str(EXAMPLE), "--out", str(out)]) == 0
    robot = out / "lincoln" / "robots" / "lincoln-r1"
    before = [
        (p, p.read_bytes()) for p in (out / "ca" / "ca.key", robot / "key.pem", robot / "password")
    ]
    assert main(["generate", "--inventory", str(EXAMPLE), "--out", str(out)]) == 0
    assert all(p.read_bytes() == data for p, data in before)


def test_a_damaged_ca_is_one_clear_error(tmp_path, capsys):
    out = tmp_path / "fleet"
    assert main(["generate", "--inventory", str(EXAMPLE), "--out", str(out)]) == 0
    (out / "lincoln" / "robots" / "lincoln-r1" / "cert.pem").unlink()  # to be issued again
    (out / "ca" / "ca.key").write_text("-----BEGIN PRIVATE KEY-----\nbroken\n")
    capsys.readouterr()
    assert main(["generate", "--inventory", str(EXAMPLE), "--out", str(out)]) == 1
    assert "the fleet CA cannot be read" in capsys.readouterr().err


def test_check_prints_links_and_the_acl_table(capsys):
    assert main(["check", "--inventory", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "brayford → lincoln" in out and "| lincoln-r1 | robot | publish |" in out


def test_refusals_counts_each_refusal_of_a_router_log(tmp_path, capsys):
    log = tmp_path / "router.out"
    line = (
        "TRACE x: z on Interface(lo)+CertCommonName(r1)+Username(r1)+Transport(Tls)+z "
        "is unauthorized to Put (ingress) on whyte/a/models/main\n"
    )
    log.write_text(line * 2)
    assert main(["refusals", "--log", str(log)]) == 0
    assert capsys.readouterr().out.split() == [
        "2",
        "r1:",
        "Put",
        "(ingress)",
        "on",
        "whyte/a/models/main",
    ]
    assert main(["refusals", "--log", str(tmp_path / "missing")]) == 2


def test_generate_bounds_every_config_by_the_bus_max_message_bytes_setting(tmp_path):
    out, bound = tmp_path / "fleet", 8 << 20  # below the default, above ingest.max_bytes
    argv = ["generate", "--inventory", str(EXAMPLE), "--out", str(out)]
    assert main([*argv, "--set", f"bus.max_message_bytes={bound}"]) == 0
    robot = out / "lincoln" / "robots" / "lincoln-r1"
    router = out / "lincoln" / "router"
    for config in (_json5(robot / "zenoh.json5"), _json5(router / "router.json5")):
        assert config["transport"]["link"]["rx"]["max_message_size"] == bound
    for toml in (robot / "whyte.toml", router / "whyte.toml"):
        assert f"max_message_bytes = {bound}" in toml.read_text()
    assert main([*argv, "--set", "bus.max_message_bytes=10"]) == 2  # the setting's own rule

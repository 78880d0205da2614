"""Authentication and authorization (issue 13, items 1 and 2), the pure half: the team PKI,
the flags' checks, and the router's access control generated from the roster, read with a small
model of Zenoh's rule semantics (default deny; a rule's key expression must include the
message's). tests/test_mtls.py runs the same rules on a real TLS router.
"""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bus.keys import KeySpace
from bus.zenoh_security import (
    MTLS,
    NONE,
    Security,
    SecurityError,
    client_tls,
    common_name,
    is_loopback,
    load_roster,
    router_access_control,
    security_notes,
)
from deploy.cli import main as cli_main
from deploy.pki import PkiError, issue_pki

# --- a model of Zenoh's ACL decision, to read the generated config by ----------------------


def includes(rule: str, key: str) -> bool:
    """Whether key expression `rule` includes `key` (which may hold `*` and `**` chunks)."""

    def inc(r: list[str], k: list[str]) -> bool:
        if not r:
            return not k
        if r[0] == "**":
            return any(inc(r[1:], k[i:]) for i in range(len(k) + 1))
        if not k or k[0] == "**":
            return False
        return (r[0] == "*" or r[0] == k[0]) and inc(r[1:], k[1:])

    return inc(rule.split("/"), key.split("/"))


def allowed(acl: dict, name: str, flow: str, message: str, key: str) -> bool:
    """The router's decision for `message` on `key` from (ingress) or to (egress) the client
    whose certificate is `name`: an allow rule of a policy of a subject naming it, else deny."""
    assert acl["default_permission"] == "deny"
    subjects = {s["id"] for s in acl["subjects"] if name in s["cert_common_names"]}
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        if not subjects & set(policy["subjects"]):
            continue
        for rid in policy["rules"]:
            r = rules[rid]
            if (
                r["permission"] == "allow"
                and flow in r["flows"]
                and message in r["messages"]
                and any(includes(k, key) for k in r["key_exprs"])
            ):
                return True
    return False


KEYS = KeySpace("lab/team")
ACL = router_access_control([1, 2, 3], KEYS)
R = KEYS.root


def test_the_key_model_follows_zenoh_inclusion() -> None:
    assert includes(f"{R}/robot/*/pose", f"{R}/robot/2/pose")
    assert includes(f"{R}/robot/*/pose", f"{R}/robot/*/pose")
    assert includes(f"{R}/**", f"{R}/alive/**")
    assert not includes(f"{R}/robot/1/pose", f"{R}/robot/*/pose")  # a superset is no match
    assert not includes(f"{R}/alive/1/*", f"{R}/alive/**")


def test_the_acl_is_default_deny_with_one_subject_per_certificate() -> None:
    assert ACL["enabled"] is True and ACL["default_permission"] == "deny"
    names = sorted(n for s in ACL["subjects"] for n in s["cert_common_names"])
    assert names == sorted(
        ["monitor", "observer", "robot-1", "robot-2", "robot-3", "router", "world"]
    )
    rule_ids = [r["id"] for r in ACL["rules"]]
    assert len(rule_ids) == len(set(rule_ids))
    subject_ids = {s["id"] for s in ACL["subjects"]}
    for policy in ACL["policies"]:
        assert set(policy["rules"]) <= set(rule_ids) and set(policy["subjects"]) <= subject_ids
    assert all(r["permission"] == "allow" for r in ACL["rules"])
    json.dumps(ACL)  # goes into a json5 config as it is


def test_the_acl_follows_the_roster() -> None:
    acl = router_access_control([2, 7], KEYS)
    robots = sorted(n for s in acl["subjects"] for n in s["cert_common_names"] if "robot" in n)
    assert robots == ["robot-2", "robot-7"]
    assert allowed(acl, "robot-7", "ingress", "put", KEYS.pose(7))
    assert not allowed(acl, "robot-1", "ingress", "put", KEYS.pose(1))  # not on the roster
    with pytest.raises(SecurityError):
        router_access_control([0], KEYS)


def test_a_router_of_a_mesh_carries_everything_of_the_team_only() -> None:
    for flow in ("ingress", "egress"):
        for message in ("put", "declare_subscriber", "query", "reply", "liveliness_token"):
            assert allowed(ACL, "router", flow, message, KEYS.pose(2))
            assert allowed(ACL, "router", flow, message, KEYS.world_tick())
            assert not allowed(ACL, "router", flow, message, "other/team/robot/2/pose")


ROBOT_KINDS = ("pose", "claim", "reserve", "status")
WORLD_KEYS = [KEYS.world_sense(1), KEYS.world_move(1), KEYS.world_info(), KEYS.world_log()]


def test_a_robot_says_only_what_is_its_own() -> None:
    for kind in ROBOT_KINDS:
        assert allowed(ACL, "robot-1", "ingress", "put", KEYS.robot(1, kind))
        assert not allowed(ACL, "robot-1", "ingress", "put", KEYS.robot(2, kind))
    for key in (KEYS.world_tick(), KEYS.world_log(), KEYS.monitor_result()):
        assert not allowed(ACL, "robot-1", "ingress", "put", key)
    assert allowed(ACL, "robot-1", "ingress", "liveliness_token", KEYS.alive(1, "ab12"))
    assert not allowed(ACL, "robot-1", "ingress", "liveliness_token", KEYS.alive(2, "ab12"))
    assert not allowed(ACL, "robot-1", "ingress", "liveliness_token", KEYS.alive(0, "ab12"))
    assert allowed(ACL, "robot-1", "ingress", "declare_queryable", KEYS.robot_model(1))
    assert allowed(ACL, "robot-1", "ingress", "reply", KEYS.robot_model(1))
    assert not allowed(ACL, "robot-1", "ingress", "declare_queryable", KEYS.robot_model(2))
    for key in WORLD_KEYS + [KEYS.monitor_model()]:
        assert not allowed(ACL, "robot-1", "ingress", "declare_queryable", key)
        assert not allowed(ACL, "robot-1", "ingress", "reply", key)


def test_a_robot_may_ask_and_hear_what_the_protocol_needs() -> None:
    asks = [KEYS.world_sense(2), KEYS.world_move(2), KEYS.monitor_model(), KEYS.all_robot_models()]
    for key in asks:
        assert allowed(ACL, "robot-2", "ingress", "query", key)
    # it asks the world for itself only: a sense or move on robot 1's key is denied
    for key in (KEYS.world_sense(1), KEYS.world_move(1), KEYS.all_world_move()):
        assert not allowed(ACL, "robot-2", "ingress", "query", key)
    assert not allowed(ACL, "robot-2", "ingress", "query", KEYS.world_log())
    for kind in ("pose", "claim", "reserve"):
        assert allowed(ACL, "robot-2", "ingress", "declare_subscriber", KEYS.all_of_kind(kind))
        assert allowed(ACL, "robot-2", "egress", "put", KEYS.robot(3, kind))
    for key in (KEYS.world_tick(), KEYS.monitor_result()):
        assert allowed(ACL, "robot-2", "ingress", "declare_subscriber", key)
    for kind in ("liveliness_query", "declare_liveliness_subscriber"):
        assert allowed(ACL, "robot-2", "ingress", kind, KEYS.alive_of(2))
    assert allowed(ACL, "robot-2", "egress", "query", KEYS.robot_model(2))


def test_only_the_world_speaks_for_the_world_and_the_monitor_for_the_monitor() -> None:
    for key in (KEYS.world_tick(), KEYS.world_log()):
        assert [
            n
            for n in ("world", "monitor", "robot-1", "observer")
            if allowed(ACL, n, "ingress", "put", key)
        ] == ["world"]
    for key in [*WORLD_KEYS, KEYS.all_world_sense(), KEYS.all_world_move()]:
        assert allowed(ACL, "world", "ingress", "declare_queryable", key)
        assert allowed(ACL, "world", "ingress", "reply", key)
        assert not allowed(ACL, "monitor", "ingress", "reply", key)
    putters = [
        n
        for n in ("world", "monitor", "robot-1", "observer")
        if allowed(ACL, n, "ingress", "put", KEYS.monitor_result())
    ]
    assert putters == ["monitor"]
    assert allowed(ACL, "monitor", "ingress", "liveliness_token", KEYS.alive(0, "ab12"))
    assert not allowed(ACL, "world", "ingress", "liveliness_token", KEYS.alive(0, "ab12"))
    assert allowed(ACL, "monitor", "ingress", "declare_queryable", KEYS.monitor_model())
    assert not allowed(ACL, "world", "ingress", "put", KEYS.pose(1))
    assert not allowed(ACL, "monitor", "ingress", "put", KEYS.pose(1))
    for key in (KEYS.world_info(), KEYS.world_log(), KEYS.all_robot_models()):
        assert allowed(ACL, "monitor", "ingress", "query", key)
    assert allowed(ACL, "world", "ingress", "declare_subscriber", KEYS.all_of_kind("reserve"))
    assert allowed(ACL, "world", "ingress", "declare_liveliness_subscriber", KEYS.all_alive())


def test_an_observer_reads_everything_and_writes_nothing() -> None:
    everything = [
        *(KEYS.robot(1, k) for k in ROBOT_KINDS),
        KEYS.world_tick(),
        KEYS.world_log(),
        KEYS.monitor_result(),
        KEYS.alive(0, "ab12"),
        f"{R}/**",
    ]
    for key in everything:
        assert not allowed(ACL, "observer", "ingress", "put", key)
        assert not allowed(ACL, "observer", "ingress", "liveliness_token", key)
        assert not allowed(ACL, "observer", "ingress", "declare_queryable", key)
        assert not allowed(ACL, "observer", "ingress", "reply", key)
    assert allowed(ACL, "observer", "ingress", "declare_subscriber", f"{R}/**")
    assert allowed(ACL, "observer", "egress", "put", KEYS.pose(3))
    assert allowed(ACL, "observer", "ingress", "query", KEYS.world_info())
    assert allowed(ACL, "observer", "ingress", "query", KEYS.monitor_model())  # the launcher's
    for key in (KEYS.world_sense(1), KEYS.world_move(1), KEYS.world_log(), KEYS.robot_model(1)):
        assert not allowed(ACL, "observer", "ingress", "query", key)
    # a stranger, or a name issued by nobody, gets nothing at all
    assert not allowed(ACL, "intruder", "ingress", "declare_subscriber", f"{R}/**")
    assert not allowed(ACL, "intruder", "egress", "put", KEYS.pose(1))


def test_another_namespace_is_outside_every_rule() -> None:
    other = KeySpace("elsewhere")
    assert not allowed(ACL, "robot-1", "ingress", "put", other.pose(1))
    assert not allowed(ACL, "observer", "ingress", "declare_subscriber", f"{other.root}/**")


# --- settings, names, endpoints ----------------------------------------------------------------


def test_common_names_and_endpoint_checks(tmp_path: Path) -> None:
    assert [common_name(r) for r in ("router", "world", "monitor", "observer")] == [
        "router",
        "world",
        "monitor",
        "observer",
    ]
    assert common_name("robot", 3) == "robot-3"
    for bad in (("robot", 0), ("robot", None), ("pilot", None)):
        with pytest.raises(SecurityError):
            common_name(*bad)
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tls/[::1]:7447")
    assert is_loopback("tls/localhost:7447") and is_loopback("unixsock-stream//tmp/x.sock")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tls/192.168.1.10:7447")
    mtls = Security(MTLS, tmp_path, "robot-1")
    mtls.check_endpoints(["tls/127.0.0.1:7447"], zenoh_mode="client")
    with pytest.raises(SecurityError, match="tls/HOST:PORT"):
        mtls.check_endpoints(["tcp/127.0.0.1:7447"], zenoh_mode="client")
    with pytest.raises(SecurityError, match="client mode"):
        mtls.check_endpoints(["tls/127.0.0.1:7447"], zenoh_mode="peer")
    with pytest.raises(SecurityError, match="needs --security mtls"):
        Security().check_endpoints(["tls/127.0.0.1:7447"], zenoh_mode="client")
    with pytest.raises(SecurityError, match="needs --pki"):
        Security(MTLS)
    with pytest.raises(SecurityError, match="no ca.pem"):
        mtls.check_files()


def test_security_none_says_so_and_warns_on_an_open_listener() -> None:
    none = Security(NONE)
    notes = security_notes(none, listen=["tcp/127.0.0.1:7447"], zenoh_mode="router")
    assert len(notes) == 1 and notes[0].startswith("security none:")
    notes = security_notes(none, listen=["tcp/0.0.0.0:7447"], zenoh_mode="router")
    assert len(notes) == 2 and "warning: listening on tcp/0.0.0.0:7447" in notes[1]
    assert len(security_notes(none, listen=[], zenoh_mode="peer")) == 2  # Zenoh's [::]:0
    assert security_notes(Security(MTLS, Path("p"), "world"), listen=[], zenoh_mode="client") == []
    assert client_tls(none) == {}


# --- the PKI ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki") / "team"
    issue_pki(out, range(1, 4), router_hosts=["router.lab", "10.0.0.5"])
    return out


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_the_pki_has_a_key_and_certificate_per_process(pki: Path) -> None:
    ca = _cert(pki / "ca.pem")
    names = ["router", "world", "monitor", "robot-1", "robot-2", "robot-3", "observer"]
    assert load_roster(pki) == [1, 2, 3]
    assert stat.S_IMODE(pki.stat().st_mode) == 0o700
    for name in ["ca", *names]:
        assert stat.S_IMODE((pki / f"{name}.key").stat().st_mode) == 0o600
    for name in names:
        cert = _cert(pki / f"{name}.pem")
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == name
        cert.verify_directly_issued_by(ca)
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert (ExtendedKeyUsageOID.SERVER_AUTH in usage) == (name == "router")
        assert ExtendedKeyUsageOID.CLIENT_AUTH in usage
    alt = (
        _cert(pki / "router.pem")
        .extensions.get_extension_for_class(x509.SubjectAlternativeName)
        .value
    )
    assert set(alt.get_values_for_type(x509.DNSName)) == {"localhost", "router.lab"}
    assert {str(ip) for ip in alt.get_values_for_type(x509.IPAddress)} == {
        "127.0.0.1",
        "::1",
        "10.0.0.5",
    }


def test_the_pki_is_not_replaced_unless_forced(pki: Path, tmp_path: Path) -> None:
    with pytest.raises(PkiError, match="--force"):
        issue_pki(pki, [1])
    for bad in ([], [0], [1, 1]):
        with pytest.raises(PkiError):
            issue_pki(tmp_path / "x", bad)
    with pytest.raises(PkiError, match="--router-host"):
        issue_pki(tmp_path / "x", [1], router_hosts=["bad host"])


def test_pki_init_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pki"
    assert cli_main(["pki", "init", "--robots", "2", "--out", str(out)]) == 0
    assert "robot-1..robot-2" in capsys.readouterr().out
    before = (out / "robot-1.pem").read_bytes()
    assert cli_main(["pki", "init", "--robots", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already holds a PKI" in err[0] and "--force" in err[0]
    assert (out / "robot-1.pem").read_bytes() == before
    assert cli_main(["pki", "init", "--robots", "1", "--out", str(out), "--force"]) == 0
    assert load_roster(out) == [1] and (out / "robot-1.pem").read_bytes() != before
    assert not (out / "robot-2.pem").exists()  # nothing of the replaced PKI stays
    assert cli_main(["pki", "init", "--robots", "0", "--out", str(tmp_path / "q")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_a_node_refuses_mtls_flags_that_cannot_work(
    pki: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bus.process import OneLineParser, add_bus_flags, run_node

    parser = OneLineParser(prog="sweepteam robot")
    add_bus_flags(parser)
    parser.add_argument("--id", type=int)
    cases = [
        (["--connect", "tcp/127.0.0.1:9", "--security", "mtls", "--pki", str(pki)], "tls/HOST"),
        (["--connect", "tls/127.0.0.1:9"], "needs --security mtls"),
        (["--connect", "tls/127.0.0.1:9", "--security", "mtls"], "needs --pki"),
        (
            [
                "--connect",
                "tls/127.0.0.1:9",
                "--security",
                "mtls",
                "--pki",
                str(pki),
                "--zenoh-mode",
                "peer",
            ],
            "client mode",
        ),
        (
            ["--connect", "tls/127.0.0.1:9", "--security", "mtls", "--pki", str(pki), "--id", "9"],
            "no robot-9.pem",
        ),
        (["--connect", "tcp/127.0.0.1:9", "--pki", str(pki)], "tls/HOST"),  # --pki means mtls
        (["--connect", "tcp/127.0.0.1:9", "--security", "none", "--pki", str(pki)], "only for"),
    ]

    async def body(*_: object) -> int:
        raise AssertionError("never runs")

    for flags, text in cases:
        args = parser.parse_args(["--id", "1", "--namespace", "t", *flags])
        assert run_node(args, body, name="sweepteam robot 1") == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and text in lines[0], (flags, lines)

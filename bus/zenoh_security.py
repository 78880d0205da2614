"""Authentication and authorization on the bus: Zenoh's mutual TLS and the router's access
control, as json5 config pieces (docs/security.md).

`--security none` (the default) leaves the bus as it was: plain connections, anyone who reaches
the router may say anything. `--security mtls --pki DIR` makes every process present its own
certificate, issued by the team's CA (`sweepteam pki init`), on `tls/HOST:PORT` endpoints; the
router refuses a connection without one and applies `router_access_control(roster)`: default
deny, and each common name may declare, put, query and answer only what its role needs.

The PKI directory's layout (written by `deploy.pki`, read here)::

    ca.pem             the team CA's certificate (every process needs it)
    ca.key             the CA's private key (only `sweepteam pki` needs it; keep it elsewhere)
    roster.json        {"robots": [1, 2, ...]}: the robot ids certificates were issued for
    <name>.pem/.key    one certificate and private key per process, <name> its common name:
                       router, world, monitor, robot-<id>, observer

Pure: paths and dicts in, dicts out; nothing here opens a file but `load_roster`.
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus.keys import KeySpace

__all__ = [
    "NONE",
    "MTLS",
    "SECURITY_MODES",
    "SecurityError",
    "Security",
    "ca_file",
    "cert_file",
    "client_tls",
    "common_name",
    "is_loopback",
    "key_file",
    "load_roster",
    "roster_file",
    "router_access_control",
    "router_tls",
    "security_mode",
    "security_notes",
]

NONE, MTLS = "none", "mtls"
SECURITY_MODES = (NONE, MTLS)
ROLES = ("router", "world", "monitor", "robot", "observer")


class SecurityError(ValueError):
    """A security setting that cannot work; the message is one line."""


# --- names and files ---------------------------------------------------------------------


def common_name(role: str, robot: int | None = None) -> str:
    """The certificate common name of a process: `router`, `world`, `monitor`, `observer`,
    or `robot-<id>` (id >= 1)."""
    if role not in ROLES:
        raise SecurityError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
    if role != "robot":
        return role
    if isinstance(robot, bool) or not isinstance(robot, int) or robot < 1:
        raise SecurityError(f"a robot's id is an int >= 1, not {robot!r}")
    return f"robot-{robot}"


def ca_file(pki: Path) -> Path:
    return Path(pki) / "ca.pem"


def cert_file(pki: Path, name: str) -> Path:
    return Path(pki) / f"{name}.pem"


def key_file(pki: Path, name: str) -> Path:
    return Path(pki) / f"{name}.key"


def roster_file(pki: Path) -> Path:
    return Path(pki) / "roster.json"


def load_roster(pki: Path) -> list[int]:
    """The robot ids of the PKI in `pki` (its roster.json); SecurityError if unreadable."""
    path = roster_file(pki)
    try:
        doc = json.loads(path.read_text())
        robots = doc["robots"]
        if not isinstance(robots, list) or not all(
            isinstance(r, int) and not isinstance(r, bool) and r >= 1 for r in robots
        ):
            raise ValueError("'robots' is not a list of ids >= 1")
    except FileNotFoundError:
        raise SecurityError(f"--pki {pki}: no {path.name} (made by `sweepteam pki init`)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise SecurityError(f"--pki {pki}: bad {path.name}: {err}") from None
    return sorted(set(robots))


# --- endpoints ---------------------------------------------------------------------------


def _host(endpoint: str) -> tuple[str, str]:
    """(protocol, host) of `proto/HOST:PORT[#...]` (host without brackets)."""
    protocol, _, address = endpoint.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]
    if protocol.startswith("unixsock") or protocol == "vsock":
        return protocol, address
    host = address.rpartition(":")[0] if ":" in address else address
    return protocol, host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    """Whether `endpoint` can only be reached from this machine (127.0.0.0/8, ::1, localhost,
    or a unix socket)."""
    protocol, host = _host(endpoint)
    if protocol.startswith("unixsock"):
        return True
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True, slots=True)
class Security:
    """How one process secures its Zenoh session: `mode` none or mtls, its PKI directory and
    its certificate's common name."""

    mode: str = NONE
    pki: Path | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if self.mode not in SECURITY_MODES:
            raise SecurityError(f"--security must be one of {', '.join(SECURITY_MODES)}")
        if self.mode == MTLS and self.pki is None:
            raise SecurityError("--security mtls needs --pki DIR (made by `sweepteam pki init`)")
        if self.mode == NONE and self.pki is not None:
            raise SecurityError("--pki is only for --security mtls")

    @property
    def enabled(self) -> bool:
        return self.mode == MTLS

    def check_endpoints(self, endpoints: Iterable[str], *, zenoh_mode: str | None) -> None:
        """With mtls: every endpoint is tls/..., and the process is a client (peers would talk
        past the router, whose access control is the authorization)."""
        if not self.enabled:
            for endpoint in endpoints:
                if endpoint.startswith(("tls/", "quic/")):
                    raise SecurityError(f"{endpoint}: a tls endpoint needs --security mtls")
            return
        if zenoh_mode == "peer":
            raise SecurityError(
                "--security mtls works in client mode only: peers talk to each other past "
                "the router's access control"
            )
        for endpoint in endpoints:
            if not endpoint.startswith("tls/"):
                raise SecurityError(
                    f"{endpoint}: with --security mtls every endpoint is tls/HOST:PORT"
                )

    def files(self) -> list[Path]:
        """The files this process reads: the CA's certificate, its own certificate and key."""
        if not self.enabled:
            return []
        assert self.pki is not None
        return [ca_file(self.pki), cert_file(self.pki, self.name), key_file(self.pki, self.name)]

    def check_files(self) -> None:
        """SecurityError naming the first missing file."""
        for path in self.files():
            if not path.is_file():
                raise SecurityError(f"--pki {self.pki}: no {path.name} for {self.name}")


def security_mode(security: str | None, pki: Path | None) -> str:
    """The mode `--security` and `--pki` ask for: as given, else mtls when a PKI is given."""
    if security is None:
        return MTLS if pki is not None else NONE
    return security


def security_notes(
    security: Security, *, listen: Sequence[str], zenoh_mode: str | None
) -> list[str]:
    """The lines a process prints at start: with none, that it runs without security, and a
    warning for each listener reachable from other machines."""
    if security.enabled:
        return []
    notes = [
        "security none: no authentication, no access control (for one machine; "
        "--security mtls --pki DIR otherwise)"
    ]
    # A peer with no --listen keeps Zenoh's default listener, on every interface.
    listeners = list(listen) or (["tcp/[::]:0"] if zenoh_mode == "peer" else [])
    for endpoint in listeners:
        if not is_loopback(endpoint):
            notes.append(
                f"warning: listening on {endpoint} without security: anyone who reaches it "
                "can read and forge every message"
            )
    return notes


# --- Zenoh config pieces (key -> value, for zenoh.Config.insert_json5) -------------------


def client_tls(security: Security) -> dict[str, Any]:
    """What a client session needs: its certificate for the router, the CA to check the
    router's, and tls as the only protocol."""
    if not security.enabled:
        return {}
    assert security.pki is not None
    pki = security.pki.resolve()  # the session may resolve paths elsewhere than we do
    return {
        "transport/link/protocols": ["tls"],
        "transport/link/tls/root_ca_certificate": str(ca_file(pki)),
        "transport/link/tls/connect_private_key": str(key_file(pki, security.name)),
        "transport/link/tls/connect_certificate": str(cert_file(pki, security.name)),
        "transport/link/tls/enable_mtls": True,  # without it the client sends no certificate
        "transport/link/tls/verify_name_on_connect": True,
    }


def router_tls(security: Security, namespace: str) -> dict[str, Any]:
    """What the router needs: its certificate for listening and for joining other routers,
    client certificates required and checked against the CA, and the access control generated
    from the PKI's roster."""
    if not security.enabled:
        return {}
    assert security.pki is not None
    pki = security.pki.resolve()
    roster = load_roster(pki)
    return {
        "transport/link/protocols": ["tls"],
        "transport/link/tls/root_ca_certificate": str(ca_file(pki)),
        "transport/link/tls/listen_private_key": str(key_file(pki, security.name)),
        "transport/link/tls/listen_certificate": str(cert_file(pki, security.name)),
        "transport/link/tls/connect_private_key": str(key_file(pki, security.name)),
        "transport/link/tls/connect_certificate": str(cert_file(pki, security.name)),
        "transport/link/tls/verify_name_on_connect": True,
        "transport/link/tls/enable_mtls": True,
        "access_control": router_access_control(roster, KeySpace(namespace)),
    }


# --- the router's access control -----------------------------------------------------------

# Zenoh's ACL message kinds. A rule applies on the router to what comes in from a subject
# (ingress) or goes out to it (egress); a key expression in a rule must include the message's.
PUT, SUB, QUERY, REPLY, QUERYABLE = (
    "put",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
)
TOKEN, LIVE_SUB, LIVE_QUERY = (
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
IN, OUT = "ingress", "egress"


def router_access_control(roster: Iterable[int], keys: KeySpace) -> dict[str, Any]:
    """The router's `access_control` for a team of robots `roster` under `keys`: default deny,
    subjects by certificate common name, and for each role the messages it needs (pure).

    - robot k: puts robot/k/{pose,claim,reserve,status} and near/*/*/k; holds alive/k/*;
      answers robot/k/model; queries world/sense/k, world/move/k, monitor/model, its peers'
      robot/*/model; receives the peers' robot messages, world/tick and monitor/result.
    - world: puts world/tick, world/log; answers world/{sense,move}/*, world/{info,log};
      receives the reservations, monitor/result and every liveliness token.
    - monitor: puts monitor/result; holds alive/0/*; answers monitor/model; queries world/info,
      world/log, robot/*/model; receives everything the team publishes.
    - observer: subscribes to anything of the team and watches liveliness; queries world/info
      and monitor/model (the launcher follows the coverage through it); puts nothing.
    - router: another router of a mesh (`sweepteam lab`) carries everything of the team both
      ways; each router holds its own clients to their roles, so a router trusts its peers.
    """
    robots = sorted(set(roster))
    if any(isinstance(r, bool) or not isinstance(r, int) or r < 1 for r in robots):
        raise SecurityError(f"robot ids are ints >= 1, not {robots!r}")
    root = keys.root
    team = f"{root}/**"
    robot_msgs = f"{root}/robot/*/*"
    alive_all = f"{root}/alive/**"
    world_queries = [
        keys.all_world_sense(),
        keys.all_world_move(),
        keys.world_info(),
        keys.world_log(),
    ]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> str:
        rules.append(
            {
                "id": rid,
                "permission": "allow",
                "flows": [flow],
                "messages": list(messages),
                "key_exprs": list(key_exprs),
            }
        )
        return rid

    def grant(name: str, rule_ids: list[str]) -> None:
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": rule_ids, "subjects": [name]})

    # Receiving (egress) is granted wide for every team member: what it may see is not secret
    # within the team; what it may *say* (ingress) is narrow. The peers' declarations must
    # reach a client too: a publisher that hears of no subscriber stops sending.
    receive = rule("receive", OUT, [PUT, REPLY, TOKEN, SUB, QUERYABLE], [team])
    liveliness = rule("watch-liveliness", IN, [LIVE_SUB, LIVE_QUERY], [alive_all])
    answered = rule("be-queried", OUT, [QUERY], [team])  # queries reach only what one serves

    for k in robots:
        name = common_name("robot", k)
        own = [keys.robot(k, kind) for kind in ("pose", "claim", "reserve", "status")]
        own.append(keys.near_of(k))  # its reservations by zone (the near exchange)
        grant(
            name,
            [
                receive,
                liveliness,
                answered,
                rule(f"{name}-put", IN, [PUT], own),
                rule(f"{name}-token", IN, [TOKEN], [keys.alive_of(k)]),
                rule(f"{name}-serve", IN, [QUERYABLE, REPLY], [keys.robot_model(k)]),
                rule(
                    f"{name}-subscribe",
                    IN,
                    [SUB],
                    [robot_msgs, keys.all_near(), keys.world_tick(), keys.monitor_result()],
                ),
                rule(
                    f"{name}-query",
                    IN,
                    [QUERY],
                    [
                        keys.world_sense(k),
                        keys.world_move(k),
                        keys.monitor_model(),
                        keys.all_robot_models(),
                    ],
                ),
            ],
        )
    grant(
        "world",
        [
            receive,
            liveliness,
            answered,
            rule("world-put", IN, [PUT], [keys.world_tick(), keys.world_log()]),
            rule("world-serve", IN, [QUERYABLE, REPLY], world_queries),
            rule(
                "world-subscribe", IN, [SUB], [robot_msgs, keys.all_near(), keys.monitor_result()]
            ),
        ],
    )
    grant(
        "monitor",
        [
            receive,
            liveliness,
            answered,
            rule("monitor-put", IN, [PUT], [keys.monitor_result()]),
            rule("monitor-token", IN, [TOKEN], [keys.alive_of(0)]),
            rule("monitor-serve", IN, [QUERYABLE, REPLY], [keys.monitor_model()]),
            rule("monitor-subscribe", IN, [SUB], [team]),
            rule(
                "monitor-query",
                IN,
                [QUERY],
                [keys.world_info(), keys.world_log(), keys.all_robot_models()],
            ),
        ],
    )
    grant(
        "observer",
        [
            rule("observer-receive", OUT, [PUT, REPLY, TOKEN, SUB, QUERYABLE], [team]),
            liveliness,
            rule("observer-subscribe", IN, [SUB], [team]),
            rule("observer-query", IN, [QUERY], [keys.world_info(), keys.monitor_model()]),
        ],
    )
    everything = [PUT, SUB, QUERY, REPLY, QUERYABLE, TOKEN, LIVE_SUB, LIVE_QUERY]
    grant(
        "router",
        [
            rule("router-in", IN, everything, [team]),
            rule("router-out", OUT, everything, [team]),
        ],
    )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }

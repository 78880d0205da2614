"""What a team of `deploy.launcher.Team` is started with: `TeamConfig`, checked on creation.

A bad value is a `ConfigError` of one line (the command's exit 2), before any process starts.
"""

from __future__ import annotations

import sys
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from agents.options import RobotOptions
from bus.options import default_of
from deploy.errors import ConfigError
from deploy.scenario import Scenario
from deploy.supervisor import RestartPolicy
from sim_world.monitor_core import MonitorOptions
from sim_world.world_core import WorldOptions
from sim_world.world_node import MAX_LOCKSTEP_TEAM


def check_listen(endpoint: str, security: str = "none") -> str:
    """`endpoint` if the router can listen there and we can tell when it does: `tcp/HOST:PORT`
    or `unixsock-stream/PATH`, `tls/HOST:PORT` with mtls; else ConfigError naming the problem."""
    protocol, _, address = endpoint.partition("/")
    mtls = security == "mtls"
    if protocol == "unixsock-stream" and address and not mtls:
        return endpoint
    if protocol == ("tls" if mtls else "tcp"):
        host, _, port = address.rpartition(":")
        if host and port.isdigit() and 0 < int(port) < 65536:
            return endpoint
    shown = "tls/HOST:PORT" if mtls else "tcp/HOST:PORT or unixsock-stream/PATH"
    raise ConfigError(f"--listen {endpoint!r}: expected {shown}")


@dataclass(slots=True, kw_only=True)
class TeamConfig:
    scenario: Scenario
    out_dir: Path
    # Defaults are the roles' own (agents.options.RobotOptions, sim_world.world_core.WorldOptions).
    mode: str = default_of(RobotOptions, "mode")
    step_period_s: float = default_of(RobotOptions, "step_period_s")
    namespace: str = field(default_factory=lambda: f"sweepteam-{uuid.uuid4().hex[:8]}")
    listen: str | None = None  # default: tcp/127.0.0.1:<free port>
    timeout_s: float = 0.0  # the monitor's timeout (0: none)
    corner_rule: str = default_of(RobotOptions, "corner_rule")
    strategy: str = default_of(RobotOptions, "strategy")
    zenoh_config: str | None = None
    zenoh_mode: str | None = None  # world, monitor and robots: client (default) or peer
    tick_timeout_s: float = default_of(WorldOptions, "tick_timeout_s")
    phase_timeout_s: float | None = None  # robots: None is RobotOptions' default
    log_level: str = "INFO"
    python: str = sys.executable
    # per robot: extra flags (e.g. ["--chaos", "drop=0.1,families=pose,seed=3"]) and another
    # endpoint to connect to (e.g. a fault proxy in front of the router)
    robot_args: dict[int, list[str]] = field(default_factory=dict)
    robot_connect: dict[int, str] = field(default_factory=dict)
    start_gap_s: float = 0.0  # pause between starting one role and the next (a late router, say)
    # none, or mtls: a throw-away PKI in <out>/pki (or `pki`'s), TLS and the router's ACL
    security: str = "none"
    pki: Path | None = None  # with mtls: an existing team PKI (its roster must hold the robots)
    router_env: dict[str, str] = field(default_factory=dict)  # e.g. RUST_LOG for its decisions
    # the ids the world places (its --roster); empty: 1..the scenario's robots
    roster: tuple[int, ...] = ()
    # restart a crashed world or monitor (deploy/supervisor.py); never by default here
    restart: RestartPolicy = field(default_factory=RestartPolicy)
    # a robot not joined this long after the world answered the monitor is absent (the world
    # also starts a lockstep clock without it by then)
    join_timeout_s: float = default_of(MonitorOptions, "join_timeout_s")
    figure_format: str = "png"  # the monitor's coverage.<format>
    # lockstep: all-to-all reservations, or near (zones; world and robots alike, bus.zones)
    exchange: str = default_of(RobotOptions, "exchange")
    zone_cells: int = default_of(RobotOptions, "zone_cells")

    def __post_init__(self) -> None:
        if self.security not in ("none", "mtls"):
            raise ConfigError(f"--security must be none or mtls, not {self.security!r}")
        if self.security == "mtls" and self.zenoh_mode == "peer":
            raise ConfigError("--security mtls needs client mode: peers talk past the router's ACL")
        if self.listen is not None:
            check_listen(self.listen, self.security)
        if not self.join_timeout_s > 0:
            raise ConfigError(f"--join-timeout must be positive, not {self.join_timeout_s}")
        robots = len(self.scenario.starts)
        if self.mode == "lockstep" and robots > MAX_LOCKSTEP_TEAM:
            raise ConfigError(
                f"a lockstep team has at most {MAX_LOCKSTEP_TEAM} robots, not {robots}"
                " (--mode free has no such limit)"
            )

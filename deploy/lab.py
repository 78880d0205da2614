"""`sweepteam lab`: one team spread over emulated hosts, a Zenoh router on each.

```
sweepteam lab --hosts 3 --map office --robots 6 --out out/lab1
sweepteam lab --hosts 3 --map office --robots 6 --security mtls --partition host2@20:10 \
    --out out/lab2
```

The hosts are network namespaces on one bridge (`deploy.lab_net`). Each host runs a router (the
Python one, `bus.router`, started with ``ip netns exec``) listening on its own address, port
7447; the routers form a full mesh (router k dials every router j < k), so that cutting one host
leaves every other pair linked directly; in a chain, cutting a middle host would split the rest.
Every process connects to its own host's router. The launcher, outside the namespaces, follows
the team through the world's host's router.

Placement: the world and the monitor on host1, robot k on host ((k mod N) + 1), i.e. robots
round-robin from host2, so that a cut host other than host1 holds robots only (host1 holds the
team's clock; cutting it stops every robot by design). ``--place world=host2,robot3=host1``
moves any of them.

``--partition HOST@T:D`` cuts a host's link T s after the first tick for D s; ``--slow
HOST[:MS]`` routes that host's router-to-router links through `deploy.fault_proxy` processes in
its namespace, which hold every byte MS ms (default 50) each way. processes.json gives every
process its host, namespace and address, and the network, the mesh and the partitions (`lab`).
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import sys
import time
from dataclasses import dataclass, field

from bus.codec import DropCounter
from bus.schemas import Tick
from deploy.errors import ConfigError
from deploy.lab_net import LabNetwork, host_name
from deploy.launcher import ProcessInfo, Team
from deploy.team_config import TeamConfig

__all__ = [
    "LabTeam",
    "Partition",
    "Placement",
    "ROUTER_PORT",
    "parse_partition",
    "parse_placement",
    "parse_slow",
]

ROUTER_PORT = 7447
PROXY_PORT_BASE = 7600  # host k's proxy towards host j listens on PROXY_PORT_BASE + j
DEFAULT_SLOW_MS = 50.0


@dataclass(frozen=True, slots=True)
class Placement:
    """Which host (1..hosts) each process runs on."""

    hosts: int
    world: int = 1
    monitor: int = 1
    robots: dict[int, int] = field(default_factory=dict)  # explicit ones; others round-robin

    def host_of(self, role: str, robot: int | None = None) -> int:
        if role == "world":
            return self.world
        if role == "monitor":
            return self.monitor
        assert robot is not None
        return self.robots.get(robot, robot % self.hosts + 1)

    def robots_on(self, host: int, robots: int) -> list[int]:
        return [r for r in range(1, robots + 1) if self.host_of("robot", r) == host]


def _parse_host(text: str, hosts: int, flag: str, item: str) -> int:
    match = re.fullmatch(r"host(\d+)", text)
    if match is None or not 1 <= int(match[1]) <= hosts:
        raise ConfigError(f"{flag} {item!r}: no host {text!r} (host1..host{hosts})")
    return int(match[1])


def parse_placement(spec: str | None, hosts: int, robots: int) -> Placement:
    """`--place world=host1,monitor=host2,robot3=host1` (None: the default placement)."""
    world = monitor = 1
    explicit: dict[int, int] = {}
    for item in (part.strip() for part in (spec or "").split(",")):
        if not item:
            continue
        role, sep, host = item.partition("=")
        if not sep:
            raise ConfigError(f"--place {item!r}: expected ROLE=HOST, e.g. world=host1")
        k = _parse_host(host.strip(), hosts, "--place", item)
        role = role.strip()
        robot = re.fullmatch(r"robot(\d+)", role)
        if role == "world":
            world = k
        elif role == "monitor":
            monitor = k
        elif robot is not None and 1 <= int(robot[1]) <= robots:
            explicit[int(robot[1])] = k
        else:
            raise ConfigError(
                f"--place {item!r}: the role is world, monitor or robot1..robot{robots}"
            )
    return Placement(hosts, world, monitor, explicit)


@dataclass(frozen=True, slots=True)
class Partition:
    host: int
    at_s: float  # after the first tick
    for_s: float


def parse_partition(text: str, hosts: int) -> Partition:
    """`--partition host2@20:10`: host2 cut off 20 s after the first tick, for 10 s."""
    match = re.fullmatch(r"([^@]+)@(\d+(?:\.\d*)?):(\d+(?:\.\d*)?)", text.strip())
    if match is None or float(match[3]) <= 0:
        raise ConfigError(f"--partition {text!r}: expected HOST@T:D with D > 0, e.g. host2@20:10")
    return Partition(
        _parse_host(match[1], hosts, "--partition", text), float(match[2]), float(match[3])
    )


def parse_slow(text: str, hosts: int) -> tuple[int, float]:
    """`--slow host3` or `--slow host3:80`: (host, latency in ms)."""
    host, _, ms = text.strip().partition(":")
    try:
        latency = float(ms) if ms else DEFAULT_SLOW_MS
    except ValueError:
        latency = -1.0
    if not 0 <= latency <= 10_000:
        raise ConfigError(f"--slow {text!r}: expected HOST or HOST:MS with 0 <= MS <= 10000")
    return _parse_host(host, hosts, "--slow", text), latency


class LabTeam(Team):
    """A Team whose processes run on the hosts of a LabNetwork that is up."""

    def __init__(
        self,
        config: TeamConfig,
        lab: LabNetwork,
        placement: Placement | None = None,
        *,
        partitions: list[Partition] | tuple[Partition, ...] = (),
        slow: dict[int, float] | None = None,
    ) -> None:
        self.lab = lab
        self.placement = placement or Placement(lab.hosts)
        self.partitions = list(partitions)
        self.slow = dict(slow or {})
        self.protocol = "tls" if config.security == "mtls" else "tcp"
        config.listen = self.router_endpoint(self.placement.world)
        for robot in range(1, len(config.scenario.starts) + 1):
            config.robot_connect.setdefault(robot, self.router_endpoint(self.host_of(robot)))
        super().__init__(config)
        self.router_hosts = tuple(lab.address(k) for k in range(1, lab.hosts + 1))
        self.events: list[dict] = []
        self.first_tick_at: float | None = None  # monotonic
        self._tick_drops = DropCounter("lab")
        self._tick_watch: object | None = None
        self._schedule: asyncio.Task | None = None
        self._first_tick = asyncio.Event()

    def host_of(self, robot: int) -> int:
        return self.placement.host_of("robot", robot)

    def router_endpoint(self, k: int) -> str:
        return f"{self.protocol}/{self.lab.address(k)}:{ROUTER_PORT}"

    def connect_for(self, role: str) -> str | None:
        return self.router_endpoint(self.placement.host_of(role))

    # -- the plan ---------------------------------------------------------------------------

    def _on_host(self, info: ProcessInfo, k: int) -> ProcessInfo:
        info.argv = [*self.lab.exec_prefix(k), *info.argv]
        info.host, info.netns, info.address = host_name(k), self.lab.netns(k), self.lab.address(k)
        return info

    def mesh(self) -> list[dict]:
        """One link per pair of routers: k dials j < k, directly or through a slow host's proxy."""
        links = []
        for k in range(2, self.lab.hosts + 1):
            for j in range(1, k):
                link = {"from": host_name(k), "to": host_name(j), "dial": self.router_endpoint(j)}
                slow = k if k in self.slow else j if j in self.slow else None
                if slow is not None:
                    other = j if slow == k else k
                    port = PROXY_PORT_BASE + other
                    link["dial"] = f"{self.protocol}/{self.lab.address(slow)}:{port}"
                    link["proxy"] = {
                        "host": host_name(slow),
                        "listen": f"{self.lab.address(slow)}:{port}",
                        "target": f"{self.lab.address(j)}:{ROUTER_PORT}",
                        "latency_ms": self.slow[slow],
                    }
                links.append(link)
        return links

    def planned(self) -> list[ProcessInfo]:
        c, logs = self.config, self.out_dir / "logs"
        plan: list[ProcessInfo] = []
        links = self.mesh()
        for link in links:
            proxy = link.get("proxy")
            if proxy is not None:
                argv = [c.python, "-m", "deploy.fault_proxy", "--listen", proxy["listen"]]
                argv += [
                    "--target",
                    proxy["target"],
                    "--latency",
                    f"{proxy['latency_ms'] / 1000:g}",
                ]
                name = f"proxy-{link['from']}-{link['to']}"
                info = ProcessInfo("proxy", None, argv, logs / f"{name}.log")
                plan.append(self._on_host(info, int(proxy["host"].removeprefix("host"))))
        for k in range(1, self.lab.hosts + 1):
            argv = [c.python, "-m", "bus.router", "--listen", self.router_endpoint(k)]
            for link in links:
                if link["from"] == host_name(k):
                    argv += ["--connect", link["dial"]]
            if self.pki is not None:
                argv += [*self._security_args(), "--namespace", c.namespace]
            plan.append(
                self._on_host(ProcessInfo("router", None, argv, logs / f"router{k}.log"), k)
            )
        for info in super().planned():
            if info.role != "router":
                plan.append(self._on_host(info, self.placement.host_of(info.role, info.robot)))
        return plan

    def add_robot(self, robot: int, start: tuple[int, int]) -> ProcessInfo:
        k = self.host_of(robot)
        self.config.robot_connect.setdefault(robot, self.router_endpoint(k))
        log = self.out_dir / "logs" / f"robot{robot}.log"
        return self.spawn(
            self._on_host(ProcessInfo("robot", robot, self._robot_argv(robot, start), log), k)
        )

    def processes_extra(self) -> dict:
        robots = len(self.config.scenario.starts)
        return {
            "lab": {
                **self.lab.describe(),
                "routers": "full mesh: router k dials every router j < k",
                "mesh": self.mesh(),
                "placement": {
                    host_name(k): [
                        *(["world"] if self.placement.world == k else []),
                        *(["monitor"] if self.placement.monitor == k else []),
                        *(f"robot{r}" for r in self.placement.robots_on(k, robots)),
                    ]
                    for k in range(1, self.lab.hosts + 1)
                },
                "observer": self.listen,
                "events": self.events,
            }
        }

    # -- life -------------------------------------------------------------------------------

    async def start(self, order: list[str] | None = None) -> None:
        roles = order or ["router", "world", "monitor", "robot"]
        await super().start(["proxy", *roles] if "router" in roles else roles)
        if self.partitions:
            self._schedule = asyncio.ensure_future(self._partition_all())

    async def _wait_router(self, timeout_s: float = 10.0) -> None:
        for info in self.processes:
            if info.role in ("router", "proxy") and info.returncode() is None:
                listen = info.argv[info.argv.index("--listen") + 1]
                endpoint = listen if "/" in listen else f"tcp/{listen}"
                await self.wait_listening(info, endpoint, timeout_s)

    async def _open_observer(self) -> None:
        from bus.transport import subscribe_messages

        await super()._open_observer()
        assert self._observer is not None

        def on_tick(_key: str, msg: object) -> None:
            if isinstance(msg, Tick) and self.first_tick_at is None:
                self.first_tick_at = time.monotonic()
                self._first_tick.set()

        self._tick_watch = subscribe_messages(
            self._observer, self.keys.world_tick(), on_tick, drops=self._tick_drops
        )

    def note(self, event: str, k: int, **detail: object) -> None:
        robots = self.placement.robots_on(k, len(self.config.scenario.starts))
        since = time.monotonic() - self.first_tick_at if self.first_tick_at else None
        row = {"event": event, "host": host_name(k), "t_s": since and round(since, 3)}
        self.events.append({**row, "robots": robots, "at": round(time.time(), 3), **detail})
        who = ", ".join(f"robot {r}" for r in robots) or "no robot"
        print(f"lab: {event} {host_name(k)} ({who}) at {since or 0:.1f} s", file=sys.stderr)
        self.write_processes()

    async def _partition_all(self) -> None:
        await self._first_tick.wait()
        await asyncio.gather(*(self._partition(p) for p in self.partitions))

    async def _partition(self, p: Partition) -> None:
        assert self.first_tick_at is not None
        await asyncio.sleep(max(0.0, self.first_tick_at + p.at_s - time.monotonic()))
        self.lab.partition(p.host)
        self.note("partition", p.host, seconds=p.for_s)
        await asyncio.sleep(p.for_s)
        self.lab.heal(p.host)
        self.note("heal", p.host)

    async def close(self) -> None:
        if self._schedule is not None:
            self._schedule.cancel()
            with contextlib.suppress(BaseException):
                await self._schedule
        if self._tick_watch is not None:
            with contextlib.suppress(Exception):
                self._tick_watch.close()  # type: ignore[attr-defined]
        await super().close()

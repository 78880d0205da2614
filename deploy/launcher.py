"""Start a whole team as separate OS processes, as a library first (`launch_team`) and a command
second (`sweepteam run`).

```python
async with launch_team(map="fig6", robots=4, placement="corners", mode="lockstep") as team:
    await team.wait_until(coverage=0.5)
    team.kill(robot=2)              # by pid, SIGKILL; also stop/resume/restart
    result = await team.wait_done(timeout_s=60)
    assert result.coverage == 1.0
```

The launcher starts a Zenoh router (a Python session in router mode), the world, the monitor
and one process per robot, each with its own log file under `<out>/logs/`, and writes
`<out>/processes.json` (role, robot id, pid) as soon as they are started. Leaving the context,
a timeout, Ctrl-C or SIGTERM stops every process it started (SIGTERM, then SIGKILL after a grace
period), and only those, by pid.
What a team is started with is `deploy.team_config.TeamConfig`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path

from agents.options import RobotOptions
from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.options import default_of, option_argv
from bus.router import free_tcp_port
from bus.snapshot import fetch_model
from bus.transport import Transport, TransportError
from deploy.errors import LaunchError
from deploy.kernels_build import ensure_bytecode
from deploy.scenario import build_scenario, map_spec
from deploy.supervisor import Supervisor, lost_monitor_result
from deploy.team_config import TeamConfig
from sim_world.maps import reachable_mask
from sim_world.monitor_core import MonitorOptions
from sim_world.world_core import WorldOptions

STOP_GRACE_S = 2.0
# A monitor stopped mid-run writes the partial result first: coverage.png of a large map takes
# a few seconds to draw.
MONITOR_STOP_GRACE_S = 15.0


@dataclass(slots=True)
class ProcessInfo:
    role: str  # router | world | monitor | robot
    robot: int | None
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen | None = None
    started_at: float = 0.0
    # on an emulated host of `sweepteam lab` (deploy/lab.py): its name, namespace and address
    host: str | None = None
    netns: str | None = None
    address: str | None = None

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.poll()


@dataclass(frozen=True, slots=True)
class RunOutcome:
    """What `wait_done` gives: the monitor's exit code and its result.json."""

    exit_code: int
    result: dict
    out_dir: Path

    @property
    def coverage(self) -> float:
        return float(self.result.get("coverage", 0.0))

    @property
    def collisions(self) -> int:
        return int(self.result.get("collisions", -1))

    @property
    def complete(self) -> bool:
        return self.coverage >= 1.0


class Team:
    """A running team: its processes, a view of its progress, and fault injection by pid."""

    def __init__(self, config: TeamConfig) -> None:
        self.config = config
        self.out_dir = config.out_dir
        protocol = "tls" if config.security == "mtls" else "tcp"
        self.listen = config.listen or f"{protocol}/127.0.0.1:{free_tcp_port()}"
        mtls = config.security == "mtls"
        self.pki = (config.pki or config.out_dir / "pki") if mtls else None
        self.pki_issue_s = 0.0  # how long issuing the throw-away PKI took
        self.router_hosts: tuple[str, ...] = ()  # names the router's certificate holds
        self.keys = KeySpace(config.namespace)
        self.processes: list[ProcessInfo] = []
        self._observer: Transport | None = None
        self._coverage = 0.0
        self.covered_seen = (0, 0.0)  # the monitor's last snapshot: (covered cells, when)
        self._poller: asyncio.Task | None = None
        self.drops = DropCounter("launcher")
        self.supervisor = Supervisor(self, config.restart)
        self._supervising: asyncio.Task | None = None

    # -- starting ---------------------------------------------------------------------------

    def _bus_args(self, connect: str | None = None) -> list[str]:
        args = [
            "--connect",
            connect or self.listen,
            "--namespace",
            self.config.namespace,
            "--log-level",
            self.config.log_level,
        ]
        if self.config.zenoh_config:
            args += ["--zenoh-config", self.config.zenoh_config]
        if self.config.zenoh_mode:
            args += ["--zenoh-mode", self.config.zenoh_mode]
        return args + self._security_args()

    def _security_args(self) -> list[str]:
        return [] if self.pki is None else ["--security", "mtls", "--pki", str(self.pki)]

    def client_settings(self, name: str = "observer") -> dict:
        """Zenoh settings for a client of this team holding certificate `name` (with mtls;
        empty otherwise): pass them to `open_zenoh(settings=...)`."""
        from bus.zenoh_security import Security, client_tls

        return {} if self.pki is None else client_tls(Security("mtls", self.pki, name))

    def issue_pki(self) -> None:
        """With mtls: a throw-away PKI for this team in <out>/pki (replacing an earlier one)."""
        if self.pki is None or self.config.pki is not None:
            return
        from deploy.pki import issue_pki

        started = time.perf_counter()
        robots = range(1, len(self.config.scenario.starts) + 1)
        issue_pki(self.pki, robots, router_hosts=self.router_hosts, days=2, force=True)
        self.pki_issue_s = time.perf_counter() - started

    def _robot_argv(self, robot: int, start: tuple[int, int] | None) -> list[str]:
        c = self.config
        phase_timeout = {} if c.phase_timeout_s is None else {"phase_timeout_s": c.phase_timeout_s}
        options = RobotOptions(
            mode=c.mode,
            step_period_s=c.step_period_s,
            corner_rule=c.corner_rule,
            strategy=c.strategy,
            exchange=c.exchange,
            zone_cells=c.zone_cells,
            **phase_timeout,
        )
        argv = [
            c.python,
            "-m",
            "agents.robot_node",
            *self._bus_args(c.robot_connect.get(robot)),
            "--id",
            str(robot),
            *option_argv(options, always=("mode", "strategy")),
        ]
        if start is not None:
            argv += ["--start", f"{start[0]},{start[1]}"]
        return argv + list(c.robot_args.get(robot, []))

    def connect_for(self, role: str) -> str | None:
        """The router the world or the monitor connects to (None: `listen`)."""
        return None

    def add_robot(self, robot: int, start: tuple[int, int]) -> ProcessInfo:
        """Start one more robot mid-run (a late joiner)."""
        log = self.out_dir / "logs" / f"robot{robot}.log"
        return self.spawn(ProcessInfo("robot", robot, self._robot_argv(robot, start), log))

    def planned(self) -> list[ProcessInfo]:
        c, s = self.config, self.config.scenario
        logs = self.out_dir / "logs"
        router = [c.python, "-m", "bus.router", "--listen", self.listen]
        if c.zenoh_config:
            router += ["--config", c.zenoh_config]
        if self.pki is not None:
            router += [*self._security_args(), "--namespace", c.namespace]
        world_options = WorldOptions(
            mode=c.mode,
            expected_robots=s.robots,
            tick_timeout_s=c.tick_timeout_s,
            roster=c.roster,
            join_timeout_s=c.join_timeout_s,
            exchange=c.exchange,
            zone_cells=c.zone_cells,
        )
        world = [
            c.python,
            "-m",
            "sim_world.world_node",
            *self._bus_args(self.connect_for("world")),
            "--map",
            map_spec(s.grid_map),
            *option_argv(world_options, always=("mode", "expected_robots")),
        ]
        monitor_options = MonitorOptions(
            out_dir=self.out_dir,
            map_spec=map_spec(s.grid_map),
            expected_robots=s.robots,
            seed=s.seed,
            placement=s.placement,
            strategy=c.strategy,
            quiet=True,
            timeout_s=c.timeout_s or 0.0,
            join_timeout_s=c.join_timeout_s,
            figure_format=c.figure_format,
        )
        monitor = [
            c.python,
            "-m",
            "sim_world.monitor_node",
            *self._bus_args(self.connect_for("monitor")),
            *option_argv(monitor_options),
        ]
        plan = [
            ProcessInfo("router", None, router, logs / "router.log"),
            ProcessInfo("world", None, world, logs / "world.log"),
            ProcessInfo("monitor", None, monitor, logs / "monitor.log"),
        ]
        for k, start in enumerate(s.starts, start=1):
            plan.append(ProcessInfo("robot", k, self._robot_argv(k, start), logs / f"robot{k}.log"))
        return plan

    def spawn(self, info: ProcessInfo) -> ProcessInfo:
        info.log_path.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        if info.role == "router":
            env.update(self.config.router_env)
        with info.log_path.open("ab") as log:
            info.popen = subprocess.Popen(
                info.argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,  # Ctrl-C on a terminal reaches the launcher only
            )
        info.started_at = time.time()
        if info not in self.processes:
            self.processes.append(info)
        self.write_processes()
        return info

    def write_processes(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        rows = [
            {
                "role": p.role,
                "robot": p.robot,
                "pid": p.pid,
                **({"host": p.host, "netns": p.netns, "address": p.address} if p.host else {}),
                "argv": p.argv,
                "log": str(p.log_path),
                "started_at": round(p.started_at, 3),
            }
            for p in self.processes
        ]
        doc = {"namespace": self.config.namespace, "router": self.listen, "processes": rows}
        doc.update(self.processes_extra())
        if self.supervisor.history:
            doc["restarts"] = self.supervisor.history
        tmp = self.out_dir / "processes.json.tmp"
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(self.out_dir / "processes.json")

    def processes_extra(self) -> dict:
        """More of processes.json (a lab's hosts and links); nothing here."""
        return {}

    async def start(self, order: list[str] | None = None) -> None:
        """Start every process; `order` (roles, e.g. ["robot", "monitor", "world", "router"])
        scrambles the start order to prove that nobody depends on it."""
        self.issue_pki()
        ensure_bytecode()  # a team's processes start from .pyc, even where none is written
        plan = self.planned()
        roles = order or ["router", "world", "monitor", "robot"]
        for i, role in enumerate(roles):
            if i and self.config.start_gap_s > 0:
                await asyncio.sleep(self.config.start_gap_s)
            for info in (p for p in plan if p.role == role):
                self.spawn(info)
            if role == "router":
                await self._wait_router()
        await self._open_observer()
        self._supervising = asyncio.ensure_future(self.supervisor.run())

    async def _wait_router(self, timeout_s: float = 10.0) -> None:
        router = next(p for p in self.processes if p.role == "router")
        await self.wait_listening(router, self.listen, timeout_s)

    async def wait_listening(self, info: ProcessInfo, endpoint: str, timeout_s: float) -> None:
        """Until process `info` (a router, a proxy) accepts connections on `endpoint`."""
        protocol, address = endpoint.split("/", 1)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if info.returncode() is not None:
                raise LaunchError(
                    f"the {info.role} exited with {info.returncode()}; see {info.log_path}"
                )
            with contextlib.suppress(OSError):
                if protocol == "unixsock-stream":
                    _, writer = await asyncio.open_unix_connection(address)
                else:
                    host, port = address.rsplit(":", 1)
                    _, writer = await asyncio.open_connection(
                        host if host != "0.0.0.0" else "127.0.0.1", int(port)
                    )
                writer.close()
                return
            await asyncio.sleep(0.05)
        raise LaunchError(f"the {info.role} did not listen on {endpoint} within {timeout_s:.0f} s")

    async def _open_observer(self) -> None:
        from bus.zenoh_transport import open_zenoh

        for _ in range(100):
            try:
                self._observer = await open_zenoh(
                    mode="client",
                    connect=[self.listen],
                    name="launcher",
                    settings=self.client_settings("observer"),
                )
                break
            except Exception:  # the router may still be coming up (scrambled order)
                await asyncio.sleep(0.1)
        if self._observer is None:
            raise LaunchError(f"cannot connect to the router at {self.listen}")
        self._poller = asyncio.ensure_future(self._poll_coverage(self._observer))

    async def _poll_coverage(self, observer: Transport, period_s: float = 0.2) -> None:
        """Follow the coverage from the monitor's model snapshot, a few times a second (rather
        than decoding every robot's every pose here too, on the cores the team runs on)."""
        s = self.config.scenario
        reachable = reachable_mask(s.grid_map.free, s.starts)
        total = int(reachable.sum()) or 1
        while self._poller is not None:  # (Python 3.11's wait_for may swallow a cancel)
            try:
                model = await fetch_model(
                    observer, self.keys.monitor_model(), 0, timeout_s=1.0, drops=self.drops
                )
            except TransportError:  # closing
                return
            if model is not None and model[0].shape == reachable.shape:
                covered = int((model[0] & reachable).sum())
                if covered / total >= self._coverage:
                    self._coverage = covered / total
                    self.covered_seen = (covered, time.time())
            await asyncio.sleep(period_s)

    # -- watching ---------------------------------------------------------------------------

    @property
    def coverage(self) -> float:
        """Coverage so far, as the monitor knows it (updated five times a second)."""
        return self._coverage

    async def wait_until(self, *, coverage: float, timeout_s: float = 120.0) -> float:
        deadline = time.monotonic() + timeout_s
        while self.coverage < coverage:
            if time.monotonic() > deadline:
                raise TimeoutError(f"coverage {self.coverage:.3f} < {coverage} after {timeout_s} s")
            if self.over:
                raise LaunchError(
                    f"the monitor exited ({self.monitor.returncode()}) before coverage {coverage}"
                )
            await asyncio.sleep(0.02)
        return self.coverage

    @property
    def over(self) -> bool:
        """The monitor exited and is not going to be restarted: its verdict is in, or lost."""
        monitor = self.monitor
        return monitor.returncode() is not None and not self.supervisor.will_restart(monitor)

    @property
    def monitor(self) -> ProcessInfo:
        """The current monitor process (the latest one, after a restart)."""
        return self.process("monitor")

    def process(self, role: str, robot: int | None = None) -> ProcessInfo:
        for p in reversed(self.processes):
            if p.role == role and (robot is None or p.robot == robot):
                return p
        raise KeyError(f"no {role} process" + (f" for robot {robot}" if robot is not None else ""))

    async def wait_done(self, timeout_s: float = 300.0) -> RunOutcome:
        """Wait for the monitor's verdict (its exit, past any restart) and read result.json."""
        deadline = time.monotonic() + timeout_s
        while not self.over:
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"the team did not finish within {timeout_s} s (coverage {self.coverage:.3f})"
                )
            await asyncio.sleep(0.05)
        self.ensure_result()
        path = self.out_dir / "result.json"
        result = json.loads(path.read_text()) if path.exists() else {}
        monitor = self.monitor
        return RunOutcome(
            exit_code=int(monitor.returncode() or 0), result=result, out_dir=self.out_dir
        )

    def ensure_result(self) -> None:
        """The monitor is gone for good without a result.json: the launcher writes one, with
        verdict `monitor-lost` and what it knows (deploy/supervisor.py, `lost_monitor_result`)."""
        monitor = next((p for p in reversed(self.processes) if p.role == "monitor"), None)
        if monitor is None or monitor.returncode() is None or self.supervisor.will_restart(monitor):
            return
        path = self.out_dir / "result.json"
        if path.exists() and path.stat().st_mtime >= monitor.started_at:
            return
        tmp = self.out_dir / "result.json.tmp"
        tmp.write_text(json.dumps(lost_monitor_result(self), indent=2) + "\n")
        tmp.replace(path)

    # -- faults, by pid -----------------------------------------------------------------------

    def _signal(self, role: str, robot: int | None, sig: signal.Signals) -> int:
        info = self.process(role, robot)
        if info.pid is None or info.returncode() is not None:
            raise LaunchError(f"{role} {robot or ''} is not running")
        os.kill(info.pid, sig)
        return info.pid

    def kill(self, robot: int | None = None, *, role: str = "robot") -> int:
        return self._signal(role, robot, signal.SIGKILL)

    def stop(self, robot: int | None = None, *, role: str = "robot") -> int:
        return self._signal(role, robot, signal.SIGSTOP)

    def resume(self, robot: int | None = None, *, role: str = "robot") -> int:
        return self._signal(role, robot, signal.SIGCONT)

    async def restart(self, robot: int | None = None, *, role: str = "robot") -> ProcessInfo:
        old = self.process(role, robot)
        if old.returncode() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(old.pid, signal.SIGKILL)  # type: ignore[arg-type]
            await asyncio.to_thread(old.popen.wait)  # type: ignore[union-attr]
        argv = list(old.argv)
        if role == "robot":  # a restarted robot learns its position from the world
            i = argv.index("--start") if "--start" in argv else -1
            if i >= 0:
                del argv[i : i + 2]
        where = {"host": old.host, "netns": old.netns, "address": old.address}
        return self.spawn(ProcessInfo(role, robot, argv, old.log_path, **where))

    # -- stopping -----------------------------------------------------------------------------

    async def close(self) -> None:
        self.supervisor.closing = True
        if self._supervising is not None:
            self._supervising.cancel()
            await asyncio.wait({self._supervising}, timeout=1.5)
        if self._poller is not None:
            poller, self._poller = self._poller, None
            poller.cancel()
            await asyncio.wait({poller}, timeout=1.5)  # bounded, whatever it was doing
        if self._observer is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._observer.close(), 2.0)
        if self.processes:
            self.ensure_result()  # before the robots are stopped: who still ran is known
            await asyncio.to_thread(self.stop_all)
            self.ensure_result()  # a monitor that died as it was stopped

    def stop_all(
        self, grace_s: float = STOP_GRACE_S, monitor_grace_s: float = MONITOR_STOP_GRACE_S
    ) -> None:
        """SIGCONT + SIGTERM to every process we started, the monitor first: it writes its
        result files while the team it judges still runs (robots that left first would count as
        dead); SIGKILL to what is left after monitor_grace_s (the monitor), then grace_s."""
        live = [p for p in self.processes if p.popen is not None and p.returncode() is None]
        monitors = [p for p in live if p.role == "monitor"]
        rest = [p for p in reversed(live) if p.role != "monitor"]  # robots first, router last
        for group, grace in ((monitors, max(grace_s, monitor_grace_s)), (rest, grace_s)):
            for p in group:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGCONT)  # type: ignore[arg-type]
                    os.kill(p.pid, signal.SIGTERM)  # type: ignore[arg-type]
            start = time.monotonic()
            for p in group:
                remaining = max(0.0, start + grace - time.monotonic())
                try:
                    p.popen.wait(remaining)  # type: ignore[union-attr]
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(p.pid, signal.SIGKILL)  # type: ignore[arg-type]
                    p.popen.wait()  # type: ignore[union-attr]


@asynccontextmanager
async def launch_team(
    *,
    map: str = "fig6",  # noqa: A002 - the user-facing name of the flag
    robots: int | None = 4,
    placement: str = "corners",
    starts: str | list[tuple[int, int]] | None = None,
    seed: int = 0,
    mode: str = default_of(RobotOptions, "mode"),
    step_period_s: float = default_of(RobotOptions, "step_period_s"),
    out: str | os.PathLike[str] | None = None,
    namespace: str | None = None,
    listen: str | None = None,
    timeout_s: float = 0.0,
    order: list[str] | None = None,
    **options: object,
) -> AsyncIterator[Team]:
    """A running team for the duration of the block; every process is stopped on the way out."""
    scenario = build_scenario(map, robots=robots, placement=placement, starts=starts, seed=seed)
    out_dir = Path(out) if out is not None else Path("out") / f"run-{uuid.uuid4().hex[:6]}"
    config = TeamConfig(
        scenario=scenario,
        out_dir=out_dir,
        mode=mode,
        step_period_s=step_period_s,
        listen=listen,
        timeout_s=timeout_s,
        **options,  # type: ignore[arg-type]
    )
    if namespace is not None:
        config.namespace = namespace
    team = Team(config)
    try:
        await team.start(order)
        yield team
    finally:
        await team.close()

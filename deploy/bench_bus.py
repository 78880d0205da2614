"""`sweepteam bench bus`: lockstep ticks per second over Zenoh, beside the simulator.

Teams of 4, 16, 32 and 64 robot processes on the cave (`launch_team`), each with the all-to-all
exchange and with the near one (`--exchange near`) in the same run, beside the same scenario in
the in-process simulator for the same number of ticks; messages per second and per tick per
robot; what a robot receives per tick (from the robots' own counts); p50/p99 latency of a
`world/sense` query sent by our own client while the team runs; VmRSS of one robot process
mid-run; the team's CPU per tick by role and per robot. Then a 64-robot team on open256 with
the near exchange to full coverage.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.bench_sim import SimCase, run_sim_cases
from sim_world.progress import Progress

SENSE_QUERIES = 500


# --- the bus section ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BusCase:
    map: str
    robots: int
    cap_s: float  # the monitor's timeout: the team's ticking time is at most this
    exchange: str = "all"
    sim: bool = True  # the same scenario in process too (the baseline of bus/sim)


TEAMS = (4, 16, 32, 64)
FULL_BUS = (
    # the in-process baseline for the all-to-all teams the bench had before (up to 32)
    *(
        BusCase("cave", n, 30.0, ex, ex == "all" and n <= 32)
        for n in TEAMS
        for ex in ("all", "near")
    ),
    BusCase("open256", 64, 900.0, "near", sim=False),  # to full coverage
)
QUICK_BUS = (BusCase("fig6", 2, 20.0),)


def bus_cases(
    quick: bool, teams: Sequence[int] | None = None, exchanges: Sequence[str] | None = None
) -> tuple[BusCase, ...]:
    """The cases of the bench, those of `teams` robots and `exchanges` only when given."""
    cases = QUICK_BUS if quick else FULL_BUS
    return tuple(
        c
        for c in cases
        if (teams is None or c.robots in teams) and (exchanges is None or c.exchange in exchanges)
    )


_RECEIVED = re.compile(r"robot \d+: received (\{.*\}) in (\d+) ticks")


def _receptions(logs: Path) -> dict[str, Any] | None:
    """What the robots say they took in (their last log line), per robot and tick, by tag."""
    per_tick: list[dict[str, float]] = []
    for path in sorted(logs.glob("robot*.log")):
        found = _RECEIVED.findall(path.read_text(errors="replace"))
        if found and int(found[-1][1]) > 0:
            counts, ticks = json.loads(found[-1][0]), int(found[-1][1])
            per_tick.append({tag: n / ticks for tag, n in counts.items()})
    if not per_tick:
        return None
    tags = sorted({t for row in per_tick for t in row})
    by_tag = {t: round(sum(r.get(t, 0.0) for r in per_tick) / len(per_tick), 3) for t in tags}
    return {"robots": len(per_tick), "per_tick": round(sum(by_tag.values()), 3), "by_tag": by_tag}


def _vm_rss_mb(pid: int | None) -> float | None:
    if pid is None:
        return None
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024.0, 1)
    return None


def _process_cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of a live process, from /proc (None when it is gone)."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _sample_cpu(team: Any, samples: list[tuple[float, dict[str, float]]]) -> None:
    """Every 0.25 s: (time, CPU seconds so far per role); robots summed. Until cancelled."""
    last: dict[int, tuple[str, float]] = {}
    while True:
        for p in team.processes:
            cpu = _process_cpu_s(p.pid)
            if cpu is not None:
                last[p.pid] = ("robots" if p.role == "robot" else p.role, cpu)
        by_role: dict[str, float] = {}
        for role, cpu in last.values():
            by_role[role] = by_role.get(role, 0.0) + cpu
        samples.append((time.perf_counter(), by_role))
        await asyncio.sleep(0.25)


def _cpu_per_tick(
    samples: list[tuple[float, dict[str, float]]], ticks_per_s: float | None
) -> dict[str, Any] | None:
    """CPU per tick by role and cores busy, over the middle of the run (30% to 80% of the
    samples: after every process is up, before robots go idle at the end)."""
    if len(samples) < 8 or not ticks_per_s:
        return None
    (ta, a), (tb, b) = samples[int(len(samples) * 0.3)], samples[int(len(samples) * 0.8)]
    ticks = ticks_per_s * (tb - ta)
    used = {role: b[role] - a.get(role, 0.0) for role in b}
    return {
        "cores_busy": round(sum(used.values()) / (tb - ta), 2),
        "ms_per_tick": round(1e3 * sum(used.values()) / ticks, 2),
        "ms_per_tick_by_role": {r: round(1e3 * v / ticks, 2) for r, v in sorted(used.items())},
    }


def _percentile_ms(samples: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(samples, q)) * 1e3, 3) if samples else None


async def _sense_latency(team: Any, queries: int) -> dict[str, Any]:
    """Our own client asks `world/sense` about robot 1 (already placed) `queries` times."""
    import zenoh

    from bus.codec import DropCounter
    from bus.schemas import SenseRequest, Tick
    from bus.transport import query_messages
    from bus.zenoh_transport import open_zenoh
    from deploy.attacks import raw_session

    client = await open_zenoh(mode="client", connect=[team.listen], name="bench-sense")
    drops = DropCounter("bench")
    watch_drops = DropCounter("bench-census")  # the raw session's thread decodes ticks
    samples: list[float] = []
    failed = 0
    census: Counter[str] = Counter()  # publications seen meanwhile, by the key's last chunk
    ticks: set[int] = set()
    lock = threading.Lock()
    tick_key = team.keys.world_tick()

    def count(sample: Any) -> None:  # a Zenoh thread of a raw session: nothing is shed here
        key = str(sample.key_expr)
        with lock:
            census[key.rsplit("/", 1)[-1]] += 1
            tick = watch_drops.decode(sample.payload.to_bytes()) if key == tick_key else None
            if isinstance(tick, Tick):
                ticks.add(tick.tick)

    # a raw session counts: ours keeps only the latest unread pose of each robot (bus.shedding)
    raw = await asyncio.to_thread(raw_session, team.listen)
    watching = raw.declare_subscriber(
        f"{team.keys.root}/**", zenoh.handlers.Callback(count, indirect=False)
    )
    try:
        for seq in range(1, queries + 1):
            t0 = time.perf_counter()
            replies = await query_messages(
                client,
                team.keys.world_sense(1),
                SenseRequest(robot=1, seq=seq),
                timeout_s=2.0,
                drops=drops,
            )
            dt = time.perf_counter() - t0
            if replies:
                samples.append(dt)
            else:
                failed += 1
    finally:
        await asyncio.to_thread(watching.undeclare)
        await asyncio.to_thread(raw.close)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.close(), 5.0)
    with lock:
        census, ticks = Counter(census), set(ticks)
    return {
        "queries": queries,
        "answered": len(samples),
        "failed": failed,
        "p50_ms": _percentile_ms(samples, 50),
        "p99_ms": _percentile_ms(samples, 99),
        "max_ms": round(max(samples) * 1e3, 3) if samples else None,
        "wire": _wire_census(census, len(ticks), team.config.scenario.robots),
    }


def _wire_census(census: Counter[str], ticks: int, robots: int) -> dict[str, Any] | None:
    """Messages per tick and robot from what a subscriber to everything saw: what each robot
    publishes, and what it receives (in lockstep a robot subscribes to the tick and to its
    peers' reservations only)."""
    if ticks < 2:
        return None
    robot_kinds = ("pose", "claim", "reserve", "status")
    sent = {k: round(census[k] / ticks / robots, 3) for k in robot_kinds}
    tick_copies = census["tick"] / ticks  # the world repeats a tick nobody answered in time
    return {
        "ticks": ticks,
        "published": dict(sorted(census.items())),
        "sent_per_tick_per_robot": sent,
        "received_per_tick_per_robot": round(
            tick_copies + census["reserve"] / ticks * (robots - 1) / robots, 3
        ),
    }


async def _run_bus_case(case: BusCase, out_dir: Path, *, queries: int) -> dict[str, Any]:
    from deploy.launcher import LaunchError, launch_team

    t0 = time.perf_counter()
    async with launch_team(
        map=case.map,
        robots=case.robots,
        placement="corners",
        mode="lockstep",
        out=out_dir,
        timeout_s=case.cap_s,
        exchange=case.exchange,
    ) as team:
        free_cells = team.config.scenario.grid_map.free_cells
        # A few moves in: the clock runs and every robot is placed. A team that never gets
        # there (all-to-all at 64 robots misses its deadlines from the first tick) is measured
        # as it is when its monitor gives up.
        try:
            await team.wait_until(
                coverage=min(0.5, (case.robots * 3 + 5) / free_cells),
                timeout_s=60.0 + 2.0 * case.robots,
            )
        except (TimeoutError, LaunchError):
            pass
        started_s = time.perf_counter() - t0
        cpu_samples: list[tuple[float, dict[str, float]]] = []
        sampler = asyncio.create_task(_sample_cpu(team, cpu_samples))
        # memory first: a short run may be over by the time the sense probe is done
        robot_rss = _vm_rss_mb(team.process("robot", 1).pid)
        team_rss = [_vm_rss_mb(p.pid) for p in team.processes if p.returncode() is None]
        latency: dict[str, Any] | None = None
        if queries:
            latency = await _sense_latency(team, queries)
            latency["during_run"] = team.monitor.returncode() is None
        try:
            outcome = await team.wait_done(timeout_s=case.cap_s + 60.0)
        finally:
            sampler.cancel()
    r = outcome.result
    ticks = int(r.get("ticks") or 0)
    elapsed = float(r.get("world_elapsed_s") or 0.0)
    tps = r.get("ticks_per_s") or (ticks / elapsed if elapsed else None)
    messages = dict(r.get("messages", {}))
    total = sum(messages.values())
    cpu = _cpu_per_tick(cpu_samples, tps)
    if cpu is not None:
        robots_ms = cpu["ms_per_tick_by_role"].get("robots", 0.0)
        cpu["robot_ms_per_tick_per_robot"] = round(robots_ms / case.robots, 3)
    return {
        **asdict(case),
        "received": _receptions(out_dir / "logs"),
        "verdict": r.get("verdict"),
        "robots_joined": len(r.get("robots", [])),
        "robots_alive_at_end": sum(1 for rec in r.get("robots", []) if rec.get("alive")),
        "coverage": r.get("coverage"),
        "collisions": r.get("collisions"),
        "ticks": ticks,
        "world_elapsed_s": elapsed,
        "ticks_per_s": tps,
        "startup_s": round(started_s, 2),
        "messages": messages,
        "messages_per_s": round(total / elapsed, 1) if elapsed else None,
        "messages_per_tick_per_robot": round(total / ticks / case.robots, 3) if ticks else None,
        "sense": latency,
        "cpu": cpu,
        "robot_rss_mb": robot_rss,
        "team_rss_mb": round(sum(x for x in team_rss if x is not None), 1),
        "team_processes": len(team_rss),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def run_bus_bench(
    *,
    quick: bool,
    seed: int,
    out_dir: Path | None = None,
    progress: bool | None = None,
    queries: int = SENSE_QUERIES,
    teams: Sequence[int] | None = None,
    exchanges: Sequence[str] | None = None,
) -> dict[str, Any]:
    cases = bus_cases(quick, teams, exchanges)
    t0 = time.perf_counter()
    rows = []
    with contextlib.ExitStack() as stack:
        base = (
            out_dir
            if out_dir is not None
            else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="sweepteam-bench-")))
        )
        # The sense probe loads the team it measures: in the full bench it gets a run of its
        # own (the first case again, when that is a small team), so that the tick rates are
        # those of undisturbed runs.
        probe_apart = not quick and bool(cases) and cases[0].robots <= 16
        with Progress(len(cases) * 2 + probe_apart, label="bench bus", enabled=progress) as bar:
            for i, case in enumerate(cases):
                bus = asyncio.run(
                    _run_bus_case(
                        case,
                        base / f"bus-{case.map}-{case.robots}-{case.exchange}",
                        queries=queries if quick else 0,
                    )
                )
                bar.update(2 * i + 1, case=f"{case.map}/{case.robots}")
                if not case.sim:
                    rows.append(_bus_row(bus, None))
                    continue
                # The same scenario in-process for the same number of ticks: the baseline.
                (sim,) = run_sim_cases(
                    [
                        SimCase(
                            robots=case.robots,
                            map=case.map,
                            seed=seed,
                            max_ticks=max(bus["ticks"], 1),
                            series="bus",
                        )
                    ],
                    workers=1,
                    label="",
                    progress=False,
                )
                bar.update(2 * i + 2, case=f"{case.map}/{case.robots} sim")
                rows.append(_bus_row(bus, sim))
            if probe_apart:
                probe = asyncio.run(
                    _run_bus_case(cases[0], base / "bus-sense-probe", queries=queries)
                )
                rows[0]["sense"] = probe["sense"]
                rows[0]["ticks_per_s_while_probed"] = probe["ticks_per_s"]
                bar.update(len(cases) * 2 + 1, case="sense probe")
    return {
        "mode": "lockstep",
        "placement": "corners",
        "sense_queries": queries,
        "note": "messages = the robots' broadcasts the monitor counted (pose, claim, status; "
        "the monitor does not subscribe to reserve), compared with the same tags in "
        "the simulator; sense.wire counts every publication a subscriber to the team's whole "
        "key space saw during the sense probe. The bus run is capped by the monitor's timeout "
        "(cap_s); the simulator runs the same number of ticks.",
        "cases": rows,
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }


def _bus_row(bus: dict[str, Any], sim: dict[str, Any] | None) -> dict[str, Any]:
    if sim is None:
        none = ("ticks", "wall_s", "ticks_per_s", "peak_rss_mb", "coverage")
        return {
            **bus,
            **{f"sim_{k}": None for k in none},
            "bus_vs_sim_ticks_per_s": None,
            "sim_messages_per_tick_per_robot": None,
            "sim_messages_per_s": None,
        }
    tags = sorted(bus["messages"])
    sim_total = sum(sim["messages"].get(t, 0) for t in tags)
    n = bus["robots"]
    sim_per_tick = round(sim_total / sim["ticks"] / n, 3) if sim["ticks"] else None
    ratio = (
        round(bus["ticks_per_s"] / sim["ticks_per_s"], 4)
        if bus["ticks_per_s"] and sim["ticks_per_s"]
        else None
    )
    return {
        **bus,
        "sim_ticks": sim["ticks"],
        "sim_wall_s": sim["wall_s"],
        "sim_ticks_per_s": sim["ticks_per_s"],
        "bus_vs_sim_ticks_per_s": ratio,
        "sim_messages_per_tick_per_robot": sim_per_tick,
        "sim_messages_per_s": round(sim_total / sim["wall_s"], 1) if sim["wall_s"] else None,
        "sim_peak_rss_mb": sim["peak_rss_mb"],
        "sim_coverage": sim["coverage"],
    }

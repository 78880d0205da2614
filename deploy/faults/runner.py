"""Running the experiment: one team of OS processes per (scenario, seed), files under
``<out>/<scenario>/seed<k>/``.

For each seed the baseline runs first; its makespan in wall time (from the first tick the
experiment sees to the tick of the last move) sets the window in which the faults of that seed's
other runs fall: each fault time is drawn from the run's seed (`numpy.random.default_rng` seeded
with the seed and the scenario's name) in the scenario's window (20-60 % of it for most; 0-20 %
for the faults that start a robot process, ~3 s to start), counted from the run's own first
tick. So the same seed gives the same fault plan. A run that ends before its fault could happen
(or before the process it started was up) is *not tested* (inconclusive), not a pass.

After each run the offline checker (`deploy.checker`) reads its files (``check.json``); the
scenario's judge then gives its preconditions and checks, and a row passes when all hold.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
import time
import zlib
from typing import Any

import numpy as np

from bus.router import free_tcp_port
from deploy.checker import CheckerError, CheckReport, check_run
from deploy.fault_proxy import FaultProxy
from deploy.faults.injectors import through_proxy
from deploy.faults.judges import team_completes
from deploy.faults.measure import fill_row, measure_times
from deploy.faults.model import FaultRun, FaultScenario, Row, RunPlan, Settings
from deploy.faults.observer import Observer
from deploy.faults.report import row_summary
from deploy.faults.scenarios import SCENARIOS, select_scenarios
from deploy.faults.timing import DEFAULT_ACTIVE_S, PAUSE_LONG_S
from deploy.launcher import Team
from deploy.scenario import ScenarioError, build_scenario
from deploy.team_config import TeamConfig

__all__ = ["run_faults", "run_one"]

log = logging.getLogger("sweepteam.faults")

# The router's access control decisions, one trace line each (docs/security.md, Zenoh details)
ROUTER_DECISIONS = {"RUST_LOG": "zenoh::net::routing::interceptor::access_control=trace"}


def _fault_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng((seed, zlib.crc32(name.encode())))


async def run_one(
    scenario: FaultScenario,
    seed: int,
    settings: Settings,
    baseline: dict[str, Any] | None,
    *,
    security: str = "none",
    progress: Any = None,
) -> tuple[Row, dict[str, Any]]:
    """One run of `scenario` with `seed` and `security`; the row and what a baseline needs
    (clock, makespan)."""
    leaf = f"seed{seed}" if security == "none" else f"seed{seed}-{security}"
    out_dir = settings.out / scenario.name / leaf
    if out_dir.exists():
        for path in sorted(out_dir.rglob("*"), reverse=True):
            if path.is_file() or path.is_symlink():
                path.unlink()
            elif path.is_dir():
                path.rmdir()
    out_dir.mkdir(parents=True, exist_ok=True)
    row = Row(scenario=scenario.name, seed=seed, security=security, out_dir=str(out_dir))
    n = settings.robots - (1 if scenario.one_fewer_robot else 0)
    if n < 1:
        row.error = "needs at least 2 robots"
        return row, {}
    team_scenario = build_scenario(
        settings.map_name, robots=n, placement=settings.placement, seed=seed
    )
    robots = list(range(1, n + 1))
    router_port = free_tcp_port()
    mtls = security == "mtls"
    listen = f"{'tls' if mtls else 'tcp'}/127.0.0.1:{router_port}"
    plan = RunPlan(seed=seed, robots=robots, out_dir=out_dir)
    proxy: FaultProxy | None = None
    if scenario.prepare is through_proxy:
        proxy = await FaultProxy(0, "127.0.0.1", router_port).start()
        plan.proxy = proxy
    config = TeamConfig(
        scenario=team_scenario,
        out_dir=out_dir,
        mode=scenario.team_mode or settings.mode,
        listen=listen,
        timeout_s=settings.timeout_s,
        log_level="INFO",
        # a late joiner must be on the world's roster: the whole team's ids
        roster=tuple(range(1, settings.robots + 1)) if scenario.one_fewer_robot else (),
        security=security,
        pki=settings.pki,
        # with mtls the router logs what its access control decides: the attacker's denials
        router_env=ROUTER_DECISIONS if mtls and scenario.attacker and scenario.router_trace else {},
    )
    if scenario.prepare is not None:
        scenario.prepare(config, plan)
    if mtls:  # the proxy forwards TLS as it is
        config.robot_connect = {
            r: e.replace("tcp/", "tls/", 1) for r, e in config.robot_connect.items()
        }
    t0 = time.monotonic()
    lab = None
    if scenario.lab_hosts:  # over emulated hosts: the network first, removed in the finally
        from deploy.lab import LabTeam
        from deploy.lab_net import LabNetwork

        lab = LabNetwork(scenario.lab_hosts).up()
    try:
        team = Team(config) if lab is None else LabTeam(config, lab)
    except BaseException:
        if lab is not None:
            lab.down()
        raise
    observer = Observer(team.keys, t0)
    active = (baseline or {}).get("active_s") or DEFAULT_ACTIVE_S
    rng = _fault_rng(seed, scenario.name)
    run = FaultRun(
        scenario=scenario,
        seed=seed,
        rng=rng,
        team=team,
        observer=observer,
        robots=robots,
        window_s=(0.0, 0.0),
        out_dir=out_dir,
        proxy=proxy,
        lab=lab,
        security=security,
    )
    if scenario.one_fewer_robot:
        full = build_scenario(
            settings.map_name, robots=settings.robots, placement=settings.placement, seed=seed
        )
        run.facts["late_start"] = full.starts[-1]
    if proxy is not None:
        run.facts["partitioned"] = plan.partitioned
    inject: asyncio.Task[None] | None = None
    result: dict[str, Any] = {}
    try:
        # The router first, then our observer, then the rest: so that the observer's
        # liveliness watcher is there before any robot declares its token.
        await team.start(order=["router"])
        await observer.open(team.listen, team.client_settings("observer"))
        for role in ("world", "monitor", "robot"):
            for info in team.planned():
                if info.role == role:
                    team.spawn(info)
        if scenario.at_start:  # before any robot can have joined
            inject = asyncio.create_task(scenario.inject(run))
        # the fault window counts from the first tick of this run
        deadline = time.monotonic() + 60.0
        while observer.first_tick_s is None and time.monotonic() < deadline:
            if team.monitor.returncode() is not None:
                break
            await asyncio.sleep(0.02)
        start_s = observer.first_tick_s if observer.first_tick_s is not None else observer.now()
        lo, hi = scenario.window
        run.window_s = (start_s + lo * active, start_s + hi * active)
        row.fault_window_s = [round(lo * active, 3), round(hi * active, 3)]
        if inject is None:
            inject = asyncio.create_task(scenario.inject(run))
        limit = time.monotonic() + settings.timeout_s + 20.0
        free_cells = team_scenario.grid_map.free_cells
        while time.monotonic() < limit:
            if team.over and not run.busy_monitor:  # (a supervised monitor may come back)
                break
            if inject.done() and inject.exception() is not None:
                break
            if progress is not None:
                progress.update(
                    int(team.coverage * free_cells),
                    t=f"{observer.now():.0f}s",
                    tick=observer.last_tick,
                )
            await asyncio.sleep(0.05)
        run.facts["verdict_at_s"] = observer.now()
        monitor = team.monitor
        if monitor.returncode() is None:
            row.error = f"no verdict within {settings.timeout_s + 20:.0f} s (hang)"
        row.exit_code = monitor.returncode()
        run.stop.set()
        if inject is not None:
            try:
                await asyncio.wait_for(inject, PAUSE_LONG_S + 10)
            except TimeoutError:
                inject.cancel()
            except Exception as exc:  # an injector bug: the row says so
                row.error = row.error or f"injector failed: {type(exc).__name__}: {exc}"
                log.exception("injector of %s failed", scenario.name)
    except (ScenarioError, OSError, RuntimeError) as exc:
        row.error = row.error or f"{type(exc).__name__}: {exc}"
    finally:
        run.stop.set()
        if inject is not None and not inject.done():
            inject.cancel()
            with contextlib.suppress(BaseException):
                await inject
        await observer.close()
        await team.close()
        if proxy is not None:
            await proxy.stop()
        if lab is not None:
            for problem in lab.down():
                row.error = row.error or f"lab: could not remove {problem}"
    row.wall_s = round(time.monotonic() - t0, 3)
    first_tick = observer.first_tick_s
    if first_tick is not None and "verdict_at_s" in run.facts:
        row.clock_s = round(run.facts["verdict_at_s"] - first_tick, 3)
    observer.write(out_dir / "timeline.jsonl")
    with (out_dir / "faults.jsonl").open("w") as fh:
        for f in run.faults:
            fh.write(json.dumps(f.as_dict()) + "\n")
    result_path = out_dir / "result.json"
    if result_path.exists():
        with contextlib.suppress(OSError, json.JSONDecodeError):
            result = json.loads(result_path.read_text())
    run.facts["result"] = result
    report: CheckReport | None = None
    try:
        report = check_run(out_dir)
    except CheckerError as err:
        row.checker_violations = [f"unreadable: {err}"]
    fill_row(row, run, report, result, baseline, plan)
    if scenario.team_mode not in (None, settings.mode):  # another mode than its baseline's
        row.makespan_ratio = None
    if first_tick is not None and row.makespan:
        seen = [t for tick, t in observer.tick_seen.items() if tick <= row.makespan]
        if seen:
            row.active_s = round(max(seen) - first_tick, 3)
        row.fault_times_s = [round(f.t_s - first_tick, 3) for f in run.faults]
    measure_times(row, run)
    preconditions, checks = scenario.judge(row, run)
    if row.error:
        checks.append((f"no error ({row.error})", False))
    row.checks = [{"check": text, "ok": ok, "precondition": True} for text, ok in preconditions]
    row.checks += [{"check": text, "ok": ok} for text, ok in checks]
    row.unmet = [text for text, ok in preconditions if not ok]
    row.failed = [text for text, ok in checks if not ok]
    row.passed = not row.failed and not row.unmet
    basic = {text for text, _ in team_completes(row, run)}
    if row.passed:
        row.outcome = "pass"
    elif row.unmet and not row.error and not (set(row.failed) & basic):
        row.outcome = "inconclusive"  # the fault could not be tested, and nothing basic broke
    else:
        row.outcome = "FAIL"
    if report is not None:
        (out_dir / "check.json").write_text(json.dumps(report.as_dict(), indent=1) + "\n")
    return row, {"active_s": row.active_s, "makespan": row.makespan}


async def run_faults(scenarios: list[str], settings: Settings) -> list[Row]:
    """Every selected scenario for seeds 0..K-1 (each seed's baseline first); the rows."""
    from sim_world.progress import Progress

    selected = select_scenarios(scenarios)
    if "baseline" not in [s.name for s in selected]:
        selected = [SCENARIOS["baseline"], *selected]  # the fault windows need it
    else:
        selected = [SCENARIOS["baseline"], *[s for s in selected if s.name != "baseline"]]
    rows: list[Row] = []
    total = len(selected) * settings.seeds
    free_cells = build_scenario(
        settings.map_name, robots=settings.robots, placement=settings.placement
    ).grid_map.free_cells
    total *= len(settings.securities)
    done = 0
    for seed in range(settings.seeds):
        for security in settings.securities:
            baseline: dict[str, Any] | None = None
            for scenario in selected:
                done += 1
                shown = "" if security == "none" else f" {security}"
                label = f"[{done}/{total}] {scenario.name}{shown} seed{seed}"
                with Progress(
                    free_cells, label=label, enabled=False if settings.quiet else None
                ) as bar:
                    row, measured = await run_one(
                        scenario, seed, settings, baseline, security=security, progress=bar
                    )
                if scenario.name == "baseline":
                    baseline = measured if measured.get("active_s") else None
                rows.append(row)
                if not settings.quiet:
                    print(
                        f"{label}: {row.outcome}  {row_summary(row)}",
                        file=sys.stderr,
                        flush=True,
                    )
    return rows

"""The experiment's records: its settings, a scenario, one run with its faults, a report row."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from deploy.fault_proxy import FaultProxy
from deploy.faults.observer import Observer
from deploy.faults.timing import FAULT_WINDOW
from deploy.launcher import Team
from deploy.team_config import TeamConfig

__all__ = [
    "Checks",
    "Fault",
    "FaultRun",
    "FaultScenario",
    "FaultsError",
    "Injector",
    "Judge",
    "Prepare",
    "Row",
    "RunPlan",
    "Settings",
]

log = logging.getLogger("sweepteam.faults")


class FaultsError(Exception):
    """Bad input for `sweepteam faults`; one line."""


@dataclass(slots=True)
class Settings:
    """What `sweepteam faults` was asked for."""

    map_name: str
    robots: int
    placement: str
    seeds: int
    out: Path
    timeout_s: float
    mode: str = "lockstep"
    quiet: bool = False
    securities: tuple[str, ...] = ("none",)  # each scenario runs once per mode: none, mtls
    pki: Path | None = None  # with mtls: this team PKI for every run (else one issued per run)


@dataclass(slots=True)
class Fault:
    """One fault the experiment injected, when (seconds since the run started) and on what."""

    t_s: float
    fault: str
    target: str
    detail: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "fault": self.fault, "target": self.target, **self.detail}


@dataclass(slots=True)
class FaultRun:
    """Everything one (scenario, seed) run has: the team, the observer, the plan, the record."""

    scenario: FaultScenario
    seed: int
    rng: np.random.Generator
    team: Team
    observer: Observer
    robots: list[int]
    window_s: tuple[float, float]  # absolute fault window (from the run's t0)
    out_dir: Path
    proxy: FaultProxy | None = None
    lab: Any = None  # the LabNetwork of a scenario over emulated hosts (deploy/lab_net.py)
    security: str = "none"
    faults: list[Fault] = field(default_factory=list)
    facts: dict[str, Any] = field(default_factory=dict)
    busy_monitor: bool = False  # a monitor restart is under way: its exit is not the verdict
    stop: asyncio.Event = field(default_factory=asyncio.Event)

    def fault_time(self) -> float:
        lo, hi = self.window_s
        return float(lo + self.rng.random() * (hi - lo))

    def pick_robot(self) -> int:
        return int(self.robots[int(self.rng.integers(len(self.robots)))])

    def note(self, fault: str, target: str, **detail: Any) -> Fault:
        f = Fault(round(self.observer.now(), 4), fault, target, detail)
        f.detail.setdefault("tick", self.observer.last_tick)
        self.faults.append(f)
        log.info("%s: %s %s at %.2f s", self.scenario.name, fault, target, f.t_s)
        return f

    async def sleep_until(self, t_s: float) -> None:
        delay = t_s - self.observer.now()
        if delay > 0:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(), delay)


@dataclass(slots=True)
class Row:
    """One line of the report."""

    scenario: str
    seed: int
    security: str = "none"
    outcome: str = "FAIL"  # pass | FAIL | inconclusive (the fault could not be tested)
    exit_code: int | None = None
    verdict: str | None = None
    coverage: float | None = None
    makespan: int | None = None
    makespan_ratio: float | None = None
    refusals: int | None = None  # world refusals (result.json "collisions")
    collisions: int | None = None  # checker: bodies in one cell + swaps
    ungranted: int | None = None
    double_goals: int | None = None
    checker_ok: bool | None = None
    checker_violations: list[str] = field(default_factory=list)
    detect_s: float | None = None
    detect_by: str = ""
    recover_s: float | None = None
    recover_by: str = ""
    injector: str = "-"  # what the injector did: dropped / delayed / garbage counts
    injector_dropped: int | None = None
    clock_s: float | None = None  # first tick -> verdict
    active_s: float | None = None  # first tick -> the tick of the last move (the makespan)
    wall_s: float | None = None
    fault_window_s: list[float] = field(default_factory=list)  # from the run's first tick
    fault_times_s: list[float] = field(default_factory=list)  # from the run's first tick
    faults: list[dict[str, Any]] = field(default_factory=list)
    passed: bool = False
    checks: list[dict[str, Any]] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    unmet: list[str] = field(default_factory=list)  # preconditions that made it inconclusive
    error: str = ""
    out_dir: str = ""
    detail: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


Checks = list[tuple[str, bool]]  # (what is checked, in words; whether it holds)
Injector = Callable[[FaultRun], Awaitable[None]]
Judge = Callable[[Row, FaultRun], tuple[Checks, Checks]]  # (preconditions, checks)
Prepare = Callable[[TeamConfig, "RunPlan"], None]


@dataclass(frozen=True, slots=True)
class FaultScenario:
    """A fault scenario: what is injected, how a run is judged."""

    name: str
    what: str  # the fault, in words
    criterion: str  # the pass criterion, in words (the judge checks exactly this)
    inject: Injector
    judge: Judge
    prepare: Prepare | None = None
    one_fewer_robot: bool = False  # late-join: the team starts without its last robot
    lab_hosts: int = 0  # > 0: the team runs over this many emulated hosts (`sweepteam lab`)
    at_start: bool = False  # crash-before-join: injected as the team starts, not in a window
    window: tuple[float, float] = FAULT_WINDOW  # of the baseline's makespan, in wall time
    # an adversary: the certificate its raw client holds with --security mtls (an insider)
    attacker: str | None = None
    team_mode: str | None = None  # the mode the team runs in, whatever --mode says (free)
    router_trace: bool = True  # an attacker's run: the router logs its access decisions


@dataclass(slots=True)
class RunPlan:
    """What `prepare` may change before the team starts."""

    seed: int
    robots: list[int]
    proxy: FaultProxy | None = None
    chaos_stats: dict[int, Path] = field(default_factory=dict)
    out_dir: Path = Path()
    partitioned: int | None = None  # the robot behind the fault proxy

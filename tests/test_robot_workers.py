"""`simulate(..., SimOptions(workers=N))`: the robots shared among processes give the serial run,
to the event (sim_world/robot_workers.py)."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agents.protocol import RobotProtocol
from deploy.cli import sim_workers
from deploy.scenario import build_scenario
from sim_world import robot_workers
from sim_world.robot_workers import LOCAL, RobotWorkers, WorkerError
from sim_world.simulator import SimOptions, SimOutcome, simulate
from tests.test_cli import run_module


def _run(
    name: str, robots: int, exchange: str, workers: int, **kw: object
) -> tuple[SimOutcome, str, str]:
    sc = build_scenario(name, robots=robots, placement="corners", seed=0)
    out = simulate(
        sc.grid_map, list(sc.starts), SimOptions(exchange=exchange, workers=workers, **kw)
    )
    result = dict(out.result)
    result.pop("wall_time_s")
    return out, json.dumps(result, sort_keys=True), json.dumps(out.events)


@pytest.mark.parametrize(
    ("name", "robots", "exchange", "max_ticks"),
    [
        ("fig6", 4, "all", None),  # to the end: every robot hears its last outcome
        ("cave", 12, "near", 250),  # zones change under the routing every tick
        ("warehouse", 9, "all", 120),
    ],
)
def test_workers_give_the_serial_run(
    name: str, robots: int, exchange: str, max_ticks: int | None
) -> None:
    serial, result, events = _run(name, robots, exchange, 1, max_ticks=max_ticks)
    assert serial.result["ticks"] > 50
    for workers in (2, 3):
        shared, result_w, events_w = _run(name, robots, exchange, workers, max_ticks=max_ticks)
        assert result_w == result, f"{workers} workers"
        assert events_w == events, f"{workers} workers"
        assert shared.robots == {}  # the cores stayed in the workers
    assert multiprocessing.active_children() == []


@pytest.mark.parametrize("chunk", [3, 4])
def test_workers_sending_many_chunks_give_the_serial_run(
    chunk: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the worker's deliveries of a segment in several chunks; where a segment ends on a full
    # chunk, the empty rest after it must not be left in the pipe (the finish would read it)
    _, result, events = _run("cave", 12, "near", 1, max_ticks=60)
    monkeypatch.setattr(robot_workers, "CHUNK", chunk)  # the fork takes it along
    _, result_w, events_w = _run("cave", 12, "near", 2, max_ticks=60)
    assert result_w == result
    assert events_w == events
    assert multiprocessing.active_children() == []


def test_a_finished_run_in_workers_says_so() -> None:
    out, _, _ = _run("fig6", 4, "all", 2)
    assert out.result["verdict"] == "finished" and out.result["coverage"] == 1.0
    assert out.events[-1] == {
        "tick": out.result["ticks"],
        "robot": 0,
        "event": "end",
        "finished": True,
        "verdict": "finished",
    }


def test_an_interrupted_run_in_workers_stops_where_the_serial_one_does() -> None:
    sc = build_scenario("cave", robots=8, placement="corners", seed=0)
    outs = []
    for workers in (1, 2):
        calls = iter(range(10_000))

        def interrupt(calls: Iterator[int] = calls) -> str | None:
            return "interrupted" if next(calls) >= 40 else None

        opts = SimOptions(exchange="near", workers=workers)
        outs.append(simulate(sc.grid_map, list(sc.starts), opts, interrupt=interrupt))
    assert outs[0].result["verdict"] == outs[1].result["verdict"] == "interrupted"
    assert outs[0].result["ticks"] == outs[1].result["ticks"] == 41
    assert outs[0].events == outs[1].events


def test_robots_are_dealt_to_this_process_and_the_workers() -> None:
    sc = build_scenario("fig6", robots=6, placement="corners", seed=0)
    workers = RobotWorkers({r: object() for r in range(1, 7)}, 2)  # type: ignore[misc]
    assert set(workers.worker_of.values()) == {LOCAL, 0}
    assert sorted(workers.local.robots) == [r for r, w in workers.worker_of.items() if w == LOCAL]
    with pytest.raises(ValueError, match="at least 2"):
        RobotWorkers({}, 1)
    with pytest.raises(ValueError, match="workers must be at least 1"):
        simulate(sc.grid_map, list(sc.starts), SimOptions(workers=0))


def test_a_robot_failing_in_its_worker_fails_the_run_with_its_traceback(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    handle = RobotProtocol.handle

    def failing(self: RobotProtocol, msg: object, now: float) -> None:
        if self.robot == 2 and self.planner.tick >= 5:
            raise RuntimeError("robot 2 broke")
        handle(self, msg, now)  # type: ignore[arg-type]

    monkeypatch.setattr(RobotProtocol, "handle", failing)  # the fork takes it along
    sc = build_scenario("fig6", robots=4, placement="corners", seed=0)
    with pytest.raises(WorkerError, match="robot 2 broke"):
        simulate(sc.grid_map, list(sc.starts), SimOptions(workers=2))
    assert multiprocessing.active_children() == []


def test_sim_workers_flag_writes_the_serial_outputs(tmp_path: Path) -> None:
    args = ["--map", "fig6", "--robots", "4", "--exchange", "near"]
    outputs = {}
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        proc = run_module(["sim", *args, "--workers", workers, "--out", str(out)], tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert proc.stderr == ""
        result = json.loads((out / "result.json").read_text())
        result.pop("wall_time_s")
        outputs[workers] = (result, (out / "events.jsonl").read_text())
    assert outputs["1"] == outputs["2"]
    assert outputs["2"][0]["verdict"] == "finished" and outputs["2"][0]["coverage"] == 1.0


def test_sim_workers_flag_refuses_less_than_one(tmp_path: Path) -> None:
    proc = run_module(
        ["sim", "--map", "fig6", "--workers", "0", "--out", str(tmp_path / "x")], tmp_path
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "sweepteam sim: error: --workers must be at least 1, got 0"
    ]
    assert not (tmp_path / "x").exists()


def test_sim_shares_a_large_team_between_two_processes_unless_told() -> None:
    assert sim_workers(32, 2) == 2 and sim_workers(64, 8) == 2
    assert sim_workers(31, 2) == 1 and sim_workers(64, 1) == 1


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def test_a_worker_ends_when_its_sim_process_is_killed(tmp_path: Path) -> None:
    sim = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "sim", "--map", "open256", "--robots", "40"]
        + ["--exchange", "near", "--out", str(tmp_path / "k")],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
    )
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while not workers and time.monotonic() < deadline and sim.poll() is None:
            time.sleep(0.2)
            workers = _children(sim.pid)
        assert workers, "no robot worker started (40 robots take 2 processes by default)"
        time.sleep(1.0)  # the team is running
        sim.kill()
        sim.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(Path(f"/proc/{w}").exists() for w in workers):
            time.sleep(0.1)
        left = [w for w in workers if Path(f"/proc/{w}").exists()]
        assert left == [], "a worker outlived its sim process"
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait(10)
        for w in workers:
            if Path(f"/proc/{w}").exists():
                os.kill(w, signal.SIGKILL)

"""`sweepteam run --restart`: a world or monitor killed mid-run (SIGKILL, by pid) is started
again and the run still ends with its result.json and verdict; with `never` it stays down, and
a lost monitor's result.json is the launcher's (verdict `monitor-lost`).

Real processes over real Zenoh on 127.0.0.1, each test on its own port and namespace.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from deploy.launcher import launch_team
from deploy.supervisor import RestartPolicy

pytestmark = pytest.mark.integration

ROBOTS = 4


def sweepteam_run(out: Path, *flags: str) -> list[str]:
    # free mode at 20 steps/s: ~10 s of moving, so a kill right after the joins lands mid-run
    return [
        sys.executable,
        "-m",
        "deploy.cli",
        "run",
        "--map",
        "fig6",
        "--robots",
        str(ROBOTS),
        "--mode",
        "free",
        "--step-period",
        "0.05",
        "--out",
        str(out),
        "--quiet",
        "--timeout",
        "240",
        "--namespace",
        f"sweepteam-test-{uuid.uuid4().hex[:8]}",
        *flags,
    ]


def processes(out: Path) -> dict:
    try:
        return json.loads((out / "processes.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {"processes": []}


def wait_joined(proc: subprocess.Popen, out: Path, timeout_s: float = 240.0) -> dict:
    """processes.json once every robot's log says where it joined (bounded; {} if not)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        doc = processes(out)
        logs = [out / "logs" / f"robot{k}.log" for k in range(1, ROBOTS + 1)]
        if len(doc["processes"]) == 3 + ROBOTS and all(
            p.exists() and " at (" in p.read_text() for p in logs
        ):
            return doc
        time.sleep(0.1)
    return {}


def pid_of(doc: dict, role: str) -> int:
    return next(row["pid"] for row in reversed(doc["processes"]) if row["role"] == role)


def stop(proc: subprocess.Popen, out: Path) -> None:
    """After a failure: stop `sweepteam run` (it stops its team), then what is left, by pid."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for row in processes(out)["processes"]:
        with contextlib.suppress(ProcessLookupError, TypeError):
            os.kill(row["pid"], signal.SIGKILL)


def run_and_kill_monitor(tmp_path: Path, *flags: str) -> tuple[int, str, int, Path]:
    out = tmp_path / "run"
    log = tmp_path / "run.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            sweepteam_run(out, *flags), stdin=subprocess.DEVNULL, stdout=fh, stderr=fh
        )
    try:
        doc = wait_joined(proc, out)
        assert doc, f"the team never got going; see {log}: {log.read_text()[-2000:]}"
        monitor = pid_of(doc, "monitor")
        assert not (out / "result.json").exists()  # mid-run: no verdict yet
        os.kill(monitor, signal.SIGKILL)
        rc = proc.wait(timeout=280)
    finally:
        stop(proc, out)
    return rc, log.read_text(), monitor, out


@pytest.mark.timeout(300)
async def test_a_world_killed_mid_run_is_restarted_and_the_team_finishes(tmp_path: Path) -> None:
    async with launch_team(
        map="fig6",
        robots=ROBOTS,
        mode="lockstep",
        out=tmp_path,
        namespace=f"sweepteam-test-{uuid.uuid4().hex[:8]}",
        timeout_s=240,
        restart=RestartPolicy("on-failure"),
    ) as team:
        await team.wait_until(coverage=0.3, timeout_s=240)
        old = team.kill(role="world")
        outcome = await team.wait_done(timeout_s=260)
        world = team.process("world")
    result = outcome.result
    assert result["verdict"] == "finished", result.get("verdict")
    assert outcome.coverage == 1.0
    assert outcome.collisions == 0
    assert all(r["finished"] for r in result["robots"]), result["robots"]
    assert world.pid != old
    restarts = processes(tmp_path)["restarts"]
    assert [(r["role"], r["old_pid"], r["exit"]) for r in restarts] == [("world", old, -9)]
    line = f"the world (pid {old}) was killed by signal 9; restarting it in 0.5 s (restart 1 of 3)"
    assert line in (tmp_path / "logs" / "world.log").read_text()


@pytest.mark.timeout(300)
def test_sweepteam_run_restarts_a_killed_monitor_and_gives_a_verdict(tmp_path: Path) -> None:
    rc, printed, monitor, out = run_and_kill_monitor(tmp_path)  # --restart on-failure: default
    assert f"the monitor (pid {monitor}) was killed by signal 9; restarting it" in printed
    result = json.loads((out / "result.json").read_text())
    assert result["verdict"] == "finished", result["verdict"]
    assert result["finished"] is True
    assert result["coverage"] == 1.0
    assert result["collisions"] == 0
    assert rc == 0, printed
    assert pid_of(processes(out), "monitor") != monitor


@pytest.mark.timeout(300)
def test_restart_never_leaves_a_killed_monitor_down_and_writes_monitor_lost(tmp_path: Path) -> None:
    rc, printed, monitor, out = run_and_kill_monitor(tmp_path, "--restart", "never")
    assert rc == 1
    assert "restarting" not in printed
    assert (
        f"sweepteam run: monitor-lost: the monitor (pid {monitor}) was killed by signal 9 and "
        "was not restarted (--restart never)"
    ) in printed
    result = json.loads((out / "result.json").read_text())  # the launcher's
    assert result["verdict"] == "monitor-lost" and result["finished"] is False
    assert result["written_by"] == "launcher"
    assert result["monitor"] == {
        "pid": monitor,
        "exit": -9,
        "restarts": 0,
        "log": str(out / "logs" / "monitor.log"),
    }
    assert result["reachable_cells"] == 614  # fig6 from its corners
    assert result["covered_cells"] < result["reachable_cells"]
    assert result["coverage"] == round(result["covered_cells"] / 614, 6)
    # every robot was still at work when the monitor was lost (the launcher then stops them)
    assert [(r["id"], r["running"]) for r in result["robots"]] == [(k, True) for k in (1, 2, 3, 4)]
    assert "restarts" not in processes(out)

"""Ctrl-C (SIGINT) or SIGTERM in the middle of a long `sweepteam sim` or `sweepteam run`: the
command stops at a tick and leaves a partial result.json (verdict `interrupted`, coverage so
far), coverage.png and events.jsonl that agree with each other, and `sweepteam check` judges
them on everything but the coverage. Real processes; the tests signal and kill only their own.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "deploy.cli"]
# a drawn count of the progress bar, as --progress writes it off a terminal: "... | 734/7854 ["
DRAWN = re.compile(r"\| (\d+)/(\d+) \[")


def is_alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie, exited but not reaped yet, does not)."""
    try:
        os.kill(pid, 0)
        status = Path(f"/proc/{pid}/status").read_text()
    except (ProcessLookupError, PermissionError, FileNotFoundError):
        return False
    return re.search(r"^State:\s+Z", status, re.MULTILINE) is None


def _start(argv: list[str], tmp_path: Path) -> tuple[subprocess.Popen[str], Path]:
    err = tmp_path / "stderr.txt"
    with err.open("w") as fh:
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=fh, text=True, cwd=ROOT
        )
    return proc, err


def _wait_for_progress(proc: subprocess.Popen[str], err: Path, timeout_s: float) -> int:
    """The first covered count above zero that the bar draws (the run is under way)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        counts = [int(m[1]) for m in DRAWN.finditer(err.read_text())]
        if counts and counts[-1] > 0:
            return counts[-1]
        time.sleep(0.2)
    raise AssertionError(f"no progress drawn (exit {proc.poll()}): {err.read_text()}")


def _finish(proc: subprocess.Popen[str], timeout_s: float) -> tuple[int, str]:
    try:
        stdout, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    return proc.returncode, stdout


def _check_partial_outputs(out: Path, stdout: str) -> dict:
    """result.json, events.jsonl and coverage.png of an interrupted run, and their agreement."""
    result = json.loads((out / "result.json").read_text())
    assert result["verdict"] == "interrupted" and result["finished"] is False
    assert 0 < result["coverage"] < 1
    assert 0 < result["covered_cells"] < result["reachable_cells"]
    summary = json.loads(stdout)  # --json: the one line on stdout
    assert stdout.count("\n") == 1
    assert (summary["verdict"], summary["coverage"]) == ("interrupted", result["coverage"])
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    moves = [e for e in events if e["event"] == "move" and e["granted"]]
    assert moves and max(e["tick"] for e in moves) <= result["ticks"]
    entered = {tuple(r["start"]) for r in result["robots"]} | {tuple(e["dst"]) for e in moves}
    assert len(entered) == result["covered_cells"]  # every covered cell, and no other, entered
    with Image.open(out / "coverage.png") as image:
        image.verify()
    check = subprocess.run(
        [*CLI, "check", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert check.returncode == 0, check.stdout + check.stderr
    assert "verdict 'interrupted'" in check.stdout and "all invariants hold" in check.stdout
    assert re.search(r"n/a +covered or explained", check.stdout), check.stdout
    assert "coverage: not judged, the run was interrupted" in check.stdout
    return result


@pytest.mark.timeout(240)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_leaves_sim_with_a_partial_result(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "maze"
    argv = [*CLI, "sim", "--map", "maze", "--robots", "4", "--progress", "--json"]
    proc, err = _start([*argv, "--out", str(out)], tmp_path)
    try:
        _wait_for_progress(proc, err, timeout_s=120)
        proc.send_signal(sig)
        code, stdout = _finish(proc, timeout_s=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 130, err.read_text()
    assert "Traceback" not in err.read_text()
    assert "sweepteam sim: interrupted at tick" in err.read_text()
    result = _check_partial_outputs(out, stdout)
    last = json.loads((out / "events.jsonl").read_text().splitlines()[-1])
    assert (last["event"], last["verdict"], last["tick"]) == ("end", "interrupted", result["ticks"])


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_ctrl_c_leaves_run_with_a_partial_result_and_no_process(tmp_path: Path) -> None:
    out = tmp_path / "office"
    argv = [*CLI, "run", "--map", "office", "--robots", "4", "--progress", "--json"]
    proc, err = _start([*argv, "--out", str(out)], tmp_path)
    pids: list[int] = []
    try:
        _wait_for_progress(proc, err, timeout_s=120)
        pids = [p["pid"] for p in json.loads((out / "processes.json").read_text())["processes"]]
        assert len(pids) == 3 + 4 and all(is_alive(pid) for pid in pids)
        proc.send_signal(signal.SIGINT)
        code, stdout = _finish(proc, timeout_s=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        left = [pid for pid in pids if is_alive(pid)]
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert not left, f"still running after sweepteam run exited: {left}"
    assert code == 130, err.read_text()
    assert "Traceback" not in err.read_text()
    assert "sweepteam run: interrupted at tick" in err.read_text()
    result = _check_partial_outputs(out, stdout)
    assert result["mode"] == "lockstep"

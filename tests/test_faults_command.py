"""`sweepteam faults`: the command and its report (real processes, kept small: two robots)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bus.codec import DecodeError, DropCounter, decode
from deploy.cli import main
from deploy.faults import FAULT_WINDOW, SCENARIOS, garbage_payloads

ROW_FIELDS = (
    "scenario",
    "seed",
    "coverage",
    "makespan_ratio",
    "collisions",
    "refusals",
    "double_goals",
    "detect_s",
    "recover_s",
    "injector",
    "passed",
    "checker_ok",
    "failed",
    "out_dir",
)


def test_every_garbage_payload_is_dropped_for_the_reason_it_is_made_for() -> None:
    payloads = garbage_payloads(np.random.default_rng(1), robot=2, impostor=3)
    expected = {
        "random": "malformed",
        "truncated": "malformed",
        "oversize": "oversize",
        "unknown_tag": "unknown_tag",
        "bad_version": "bad_version",
        "missing_field": "missing_field",
        "wrong_type": "wrong_type",
    }
    for name, reason in expected.items():
        with pytest.raises(DecodeError) as info:
            decode(payloads[name])
        assert info.value.reason == reason, name
    drops = DropCounter("test")
    assert drops.decode(payloads["wrong_sender"], expect_robot=2) is None
    assert drops.as_dict() == {"sender_mismatch": 1}


def test_every_scenario_states_what_it_injects_and_its_criterion(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["faults", "--list"]) == 0
    text = capsys.readouterr().out
    for name in (
        "baseline",
        "kill-one",
        "kill-all-but-one",
        "kill-all",
        "pause-short",
        "pause-long",
        "restart-robot",
        "late-join",
        "duplicate-id",
        "restart-world",
        "restart-monitor",
        "restart-router",
        "partition-robot",
        "partition-host",
        "latency",
        "drop-10",
        "dup-reorder",
        "garbage-fuzz",
        "crash-before-join",
        "crash-world",
        "crash-monitor",
        "crash-world-unsupervised",
        "crash-monitor-unsupervised",
        "spoof-robot",
        "stale-inc-poison",
        "forge-result",
        "forge-tick",
        "phantom-robot",
        "move-other-robot",
        "fake-coverage",
    ):
        assert name in SCENARIOS and SCENARIOS[name].criterion
        assert f"{name} " in text
    assert "no live robot" in SCENARIOS["kill-all"].criterion


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        pytest.param(["--scenario", "kill-some"], "unknown scenario 'kill-some'", id="scenario"),
        pytest.param(["--seeds", "0"], "--seeds must be at least 1", id="seeds"),
        pytest.param(["--map", "nowhere"], "nowhere", id="map"),
        pytest.param(["--robots", "1", "--scenario", "late-join"], "2 or more", id="robots"),
        pytest.param(
            ["--robots", "1", "--scenario", "crash-before-join"], "2 or more", id="before-join"
        ),
        pytest.param(["--security", "maybe"], "invalid choice: 'maybe'", id="security"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], words: str
) -> None:
    assert main(["faults", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_baseline_and_garbage_fuzz_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "faults"
    code = main(
        [
            "faults",
            "--scenario",
            "garbage-fuzz",
            "--map",
            "fig6",
            "--robots",
            "2",
            "--seeds",
            "1",
            "--out",
            str(out),
            "--quiet",
            "--timeout",
            "60",
        ]
    )
    capsys.readouterr()
    doc = json.loads((out / "report.json").read_text())
    rows = {row["scenario"]: row for row in doc["rows"]}
    assert list(rows) == ["baseline", "garbage-fuzz"]  # the baseline runs first, by itself
    for row in rows.values():
        for name in ROW_FIELDS:
            assert name in row, name
        assert row["seed"] == 0
        assert (Path(row["out_dir"]) / "events.jsonl").exists()
        assert (Path(row["out_dir"]) / "check.json").exists()  # the checker ran on it
        assert (Path(row["out_dir"]) / "timeline.jsonl").exists()
    base, fuzz = rows["baseline"], rows["garbage-fuzz"]
    assert base["passed"], base["failed"]
    assert base["checker_ok"] is True and base["makespan_ratio"] == 1.0
    # the team survives garbage: full coverage, no collision, no refusal
    assert fuzz["coverage"] == 1.0, fuzz["failed"]
    assert fuzz["collisions"] == 0 and fuzz["refusals"] == 0 and fuzz["double_goals"] == 0
    assert fuzz["injector"].startswith("garbage ") and int(fuzz["injector"].split()[1]) > 0
    lo, hi = FAULT_WINDOW
    assert fuzz["fault_times_s"]  # garbage_start / garbage_end were recorded
    assert fuzz["passed"], fuzz["failed"]
    assert code == 0
    report = (out / "report.md").read_text()
    assert "| baseline | 0 | pass |" in report and "| garbage-fuzz | 0 | pass |" in report
    assert "Pass: " in report  # the criteria are stated
    assert lo < hi


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_crash_world_is_restarted_by_the_supervisor(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The experiment starts the roles in turn: the supervisor watches each once it is up."""
    out = tmp_path / "faults"
    argv = ["faults", "--scenario", "crash-world", "--map", "fig6", "--robots", "2"]
    code = main([*argv, "--seeds", "1", "--out", str(out), "--quiet", "--timeout", "60"])
    capsys.readouterr()
    rows = {row["scenario"]: row for row in json.loads((out / "report.json").read_text())["rows"]}
    row = rows["crash-world"]
    assert row["outcome"] == "pass", (row["failed"], row["unmet"], row["error"])
    assert code == 0
    doc = json.loads((Path(row["out_dir"]) / "processes.json").read_text())
    (kill,) = [f for f in row["faults"] if f["fault"] == "kill"]
    assert [(r["role"], r["old_pid"], r["exit"]) for r in doc["restarts"]] == [
        ("world", kill["pid"], -9)
    ]

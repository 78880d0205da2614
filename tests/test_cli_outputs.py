"""What the commands print and draw: --json (one line, nothing else on stdout), --format
png|svg|pdf for figures, --version and the top-level help."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from deploy.cli import main
from deploy.cli_parser import NODE_COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]


class _FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_sim_json_is_one_line_and_no_bar_even_on_a_terminal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out, stdout, stderr = tmp_path / "j", io.StringIO(), _FakeTerminal()
    monkeypatch.setattr(sys, "stdout", stdout)
    monkeypatch.setattr(sys, "stderr", stderr)
    assert main(["sim", "--map", "fig6", "--json", "--out", str(out)]) == 0
    assert stderr.getvalue() == ""
    text = stdout.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")
    summary = json.loads(text)
    result = json.loads((out / "result.json").read_text())
    for key in ("map", "verdict", "coverage", "covered_cells", "reachable_cells", "overlap"):
        assert summary[key] == result[key], key
    assert summary["verdict"] == "finished" and summary["coverage"] == 1.0
    assert summary["robots"] == 4 and summary["out"] == str(out)


def test_sim_json_of_a_run_cut_short(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "short"
    code, stdout, err = _run(
        ["sim", "--map", "fig6", "--max-ticks", "20", "--json", "--out", str(out)], capsys
    )
    assert code == 1 and err == ""
    summary = json.loads(stdout)
    assert summary["verdict"] == "max ticks" and 0 < summary["coverage"] < 1
    assert summary["ticks"] == 20


def test_sim_timeout_leaves_a_partial_result(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "late"
    code, stdout, err = _run(
        ["sim", "--map", "maze", "--timeout", "1", "--json", "--out", str(out)], capsys
    )
    assert code == 1
    assert err.startswith("sweepteam sim: timeout at tick ") and str(out) in err
    summary = json.loads(stdout)
    result = json.loads((out / "result.json").read_text())
    assert summary["verdict"] == result["verdict"] == "timeout"
    assert 0 < result["coverage"] < 1 and result["finished"] is False
    last = json.loads((out / "events.jsonl").read_text().splitlines()[-1])
    assert last == {
        "tick": result["ticks"],
        "robot": 0,
        "event": "end",
        "finished": False,
        "verdict": "timeout",
    }
    assert (out / "coverage.png").is_file()


@pytest.mark.parametrize(("fmt", "magic"), [("svg", b"<?xml"), ("pdf", b"%PDF-")])
def test_sim_format_draws_the_coverage_figure_in_it(
    fmt: str, magic: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / fmt
    code, _, err = _run(["sim", "--map", "fig5", "--format", fmt, "--out", str(out)], capsys)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [
        f"coverage.{fmt}",
        "events.jsonl",
        "result.json",
    ]
    assert (out / f"coverage.{fmt}").read_bytes().startswith(magic)


def test_maps_render_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, stdout, err = _run(
        ["maps", "--render", str(tmp_path), "--map", "fig6", "--format", "svg"], capsys
    )
    assert code == 0, err
    assert (tmp_path / "fig6.svg").read_bytes().startswith(b"<?xml")
    assert str(tmp_path / "fig6.svg") in stdout
    code, _, err = _run(["maps", "--format", "pdf"], capsys)
    assert code == 2 and err.count("\n") == 1 and "--render" in err


def test_maps_json_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    code, stdout, _ = _run(["maps", "--json"], capsys)
    assert code == 0 and stdout.count("\n") == 1
    assert "fig6" in [m["name"] for m in json.loads(stdout)]


def test_check_json_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert _run(["sim", "--map", "fig5", "--quiet", "--out", str(out)], capsys)[0] == 0
    code, stdout, _ = _run(["check", str(out), "--json"], capsys)
    assert code == 0 and stdout.count("\n") == 1
    assert json.loads(stdout)["ok"] is True


def test_version_is_the_packages() -> None:
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "--version"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert (proc.returncode, proc.stdout, proc.stderr) == (0, f"sweepteam {version}\n", "")


def test_top_level_help_names_every_command_and_nothing_to_come(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    commands = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    assert set(NODE_COMMANDS) <= set(commands)
    for name in commands:
        assert name in text
    assert "--version" in text
    for stale in ("later", "not yet", "todo", "coming"):
        assert stale not in text.lower(), stale

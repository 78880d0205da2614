"""The progress bar (sim_world.progress, drawn by tqdm): on a terminal only, or when asked.

On a terminal it redraws one line in place with the count, the elapsed time, the ETA and the
rate; forced on a pipe or a log it writes whole lines instead (no carriage returns); otherwise
it writes nothing. `sweepteam sim` counts reachable cells and ends on the summary's figures.
"""

from __future__ import annotations

import fcntl
import io
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from sim_world.progress import Progress

ROOT = Path(__file__).resolve().parents[1]
# "label:  25%|##5       | 50/200 [00:00<00:01, 123.45cells/s, tick=512]"
BAR = re.compile(
    r"(?P<label>[^\r\n]+?): +(?P<pct>\d+)%\|[^|]*\| (?P<n>\d+)/(?P<total>\d+) "
    r"\[(?P<elapsed>\d\d:\d\d)<(?P<eta>\d\d:\d\d|\?), +(?P<rate>[\d.?]+)(?P<unit>[a-z]*)/s"
)


class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_silent_off_a_terminal() -> None:
    stream = io.StringIO()
    with Progress(100, label="sim", stream=stream) as p:
        for i in range(100):
            p.update(i + 1, tick=i)
    assert stream.getvalue() == ""


def test_forced_off_on_a_terminal() -> None:
    stream = FakeTTY()
    with Progress(10, label="sim", stream=stream, enabled=False) as p:
        p.update(10)
    assert stream.getvalue() == ""


def test_on_a_terminal_count_elapsed_eta_rate_and_one_line() -> None:
    stream = FakeTTY()
    with Progress(200, label="office x4", unit="cells", stream=stream) as p:
        p.update(50, tick=512)
        time.sleep(0.15)  # past the redraw interval
        p.update(80, tick=600)
    text = stream.getvalue()
    assert text.startswith("\r") and text.endswith("\n") and text.count("\n") == 1
    last = BAR.search(text.rsplit("\r", 1)[-1])
    assert last, text
    assert (last["label"], last["pct"], last["n"], last["total"]) == (
        "office x4",
        "40",
        "80",
        "200",
    )
    assert last["unit"] == "cells" and last["eta"] != "?" and float(last["rate"]) > 0
    assert "tick=600" in text


def test_redraws_at_most_ten_times_a_second() -> None:
    stream = FakeTTY()
    start = time.monotonic()
    with Progress(100_000, label="sim", stream=stream) as p:
        for i in range(100_000):
            p.update(i + 1)
    took = time.monotonic() - start
    draws = stream.getvalue().count("\r")
    assert 2 <= draws <= 3 + 10 * took  # the first, one per 0.1 s, and the last
    assert "100%" in stream.getvalue().rsplit("\r", 1)[-1]


def test_forced_on_a_pipe_writes_whole_lines() -> None:
    stream = io.StringIO()
    with Progress(200, label="sim", unit="cells", stream=stream, enabled=True) as p:
        p.update(120)
    text = stream.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert [BAR.search(line)["n"] for line in lines] == ["0", "120"], lines  # type: ignore[index]
    assert all(line == line.rstrip() for line in lines)


def test_finish_sets_the_final_count_and_total() -> None:
    stream = FakeTTY()
    with Progress(100, label="sim", stream=stream) as p:
        p.update(60)
        p.finish(98, 98)  # the run found two cells fewer than it was told
    last = BAR.search(stream.getvalue().rsplit("\r", 1)[-1])
    assert last and (last["pct"], last["n"], last["total"]) == ("100", "98", "98")


def test_the_count_never_goes_back() -> None:
    stream = io.StringIO()
    with Progress(100, label="sim", stream=stream, enabled=True) as p:
        p.update(60)
        p.update(40)
        assert p.value == 60


# -- sweepteam sim on a real terminal ----------------------------------------------------------


def _read_all(master: int) -> bytes:
    chunks = []
    while select.select([master], [], [], 0.2)[0]:
        try:
            data = os.read(master, 65536)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    return b"".join(chunks)


def test_a_terminal_that_tells_no_size_gets_an_80_column_bar() -> None:
    master, slave = pty.openpty()  # a new pty is 0 x 0 until someone sets its size
    try:
        with open(slave, "w", closefd=False) as stream:
            with Progress(100, label="sim", unit="cells", stream=stream) as p:
                p.update(70)
        draws = [d.strip("\n") for d in _read_all(master).decode().split("\r")]
        drawn = [d for d in draws if d][-1]  # (the pty ends the line with "\r\n")
    finally:
        os.close(slave)
        os.close(master)
    assert BAR.search(drawn) and len(drawn) == 80, repr(drawn)


def _run_on_a_terminal(argv: list[str], timeout_s: float = 180.0) -> tuple[int, str]:
    """Run `argv` with stdout and stderr on a 30 x 120 pseudo-terminal; its exit code and what
    it drew."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))
    proc = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=ROOT, close_fds=True
    )
    os.close(slave)
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the other end closed
                    break
                if not data:
                    break
                chunks.append(data)
            elif proc.poll() is not None:
                break
        code = proc.wait(timeout=max(deadline - time.monotonic(), 1.0))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    return code, b"".join(chunks).decode("utf-8", "replace")


def test_sim_on_a_terminal_ends_its_bar_on_the_summarys_reachable_cells(tmp_path: Path) -> None:
    code, screen = _run_on_a_terminal(
        [
            *(sys.executable, "-m", "deploy.cli", "sim", "--map", "office"),
            *("--robots", "4", "--out", str(tmp_path / "office")),
        ]
    )
    assert code == 0, screen
    draws = [m for m in BAR.finditer(screen)]
    assert len(draws) >= 2, screen
    summary = re.search(r"coverage 100\.0% \((\d+)/(\d+) cells\)", screen)
    assert summary, screen
    last = draws[-1]
    assert (last["pct"], last["n"], last["total"]) == ("100", summary[1], summary[2])
    assert last["label"].endswith("office x4") and last["unit"] == "cells"
    assert float(last["rate"]) > 0


@pytest.mark.parametrize("extra", [[], ["--json"]], ids=["default", "json"])
def test_sim_in_a_pipe_draws_no_bar_unless_asked(tmp_path: Path, extra: list[str]) -> None:
    argv = [sys.executable, "-m", "deploy.cli", "sim", "--map", "fig6", *extra]
    quiet = subprocess.run(
        [*argv, "--out", str(tmp_path / "a")], capture_output=True, text=True, cwd=ROOT
    )
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr
    asked = subprocess.run(
        [*argv, "--progress", "--out", str(tmp_path / "b")],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert asked.returncode == 0, asked.stderr
    assert "\r" not in asked.stderr
    lines = asked.stderr.splitlines()
    assert lines and all(BAR.search(line) for line in lines), lines
    assert BAR.search(lines[-1])["pct"] == "100"  # type: ignore[index]
    assert quiet.stdout.count("\n") == asked.stdout.count("\n") == 1

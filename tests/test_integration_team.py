"""Whole teams as real OS processes over real Zenoh on 127.0.0.1 (the last test layer).

Every test starts its own router on a free port, uses a namespace of its own (multicast scouting
is off in every process), and stops only the processes it started, by pid: `launch_team`'s exit
does that for a team, the test itself for anything else it runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import msgpack  # the garbage below is crafted by hand, past the codec
import pytest

from bus.codec import MAX_PAYLOAD_BYTES, encode
from bus.keys import KeySpace
from bus.schemas import Pose, Status
from deploy.launcher import RunOutcome, Team, launch_team
from deploy.scenario import build_scenario
from deploy.team_config import TeamConfig
from sim_world.simulator import SimOptions, simulate, write_outputs

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
WIRE = ROOT / "docs" / "wire.md"
WATCH_POSITIONS = ROOT / "deploy" / "examples" / "watch_positions.py"
FIG6_ROBOTS = 4
Move = tuple[int, tuple[int, ...], tuple[int, ...]]  # (tick, src, dst)
T = TypeVar("T")


@dataclass(frozen=True)
class WatchedRun:
    """A team's outcome, and what watch_positions.py printed (stdout lines, stderr) meanwhile."""

    outcome: RunOutcome
    lines: list[str]
    err: bytes


def unique_namespace() -> str:
    return f"sweepteam-test-{uuid.uuid4().hex[:8]}"


def assert_team_done(outcome: RunOutcome) -> None:
    """Full coverage, no world refusal, every robot finished (Alg. 3)."""
    result = outcome.result
    assert result, f"no result.json in {outcome.out_dir}"
    assert outcome.coverage == 1.0, f"coverage {outcome.coverage}: {result.get('verdict')}"
    assert outcome.collisions == 0, result.get("refusals")
    assert len(result["robots"]) == FIG6_ROBOTS
    assert all(r["finished"] for r in result["robots"]), result["robots"]
    assert outcome.exit_code == 0


def granted_moves(events_path: Path) -> dict[int, list[Move]]:
    """Per robot, the ordered (tick, src, dst) of every granted move in an events.jsonl."""
    moves: dict[int, list[Move]] = {}
    for line in events_path.read_text().splitlines():
        event = json.loads(line)
        if event["event"] == "move" and event["granted"]:
            moves.setdefault(event["robot"], []).append(
                (event["tick"], tuple(event["src"]), tuple(event["dst"]))
            )
    for trace in moves.values():
        trace.sort(key=lambda m: m[0])  # the monitor logs a tick's moves when its WorldLog comes
    return moves


def is_alive(pid: int) -> bool:
    """Whether `pid` runs; a zombie (exited, not yet reaped by whoever adopted it) is dead."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process now has that pid: ours is gone
        return False
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    state = re.search(r"^State:\s+(\S)", status, re.MULTILINE)
    return state is None or state.group(1) not in ("Z", "X")


# --- whole missions ---------------------------------------------------------------------------


async def cover_fig6(out: Path, mode: str, step_period_s: float, *, watch: bool) -> WatchedRun:
    """Four robots on fig6 at the default deadlines over TCP; with `watch`, docs/wire.md's
    observer (watch_positions.py) follows them until it has seen every robot and 40 lines."""
    async with launch_team(
        map="fig6",
        robots=FIG6_ROBOTS,
        mode=mode,
        step_period_s=step_period_s,
        out=out,
        namespace=unique_namespace(),
        timeout_s=75,
    ) as team:
        lines, err = await watch_positions(team, FIG6_ROBOTS, min_lines=40) if watch else ([], b"")
        outcome = await team.wait_done(timeout_s=80)
    return WatchedRun(outcome, lines, err)


def run_on_a_loop_of_its_own(coro: Coroutine[Any, Any, T]) -> T:
    """`coro` on a new event loop (not set as the thread's: pytest-asyncio keeps its own)."""
    with asyncio.Runner(loop_factory=asyncio.new_event_loop) as runner:
        return runner.run(coro)


@pytest.fixture(scope="module")
def lockstep_fig6(tmp_path_factory: pytest.TempPathFactory) -> WatchedRun:
    """One lockstep team on fig6, watched while it runs: the tests that only read what it did
    share it (a team over Zenoh takes seconds to start)."""
    out = tmp_path_factory.mktemp("lockstep-fig6")
    return run_on_a_loop_of_its_own(cover_fig6(out, "lockstep", 0.05, watch=True))


@pytest.mark.timeout(90)
@pytest.mark.parametrize(
    ("mode", "step_period_s"), [("lockstep", 0.05), ("free", 0.05)], ids=["lockstep", "free"]
)
def test_four_robots_cover_fig6(
    request: pytest.FixtureRequest, tmp_path: Path, mode: str, step_period_s: float
) -> None:
    if mode == "lockstep":  # the watched team (module fixture) ran with these very settings
        run: WatchedRun = request.getfixturevalue("lockstep_fig6")
    else:
        run = run_on_a_loop_of_its_own(cover_fig6(tmp_path, mode, step_period_s, watch=False))
    assert_team_done(run.outcome)
    assert run.outcome.result["mode"] == mode


@pytest.mark.timeout(90)
async def test_a_team_on_one_machine_may_talk_over_a_unix_socket(tmp_path: Path) -> None:
    socket = Path("/tmp") / f"sweepteam-test-{uuid.uuid4().hex[:8]}.sock"  # paths are short
    try:
        async with launch_team(
            map="fig6",
            robots=FIG6_ROBOTS,
            out=tmp_path,
            namespace=unique_namespace(),
            listen=f"unixsock-stream/{socket}",
            timeout_s=75,
        ) as team:
            outcome = await team.wait_done(timeout_s=80)
    finally:
        socket.unlink(missing_ok=True)
    assert_team_done(outcome)
    doc = json.loads((tmp_path / "processes.json").read_text())
    assert doc["router"] == f"unixsock-stream/{socket}"


def deadline_misses(team: Team) -> list[str]:
    """What the robots logged about missed lockstep deadlines (agents.robot_node logs them)."""
    lines = []
    for p in team.processes:
        if p.role == "robot":
            lines += [
                line
                for line in p.log_path.read_text().splitlines()
                if any(e in line for e in ("phase_timeout", "tick_closed", "tick_overrun"))
            ]
    lines += [
        line
        for line in team.process("world").log_path.read_text().splitlines()
        if "skipping silent robots" in line
    ]
    return lines


# Every robot loses 5% of its reservations and sends 20% twice: the world and the peers wait for
# it to be sent again (every 0.1 s while the tick lasts), a copy counts once, and the paths stay
# the same.
RESERVE_CHAOS = "drop=0.05,dup=0.2,families=reserve"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("chaos", [False, True], ids=["clean", "reservations lost and duplicated"])
async def test_lockstep_over_zenoh_gives_the_simulation_paths(tmp_path: Path, chaos: bool) -> None:
    scenario = build_scenario("fig6", robots=FIG6_ROBOTS, placement="corners", seed=0)
    sim = simulate(
        scenario.grid_map,
        list(scenario.starts),
        SimOptions(seed=0, placement=scenario.placement),
    )
    write_outputs(sim, tmp_path / "sim", free=scenario.grid_map.free, title="fig6 (sim)")
    stats = {k: tmp_path / f"chaos-robot{k}.json" for k in range(1, FIG6_ROBOTS + 1)}
    robot_args = {
        k: ["--chaos", f"{RESERVE_CHAOS},seed={k},stats={path}"] for k, path in stats.items()
    }
    async with launch_team(
        map="fig6",
        robots=FIG6_ROBOTS,
        placement="corners",
        seed=0,
        mode="lockstep",
        out=tmp_path / "zenoh",
        namespace=unique_namespace(),
        timeout_s=75,
        # generous deadlines: on a loaded machine a missed one would make the paths differ
        tick_timeout_s=20.0,
        phase_timeout_s=10.0,
        robot_args=robot_args if chaos else {},
    ) as team:
        outcome = await team.wait_done(timeout_s=80)
    if chaos:  # the chaos did strike
        counts = [json.loads(path.read_text())["stats"]["reserve"] for path in stats.values()]
        assert sum(c["dropped"] for c in counts) > 0 and sum(c["duplicated"] for c in counts) > 0
    assert_team_done(outcome)
    missed = deadline_misses(team)
    assert not missed, f"a deadline was missed (overloaded machine?), paths may differ: {missed}"

    sim_moves = granted_moves(tmp_path / "sim" / "events.jsonl")
    zenoh_moves = granted_moves(tmp_path / "zenoh" / "events.jsonl")
    assert sorted(zenoh_moves) == sorted(sim_moves) == list(range(1, FIG6_ROBOTS + 1))
    for robot, trace in sim_moves.items():
        got = zenoh_moves[robot]
        first = next(
            (i for i, (a, b) in enumerate(zip(got, trace, strict=False)) if a != b),
            min(len(got), len(trace)),
        )
        assert got == trace, (
            f"robot {robot}: {len(got)} moves over Zenoh, {len(trace)} in the simulation; first "
            f"difference at move {first}: {got[first : first + 3]} vs {trace[first : first + 3]}"
        )
    sim_robots = {r["id"]: r for r in sim.result["robots"]}
    for robot in outcome.result["robots"]:
        expected = sim_robots[robot["id"]]
        assert robot["start"] == expected["start"]
        assert robot["path_length"] == pytest.approx(expected["path_length"], abs=1e-6)
        assert robot["end"] == expected["end"], f"robot {robot['id']}"
        assert robot["regions"] == expected["regions"], f"robot {robot['id']}"
        assert robot["backtracks"] == expected["backtracks"], f"robot {robot['id']}"


@pytest.mark.timeout(120)
async def test_scrambled_start_order_still_covers(tmp_path: Path) -> None:
    """Robots first, then the monitor, then the world, a second apart, and the router last, once
    a client has said that it waits for it: every client waits for the router (bounded, and
    said in its log), robots wait for the world, the world for the monitor; the team still
    finishes."""
    config = TeamConfig(
        scenario=build_scenario("fig6", robots=FIG6_ROBOTS, placement="corners", seed=0),
        out_dir=tmp_path,
        namespace=unique_namespace(),
        timeout_s=100,
    )
    team = Team(config)
    try:
        plan = team.planned()
        for i, role in enumerate(("robot", "monitor", "world")):
            if i:
                await asyncio.sleep(1.0)
            for info in (p for p in plan if p.role == role):
                team.spawn(info)
        # the router only once a client has tried to reach it and said so (60 s at most)
        for _ in range(1200):
            if any("waiting for the router" in p.log_path.read_text() for p in team.processes):
                break
            await asyncio.sleep(0.05)
        await team.start(order=["router"])
        assert [p.role for p in team.processes] == [
            "robot",
            "robot",
            "robot",
            "robot",
            "monitor",
            "world",
            "router",
        ]
        outcome = await team.wait_done(timeout_s=100)
    finally:
        await team.close()
    assert_team_done(outcome)
    logs = {p.log_path.name: p.log_path.read_text() for p in team.processes}
    # the router started only after a client had said it was waiting; those that tried before
    # it listened must have said so, with the bound of the wait
    waited = [name for name, text in logs.items() if "waiting for the router" in text]
    assert waited, logs
    assert all("giving up after" in logs[name] for name in waited)
    for name, text in logs.items():
        if "waiting for the router" in text:
            assert "connected to the router after" in text, name


# --- garbage on the wire ----------------------------------------------------------------------


def garbage_payloads(rng: random.Random, robot: int) -> dict[str, bytes]:
    """One payload per drop reason the codec knows, for keys of robot `robot`."""
    valid = encode(Pose(robot=robot, seq=1, tick=0, cell=(1, 1)))
    impostor = robot % FIG6_ROBOTS + 1  # a real robot id, but not the key's
    return {
        "malformed": bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64))) + b"\xc1",
        "truncated": valid[: len(valid) // 2],
        "oversize": b"\x00" * (MAX_PAYLOAD_BYTES + 1024),
        "unknown_tag": msgpack.packb({"t": "teleport", "v": 1, "robot": robot, "seq": 1}),
        "bad_version": msgpack.packb(
            {"t": "pose", "v": 0, "robot": robot, "seq": 1, "tick": 0, "cell": [1, 1]}
        ),
        "missing_field": msgpack.packb({"t": "pose", "v": 1, "robot": robot}),
        "wrong_type": msgpack.packb(
            {"t": "pose", "v": 1, "robot": robot, "seq": 1, "tick": 0, "cell": [1, 1, 1]}
        ),
        "sender_mismatch": encode(
            Status(
                robot=impostor,
                seq=10**9,
                tick=0,
                mode="done",
                cell=(1, 1),
                path_length=0.0,
                regions=0,
                backtracks=0,
                finished=True,
            )
        ),
    }


async def publish_garbage(team: Team, stop: asyncio.Event) -> int:
    """Until `stop`: every 50 ms, every kind of garbage on one robot's keys and on world/tick."""
    from bus.zenoh_transport import open_zenoh

    rng = random.Random(7)
    keys: KeySpace = team.keys
    client = await open_zenoh(mode="client", connect=[team.listen], name="garbage")
    sent = 0
    try:
        round_ = 0
        while not stop.is_set():
            robot = round_ % FIG6_ROBOTS + 1
            round_ += 1
            targets = [
                keys.pose(robot),
                keys.claim(robot),
                keys.reserve(robot),
                keys.status(robot),
                keys.world_tick(),
            ]
            for name, payload in garbage_payloads(rng, robot).items():
                for key in targets:
                    if name == "oversize" and key != keys.pose(robot):
                        continue  # one big payload a round is plenty
                    await client.publish(key, payload)
                    sent += 1
            try:
                await asyncio.wait_for(stop.wait(), 0.05)
            except TimeoutError:
                pass
    finally:
        await client.close()
    return sent


@pytest.mark.timeout(120)
async def test_garbage_published_into_a_running_team_is_counted_and_survived(
    tmp_path: Path,
) -> None:
    async with launch_team(
        map="fig6",
        robots=FIG6_ROBOTS,
        out=tmp_path,
        namespace=unique_namespace(),
        timeout_s=100,
    ) as team:
        stop = asyncio.Event()
        flood = asyncio.create_task(publish_garbage(team, stop))
        try:
            outcome = await team.wait_done(timeout_s=100)
        finally:
            stop.set()
            sent = await flood
    assert sent > 0
    assert_team_done(outcome)
    dropped = outcome.result["dropped"]
    for reason in (
        "malformed",
        "oversize",
        "unknown_tag",
        "bad_version",
        "missing_field",
        "wrong_type",
        "sender_mismatch",
    ):
        assert dropped.get(reason, 0) > 0, f"monitor counted no {reason}: {dropped}"
    for robot in range(1, FIG6_ROBOTS + 1):  # every robot kept running until the verdict
        assert "Traceback" not in (tmp_path / "logs" / f"robot{robot}.log").read_text()


# --- stopping -----------------------------------------------------------------------------------


def sweepteam_command() -> list[str]:
    script = Path(sys.executable).with_name("sweepteam")
    return [str(script)] if script.exists() else [sys.executable, "-m", "deploy.cli"]


def _ignore_sigint() -> None:  # what a shell script does to the jobs it starts with `&`
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start(argv: list[str], log_path: Path, *, background: bool) -> subprocess.Popen[bytes]:
    """A sweepteam command, its output in `log_path`; `background`: as a shell script's `&`."""
    with log_path.open("wb") as log:
        return subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            preexec_fn=_ignore_sigint if background else None,
        )


@pytest.mark.timeout(90)
@pytest.mark.parametrize("background", [False, True], ids=["foreground", "SIGINT ignored"])
def test_sigterm_stops_sweepteam_run_and_every_process_it_started(
    tmp_path: Path, background: bool
) -> None:
    out = tmp_path / "run"
    # free mode at 10 steps/s: a run of half a minute, so the signal lands while robots move
    argv = [
        *sweepteam_command(),
        "run",
        "--map",
        "fig6",
        "--robots",
        "4",
        "--mode",
        "free",
        "--step-period",
        "0.1",
        "--out",
        str(out),
        "--quiet",
        "--timeout",
        "60",
    ]
    proc = _start(argv, tmp_path / "run.log", background=background)
    pids: list[int] = []
    rc: int | None = None
    try:
        pids = _joined_team_pids(proc, out, FIG6_ROBOTS, timeout_s=60)
        assert pids, f"the team never got going; see {tmp_path / 'run.log'}"
        assert all(is_alive(pid) for pid in pids)
        time.sleep(0.5)  # robots are moving now
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            rc = proc.wait(timeout=4.0)  # 3 s, and a second of slack
        took = time.monotonic() - sent
        alive_at_exit = [pid for pid in pids if is_alive(pid)]
    finally:
        _stop_run(proc, pids)
    assert rc is not None, f"sweepteam run still running {took:.1f} s after SIGTERM"
    assert rc == 130, (tmp_path / "run.log").read_text()
    assert not alive_at_exit, f"still running after sweepteam run exited: {alive_at_exit}"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("background", [False, True], ids=["foreground", "SIGINT ignored"])
def test_sigterm_stops_sweepteam_faults_and_the_team_it_runs(
    tmp_path: Path, background: bool
) -> None:
    """The faults command used to die on SIGTERM and leave its running team behind; started in
    the background by a shell script (SIGINT ignored), it used not to stop at all."""
    out = tmp_path / "faults"
    argv = [*sweepteam_command(), "faults", "--scenario", "kill-one", "--map", "office"]
    argv += ["--seeds", "1", "--out", str(out), "--quiet"]
    team = out / "baseline" / "seed0"  # the first run of the experiment: a team without faults
    proc = _start(argv, tmp_path / "faults.log", background=background)
    pids: list[int] = []
    rc: int | None = None
    try:
        pids = _joined_team_pids(proc, team, 4, timeout_s=90)
        assert pids, f"the baseline team never got going; see {tmp_path / 'faults.log'}"
        proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            rc = proc.wait(timeout=6.0)
        alive_at_exit = [pid for pid in pids if is_alive(pid)]
    finally:
        _stop_run(proc, pids)
    assert rc == 130, (tmp_path / "faults.log").read_text()
    assert not alive_at_exit, f"still running after sweepteam faults exited: {alive_at_exit}"


def _joined_team_pids(
    proc: subprocess.Popen[bytes], out: Path, robots: int, *, timeout_s: float
) -> list[int]:
    """The pids in `out`/processes.json once router, world, monitor and every robot run and each
    robot has joined (its log says where it is); [] if `proc` ends or time runs out first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        doc = _read_processes(out)
        if doc is not None and len(doc["processes"]) == 3 + robots:
            logs = [out / "logs" / f"robot{k}.log" for k in range(1, robots + 1)]
            if all(p.exists() and " at (" in p.read_text() for p in logs):
                return [row["pid"] for row in doc["processes"]]
        time.sleep(0.1)
    return []


def _stop_run(proc: subprocess.Popen[bytes], pids: list[int]) -> None:
    """After a failure: let `sweepteam run` finish stopping its team, then kill what is left of
    it by pid (itself, and the processes its processes.json lists), so no test leaks processes."""
    if proc.poll() is None:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for pid in pids:
        if is_alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _read_processes(out: Path) -> dict | None:
    try:
        return json.loads((out / "processes.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


# --- what the README promises to other clients and to users -----------------------------------


POSITION_LINE = re.compile(r"^tick (\d+) robot (\d+) cell \[(\d+), (\d+)\] (\w+)$")


async def watch_positions(team, robots: int, *, min_lines: int = 0) -> tuple[list[str], bytes]:
    """Run docs/wire.md's observer (watch_positions.py) on `team` until it has printed a
    position of every robot and `min_lines` lines (45 s at most): its lines and stderr."""
    watcher = await asyncio.create_subprocess_exec(
        sys.executable,
        str(WATCH_POSITIONS),
        team.listen,
        team.config.namespace,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    lines: list[str] = []
    try:
        assert watcher.stdout is not None
        seen: set[int] = set()
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline and (len(seen) < robots or len(lines) < min_lines):
            try:
                raw = await asyncio.wait_for(watcher.stdout.readline(), 1.0)
            except TimeoutError:
                continue
            if not raw:
                break  # the script ended
            lines.append(raw.decode().rstrip("\n"))
            if match := POSITION_LINE.match(lines[-1]):
                seen.add(int(match.group(2)))
    finally:
        if watcher.returncode is None:
            watcher.terminate()  # our own child, by pid
        _, err = await watcher.communicate()
    return lines, err


@pytest.mark.timeout(90)
def test_watch_positions_example_prints_a_running_teams_positions(
    lockstep_fig6: WatchedRun,
) -> None:
    grid = build_scenario("fig6", robots=FIG6_ROBOTS).grid_map.free
    lines, err, outcome = lockstep_fig6.lines, lockstep_fig6.err, lockstep_fig6.outcome
    assert b"Traceback" not in err, err.decode()
    assert lines, "watch_positions.py printed nothing"
    seen = {int(m.group(2)) for line in lines if (m := POSITION_LINE.match(line))}
    assert seen == set(range(1, FIG6_ROBOTS + 1)), lines[:20]
    for line in lines:
        match = POSITION_LINE.match(line)
        assert match, f"not a position line: {line!r}"
        row, col = int(match.group(3)), int(match.group(4))
        assert grid[row, col], f"robot on an obstacle: {line}"
    assert_team_done(outcome)


def readme_section(title: str, doc: Path = README) -> str:
    text = doc.read_text()
    start = text.index(f"\n{title}\n") if f"\n{title}\n" in text else text.index(f"{title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


def readme_python_block(title: str, doc: Path = README) -> str:
    section = readme_section(title, doc)
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, f"no python block under {title}"
    return match.group(1)


def test_wire_page_shows_watch_positions_in_full_and_it_needs_no_sweepteam() -> None:
    import ast

    shown = readme_python_block("## Watching a team from any Zenoh client", WIRE)
    assert shown == WATCH_POSITIONS.read_text()
    imported: set[str] = set()
    for node in ast.walk(ast.parse(shown)):
        if isinstance(node, ast.Import):
            imported.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").split(".")[0])
    assert imported == {"sys", "time", "msgpack", "zenoh"}


def test_wire_contract_names_every_message_field() -> None:
    """The wire contract lists every tag and every field (tags and fields are the contract)."""
    from bus.schemas import MESSAGE_TYPES, message_fields

    section = WIRE.read_text()
    for cls in MESSAGE_TYPES:
        tag = cls.TAG  # type: ignore[attr-defined]
        row = re.search(rf"^\| `{tag}` \|.*$", section, re.MULTILINE)
        assert row, f"no row for tag {tag!r} ({cls.__name__})"
        for f in message_fields(cls):
            assert f"`{f.name}`" in row.group(0), f"{tag}: field {f.name} is not documented"

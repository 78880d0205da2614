"""The monitor process's shell over an in-process bus: it starts, watches, and ends cleanly.

A handler that raises (a bug in the core) ends `run` at once with that error, instead of
leaving a monitor that no longer hears anything but never exits.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from bus.codec import DropCounter
from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.options import option_argv, options_from_args
from bus.schemas import DONE, RunResult, Status, WorldInfo
from bus.transport import publish_message, serve_messages, subscribe_messages
from sim_world.maps import load_map
from sim_world.monitor_core import MonitorOptions, Phase
from sim_world.monitor_node import MonitorNode, build_parser, main


def _info() -> WorldInfo:
    return WorldInfo(
        seq=1,
        inc=7,
        map_name="fig5",
        map_source="builtin:fig5",
        shape=load_map("fig5").free.shape,
        mode="lockstep",
        tick=0,
        robots=(1,),
        starts=((1, 1, 1),),
    )


def _done() -> Status:
    return Status(
        robot=1,
        seq=5,
        inc=3,
        tick=9,
        mode=DONE,
        cell=(1, 1),
        path_length=0.0,
        regions=1,
        backtracks=0,
        finished=True,
    )


async def _started(
    tmp_path: Path, **options: object
) -> tuple[InProcBus, KeySpace, MonitorNode, asyncio.Task[int]]:
    bus, keys = InProcBus(), KeySpace("t")
    serve_messages(bus.join(), keys.world_info(), lambda _k, _m: _info(), drops=DropCounter("w"))
    opts = MonitorOptions(out_dir=tmp_path, quiet=True, **options)  # type: ignore[arg-type]
    node = MonitorNode(bus.join(), keys, opts)
    run = asyncio.create_task(node.run(asyncio.Event()))
    for _ in range(500):  # the machine may be busy
        if node.core.phase is Phase.WATCHING:
            break
        await asyncio.sleep(0.02)
    assert node.core.phase is Phase.WATCHING
    return bus, keys, node, run


async def test_a_verdict_writes_the_files_then_publishes_the_run_result(tmp_path: Path) -> None:
    # one robot done on a floor it cannot have covered: "finished" once its word has held
    # done_grace_s (10 s by default; the grace itself is test_monitor_core's)
    bus, keys, node, run = await _started(tmp_path, done_grace_s=0.5)
    robot = bus.join()
    heard: list[RunResult] = []

    def on_result(_key: str, msg: object) -> None:
        assert (tmp_path / "result.json").exists()  # the files come first
        heard.append(msg)  # type: ignore[arg-type]

    subscribe_messages(robot, keys.monitor_result(), on_result, drops=DropCounter("r"))
    await publish_message(robot, keys.status(1), _done())
    assert await asyncio.wait_for(run, 30) == 1  # fig5 is not covered by one cell
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["verdict"] == "finished" and result["messages"] == {"status": 1}
    for _ in range(250):
        if heard:
            break
        await asyncio.sleep(0.02)
    assert [(r.reason, r.finished, r.coverage) for r in heard] == [
        ("finished", True, result["coverage"])
    ]
    assert (tmp_path / "events.jsonl").exists() and (tmp_path / "coverage.png").exists()


async def test_a_handler_error_ends_the_monitor_with_that_error(tmp_path: Path) -> None:
    bus, keys, node, run = await _started(tmp_path)

    def broken(msg: object, now: float) -> None:
        raise KeyError("bug")

    node.core.handle = broken  # type: ignore[method-assign]
    await publish_message(bus.join(), keys.status(1), _done())
    with pytest.raises(ExceptionGroup) as caught:
        await asyncio.wait_for(run, 30)
    assert caught.group_contains(KeyError)
    assert not (tmp_path / "result.json").exists()


def test_bad_flags_are_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--timeout", "-1"]) == 2
    err = capsys.readouterr().err
    assert err == "sweepteam monitor: error: --timeout must be at least 0, got -1.0\n"


def test_the_flags_are_the_options_and_give_them_back() -> None:
    opts = MonitorOptions(
        out_dir=Path("/tmp/x"),
        map_spec="fig6",
        timeout_s=30.0,
        expected_robots=4,
        quiet=True,
        seed=3,
        placement="corners",
        strategy="improved",
    )
    argv = option_argv(opts)
    assert options_from_args(MonitorOptions, build_parser().parse_args(argv)) == opts
    assert options_from_args(MonitorOptions, build_parser().parse_args([])) == MonitorOptions()

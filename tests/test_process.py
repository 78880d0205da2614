"""What every process shares (bus/process.py): its event loop and its --out check."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from bus.process import NodeError, check_out_dir, event_loop_factory, limit_malloc_arenas


@pytest.mark.skipif(sys.platform == "win32", reason="uvloop is not installed on Windows")
def test_processes_run_on_uvloop_unless_asked_not_to(monkeypatch: pytest.MonkeyPatch) -> None:
    import uvloop

    monkeypatch.delenv("SWEEPTEAM_LOOP", raising=False)
    factory = event_loop_factory()
    assert factory is uvloop.new_event_loop
    with asyncio.Runner(loop_factory=factory) as runner:
        assert runner.run(asyncio.sleep(0, result="ran")) == "ran"
        assert isinstance(runner.get_loop(), uvloop.Loop)
    monkeypatch.setenv("SWEEPTEAM_LOOP", "asyncio")
    assert event_loop_factory() is None


def test_malloc_arenas_are_bounded_unless_the_environment_says(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import ctypes.util

    glibc = sys.platform == "linux" and "libc.so.6" in (ctypes.util.find_library("c") or "")
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    assert limit_malloc_arenas() is glibc
    monkeypatch.setenv("MALLOC_ARENA_MAX", "8")  # glibc reads that itself: we leave it be
    assert limit_malloc_arenas() is False


def test_out_dir_check_names_what_is_in_the_way_and_creates_nothing(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(NodeError, match="a file is in the way"):
        check_out_dir(blocker)
    with pytest.raises(NodeError, match=r"file is a file"):
        check_out_dir(blocker / "a" / "b")
    check_out_dir(tmp_path / "new" / "deeper")
    assert not (tmp_path / "new").exists()


# -- a bug ends the whole process (bus.process._supervise, run_node) ------------------------


async def _supervised(body_factory) -> int:
    from bus.inproc import InProcBus
    from bus.process import _supervise

    transport = InProcBus().join("node")
    stop = asyncio.Event()
    try:
        return await _supervise(transport, body_factory(transport, stop), stop)
    finally:
        await transport.close()


async def test_a_handler_error_ends_the_body_and_is_raised() -> None:
    async def body(transport, stop: asyncio.Event) -> int:
        def handler(_key: str, _payload: bytes) -> None:
            raise KeyError("boom")

        transport.subscribe("ns/**", handler)
        await transport.publish("ns/x", b"1")
        await asyncio.sleep(30)  # a half-alive process would sit here
        return 0

    with pytest.raises(KeyError, match="boom"):
        await asyncio.wait_for(_supervised(body), 5)


async def test_a_body_that_raises_after_a_signal_fails_the_run() -> None:
    async def body(_transport, stop: asyncio.Event) -> int:
        stop.set()
        await asyncio.sleep(0.01)
        raise RuntimeError("cleanup went wrong")

    with pytest.raises(RuntimeError, match="cleanup went wrong"):
        await _supervised(body)


async def test_a_body_that_stops_on_the_signal_exits_with_its_code() -> None:
    async def body(_transport, stop: asyncio.Event) -> int:
        asyncio.get_running_loop().call_later(0.01, stop.set)
        await stop.wait()
        return 3

    assert await _supervised(body) == 3


async def test_a_body_that_finishes_after_the_signal_ends_the_wait_at_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The grace after a signal is an upper bound: the process stops when its body is done,
    # not when the grace runs out (every process of a team used to linger for the whole grace).
    monkeypatch.setattr("bus.process.CLOSE_TIMEOUT_S", 600.0)

    async def body(_transport, stop: asyncio.Event) -> int:
        stop.set()
        await asyncio.sleep(0.01)  # the goodbye, after the signal
        return 4

    assert await asyncio.wait_for(_supervised(body), 30) == 4


def test_an_internal_error_is_one_line_with_where_it_happened() -> None:
    from bus.process import describe_bug

    def inner() -> None:
        {}["missing"]

    try:
        inner()
    except KeyError as err:
        text = describe_bug(err)
    assert text.startswith("KeyError: 'missing' (test_process.py:")
    assert text.endswith(" in inner)")


@pytest.mark.integration
def test_run_node_exits_1_with_one_line_when_the_body_has_a_bug(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import argparse

    from bus.process import OneLineParser, add_bus_flags, run_node
    from bus.router import free_tcp_port

    p = OneLineParser(prog="node")
    add_bus_flags(p)
    args = p.parse_args(["--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--namespace", "t1"])
    assert isinstance(args, argparse.Namespace)

    async def body(_transport, _keys, _stop: asyncio.Event) -> int:
        raise ZeroDivisionError("division by zero")

    assert run_node(args, body, name="sweepteam test") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("sweepteam test: security none:")  # said once at start
    err = err[1:]
    assert len(err) == 1
    assert err[0].startswith(
        "sweepteam test: internal error: ZeroDivisionError: division by zero ("
    )

"""`deploy.fault_proxy`: a real TCP proxy in front of a plain echo server, in-process and as a
process controlled by signals."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator

import pytest

from bus.router import free_tcp_port
from deploy.fault_proxy import FaultProxy

pytestmark = pytest.mark.timeout(30)

QUIET_S = 0.3  # long enough to say "nothing came through"


@contextlib.asynccontextmanager
async def echo_server() -> AsyncIterator[int]:
    async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        with contextlib.suppress(ConnectionError):
            while data := await reader.read(4096):
                writer.write(data)
                await writer.drain()
        writer.close()

    server = await asyncio.start_server(echo, "127.0.0.1", 0)
    try:
        yield int(server.sockets[0].getsockname()[1])
    finally:
        server.close()
        await server.wait_closed()


async def connect(port: int) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    return await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 2.0)


async def roundtrip(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, data: bytes, timeout_s: float = 2.0
) -> bytes:
    writer.write(data)
    await writer.drain()
    return await asyncio.wait_for(reader.readexactly(len(data)), timeout_s)


async def test_pass_forwards_both_ways() -> None:
    async with echo_server() as port, FaultProxy(0, "127.0.0.1", port) as proxy:
        assert proxy.mode == "pass"
        reader, writer = await connect(proxy.port)
        assert await roundtrip(reader, writer, b"hello") == b"hello"
        big = os.urandom(300_000)
        assert await roundtrip(reader, writer, big) == big
        writer.close()
        assert proxy.stats["bytes_up"] == proxy.stats["bytes_down"] == 300_005


async def test_latency_delays_each_direction() -> None:
    async with echo_server() as port, FaultProxy(0, "127.0.0.1", port, latency_s=0.1) as proxy:
        reader, writer = await connect(proxy.port)
        started = time.monotonic()
        assert await roundtrip(reader, writer, b"x") == b"x"
        assert time.monotonic() - started >= 0.2  # there and back
        writer.close()


async def test_blackhole_holds_an_open_connection_and_heal_delivers_the_stream_intact() -> None:
    async with echo_server() as port, FaultProxy(0, "127.0.0.1", port) as proxy:
        reader, writer = await connect(proxy.port)
        assert await roundtrip(reader, writer, b"before") == b"before"
        proxy.blackhole()
        writer.write(b"during")
        await writer.drain()
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(reader.readexactly(6), QUIET_S)
        assert not reader.at_eof()  # the connection is open: a partition, not a reset
        assert proxy.connections == 1
        proxy.heal()
        assert await asyncio.wait_for(reader.readexactly(6), 2.0) == b"during"
        assert await roundtrip(reader, writer, b"after") == b"after"
        writer.close()


async def test_blackhole_accepts_new_connections_but_forwards_nothing() -> None:
    async with echo_server() as port, FaultProxy(0, "127.0.0.1", port, mode="blackhole") as proxy:
        reader, writer = await connect(proxy.port)  # the connect itself succeeds
        writer.write(b"ping")
        await writer.drain()
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(reader.readexactly(4), QUIET_S)
        proxy.heal()
        assert await asyncio.wait_for(reader.readexactly(4), 2.0) == b"ping"
        writer.close()


async def test_reset_closes_connections_until_healed() -> None:
    async with echo_server() as port, FaultProxy(0, "127.0.0.1", port) as proxy:
        reader, writer = await connect(proxy.port)
        assert await roundtrip(reader, writer, b"a") == b"a"
        proxy.reset()
        with contextlib.suppress(ConnectionError):
            assert await asyncio.wait_for(reader.read(10), 2.0) == b""
        reader2, writer2 = await connect(proxy.port)  # accepted, then aborted at once
        with contextlib.suppress(ConnectionError):
            assert await asyncio.wait_for(reader2.read(10), 2.0) == b""
        assert proxy.stats["refused"] == 1 and proxy.stats["aborted"] >= 1
        proxy.heal()
        reader3, writer3 = await connect(proxy.port)
        assert await roundtrip(reader3, writer3, b"back") == b"back"
        for w in (writer, writer2, writer3):
            w.close()


async def test_a_dead_target_closes_the_client_connection() -> None:
    dead_port = free_tcp_port()
    async with FaultProxy(0, "127.0.0.1", dead_port) as proxy:
        reader, writer = await connect(proxy.port)
        with contextlib.suppress(ConnectionError):
            assert await asyncio.wait_for(reader.read(10), 2.0) == b""
        assert proxy.stats["upstream_failed"] == 1
        writer.close()


async def test_stop_aborts_connections_and_stops_listening() -> None:
    async with echo_server() as port:
        proxy = await FaultProxy(0, "127.0.0.1", port).start()
        listen_port = proxy.port
        reader, writer = await connect(listen_port)
        assert await roundtrip(reader, writer, b"z") == b"z"
        await proxy.stop()
        with contextlib.suppress(ConnectionError):
            assert await asyncio.wait_for(reader.read(10), 2.0) == b""
        writer.close()
        with pytest.raises(OSError):
            await connect(listen_port)
        await proxy.stop()  # idempotent


def test_bad_mode_and_latency_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown proxy mode"):
        FaultProxy(0, "127.0.0.1", 1, mode="drop")
    with pytest.raises(ValueError, match="latency_s"):
        FaultProxy(0, "127.0.0.1", 1, latency_s=-1)


async def test_the_process_is_controlled_by_signals() -> None:
    async with echo_server() as port:
        listen = free_tcp_port()
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "deploy.fault_proxy",
            "--listen",
            f"127.0.0.1:{listen}",
            "--target",
            f"127.0.0.1:{port}",
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        try:
            assert proc.stdout is not None
            line = await asyncio.wait_for(proc.stdout.readline(), 10.0)
            assert line.decode().startswith(f"fault proxy listening on 127.0.0.1:{listen} -> ")
            reader, writer = await connect(listen)
            assert await roundtrip(reader, writer, b"1") == b"1"
            os.kill(proc.pid, signal.SIGUSR1)
            assert (
                await asyncio.wait_for(proc.stdout.readline(), 5.0)
            ).strip() == b"mode blackhole"
            writer.write(b"2")
            await writer.drain()
            with pytest.raises(TimeoutError):
                await asyncio.wait_for(reader.readexactly(1), QUIET_S)
            os.kill(proc.pid, signal.SIGUSR2)
            assert (await asyncio.wait_for(proc.stdout.readline(), 5.0)).strip() == b"mode pass"
            assert await asyncio.wait_for(reader.readexactly(1), 2.0) == b"2"
            os.kill(proc.pid, signal.SIGHUP)
            assert (await asyncio.wait_for(proc.stdout.readline(), 5.0)).strip() == b"mode reset"
            with contextlib.suppress(ConnectionError):
                assert await asyncio.wait_for(reader.read(10), 2.0) == b""
            writer.close()
            os.kill(proc.pid, signal.SIGTERM)
            assert await asyncio.wait_for(proc.wait(), 5.0) == 0
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        pytest.param(
            ["--listen", "nonsense", "--target", "127.0.0.1:1"], "is not host:port", id="bad_listen"
        ),
        pytest.param(["--listen", "127.0.0.1:0"], "--target", id="missing_target"),
    ],
)
def test_the_process_refuses_bad_flags_in_one_line(argv: list[str], words: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.fault_proxy", *argv],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert proc.returncode == 2
    assert words in proc.stderr and proc.stderr.count("\n") == 1

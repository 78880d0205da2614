"""A TCP fault proxy: put it between one robot and the router and cut that robot's link at will.

```python
async with FaultProxy(0, "127.0.0.1", router_port) as proxy:   # 0: any free port
    ...  # the robot connects to tcp/127.0.0.1:{proxy.port}
    proxy.blackhole()      # a partition: connections stay open, no byte passes either way
    proxy.heal()           # back to pass: what was held goes through, in order
```

Modes:

- ``pass``: every byte is forwarded (after ``latency_s`` in each direction, if set).
- ``blackhole``: a network partition. Established connections stay open but nothing passes:
  the proxy stops reading from both sides, so the bytes wait in the kernel's buffers exactly as
  unacknowledged TCP segments wait out a real partition, and the stream is intact when it heals.
  New connections are accepted (a SYN gets its SYN-ACK) and held without reaching the target.
- ``reset``: every connection is aborted (RST), and so is every new one, until `heal`.

`heal()` is ``pass`` again. `stats` counts connections and bytes.

As a process (for a shell or another machine)::

    python -m deploy.fault_proxy --listen 127.0.0.1:7448 --target 127.0.0.1:7447 [--latency 0.05]

It prints ``fault proxy listening on 127.0.0.1:7448 -> 127.0.0.1:7447 (pass)`` once it
listens, and one line per mode change. Control by signal: SIGUSR1 = blackhole, SIGUSR2 = heal,
SIGHUP = reset; SIGINT/SIGTERM stop it (exit 0). A bad flag is one line and exit code 2.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections import Counter
from collections.abc import Sequence
from types import TracebackType

__all__ = ["MODES", "FaultProxy", "main"]

PASS, BLACKHOLE, RESET = "pass", "blackhole", "reset"
MODES = (PASS, BLACKHOLE, RESET)
CHUNK = 64 * 1024
_EOF = b""


class _Link:
    """One client connection and (once flowing) its upstream connection."""

    __slots__ = ("client", "tasks", "upstream")

    def __init__(self, client: asyncio.StreamWriter) -> None:
        self.client = client
        self.upstream: asyncio.StreamWriter | None = None
        self.tasks: set[asyncio.Task[None]] = set()

    def abort(self) -> None:
        for writer in (self.client, self.upstream):
            if writer is not None:
                writer.transport.abort()
        for task in self.tasks:
            task.cancel()


class FaultProxy:
    """A TCP proxy from ``listen_host:listen_port`` to ``target_host:target_port`` with faults."""

    def __init__(
        self,
        listen_port: int,
        target_host: str,
        target_port: int,
        *,
        listen_host: str = "127.0.0.1",
        latency_s: float = 0.0,
        mode: str = PASS,
        connect_timeout_s: float = 5.0,
    ) -> None:
        if latency_s < 0:
            raise ValueError(f"latency_s must be >= 0, not {latency_s}")
        self.listen_host = listen_host
        self.listen_port = listen_port
        self.target_host = target_host
        self.target_port = target_port
        self.latency_s = float(latency_s)
        self.connect_timeout_s = connect_timeout_s
        self._mode = PASS
        self._flowing: asyncio.Event | None = None
        self._initial_mode = mode
        self._server: asyncio.Server | None = None
        self._links: set[_Link] = set()
        self._handlers: set[asyncio.Task[None]] = set()
        self.stats: Counter[str] = Counter()  # accepted, refused, upstream_failed, bytes_up, ...
        if mode not in MODES:
            raise ValueError(f"unknown proxy mode {mode!r}; expected one of {', '.join(MODES)}")

    # -- life ------------------------------------------------------------------------------

    async def start(self) -> FaultProxy:
        self._flowing = asyncio.Event()
        self._server = await asyncio.start_server(
            self._on_client, self.listen_host, self.listen_port
        )
        self.set_mode(self._initial_mode)
        return self

    @property
    def port(self) -> int:
        """The port actually listened on (useful with ``listen_port=0``)."""
        if self._server is None:
            raise RuntimeError("the proxy is not started")
        return int(self._server.sockets[0].getsockname()[1])

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint of the proxy: ``tcp/127.0.0.1:<port>``."""
        return f"tcp/{self.listen_host}:{self.port}"

    async def stop(self) -> None:
        """Stop listening and abort every connection (idempotent)."""
        if self._server is not None:
            self._server.close()
            self._abort_all()
            for task in list(self._handlers):
                task.cancel()
            await asyncio.gather(*self._handlers, return_exceptions=True)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None

    async def __aenter__(self) -> FaultProxy:
        return await self.start()

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.stop()

    # -- faults ----------------------------------------------------------------------------

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def connections(self) -> int:
        return len(self._links)

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown proxy mode {mode!r}; expected one of {', '.join(MODES)}")
        if self._flowing is None:
            raise RuntimeError("start the proxy before changing its mode")
        self._mode = mode
        if mode == PASS:
            self._flowing.set()
        else:
            self._flowing.clear()
        if mode == RESET:
            self._abort_all()

    def blackhole(self) -> None:
        self.set_mode(BLACKHOLE)

    def heal(self) -> None:
        self.set_mode(PASS)

    def reset(self) -> None:
        self.set_mode(RESET)

    def _abort_all(self) -> None:
        for link in list(self._links):
            link.abort()
            self.stats["aborted"] += 1
        self._links.clear()

    # -- forwarding ------------------------------------------------------------------------

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None and self._flowing is not None
        self._handlers.add(task)
        self.stats["accepted"] += 1
        link = _Link(writer)
        try:
            if self._mode == RESET:
                self.stats["refused"] += 1
                writer.transport.abort()
                return
            self._links.add(link)
            await self._flowing.wait()  # blackholed: accepted, held, nothing reaches the target
            try:
                up_reader, up_writer = await asyncio.wait_for(
                    asyncio.open_connection(self.target_host, self.target_port),
                    self.connect_timeout_s,
                )
            except (OSError, TimeoutError):
                self.stats["upstream_failed"] += 1
                writer.transport.abort()
                return
            link.upstream = up_writer
            if link not in self._links:  # reset while we were connecting
                up_writer.transport.abort()
                return
            up = asyncio.ensure_future(self._pump(reader, up_writer, "bytes_up"))
            down = asyncio.ensure_future(self._pump(up_reader, writer, "bytes_down"))
            link.tasks.update((up, down))
            await asyncio.gather(up, down, return_exceptions=True)
        except asyncio.CancelledError:
            pass
        finally:
            self._links.discard(link)
            link.abort()
            self._handlers.discard(task)

    async def _pump(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, counter: str
    ) -> None:
        """One direction: read, wait `latency_s`, write; hold everything while not flowing."""
        assert self._flowing is not None
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def read() -> None:
            while True:
                await self._flowing.wait()  # type: ignore[union-attr]
                try:
                    data = await reader.read(CHUNK)
                except (ConnectionError, OSError):
                    data = _EOF
                await queue.put((loop.time() + self.latency_s, data))
                if not data:
                    return

        reading = asyncio.ensure_future(read())
        try:
            while True:
                due, data = await queue.get()
                delay = due - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                await self._flowing.wait()
                if not data:
                    with contextlib.suppress(OSError):
                        if writer.can_write_eof():
                            writer.write_eof()  # a half-close goes through as one
                    return
                writer.write(data)
                await writer.drain()
                self.stats[counter] += len(data)
        except (ConnectionError, OSError):
            return
        finally:
            reading.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reading


# --- the process -------------------------------------------------------------------------------


def _host_port(text: str, flag: str) -> tuple[str, int]:
    text = text.removeprefix("tcp/")
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{flag} {text!r} is not host:port")
    return host, int(port)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


async def _serve(proxy: FaultProxy) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()

    def change(mode: str) -> None:
        proxy.set_mode(mode)
        print(f"mode {mode}", flush=True)

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    loop.add_signal_handler(signal.SIGUSR1, change, BLACKHOLE)
    loop.add_signal_handler(signal.SIGUSR2, change, PASS)
    loop.add_signal_handler(signal.SIGHUP, change, RESET)
    await proxy.start()
    print(
        f"fault proxy listening on {proxy.listen_host}:{proxy.port} -> "
        f"{proxy.target_host}:{proxy.target_port} ({proxy.mode})",
        flush=True,
    )
    try:
        await stop.wait()
    finally:
        await proxy.stop()


def main(argv: Sequence[str] | None = None) -> int:
    p = _Parser(prog="python -m deploy.fault_proxy", description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True, help="host:port to listen on (port 0: any)")
    p.add_argument("--target", required=True, help="host:port to forward to (the router)")
    p.add_argument("--latency", type=float, default=0.0, help="seconds added in each direction")
    p.add_argument("--mode", choices=MODES, default=PASS, help="the mode to start in")
    args = p.parse_args(argv)
    try:
        listen_host, listen_port = _host_port(args.listen, "--listen")
        target_host, target_port = _host_port(args.target, "--target")
        proxy = FaultProxy(
            listen_port,
            target_host,
            target_port,
            listen_host=listen_host,
            latency_s=args.latency,
            mode=args.mode,
        )
    except ValueError as err:
        print(f"{p.prog}: error: {err}", file=sys.stderr)
        return 2
    try:
        asyncio.run(_serve(proxy))
    except OSError as err:  # cannot listen
        print(
            f"{p.prog}: error: cannot listen on {args.listen}: {err.strerror or err}",
            file=sys.stderr,
        )
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

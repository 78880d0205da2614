"""What every sweepteam process shares: bus flags, the Zenoh session, signals, shutdown.

`run_node(args, body)` opens the transport from the flags, runs `body(transport, keys, stop)`
until it returns or SIGINT/SIGTERM sets `stop`, and closes the session within a bounded time.
A bad flag or an unusable setting is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

from bus.keys import KeySpace
from bus.transport import Transport, TransportError

EXIT_BAD_INPUT = 2
CLOSE_TIMEOUT_S = 2.0
# A client started before its router (any start order must work) retries this long, reporting it.
CONNECT_WAIT_S = 30.0
CONNECT_RETRY_S = 0.25
CONNECT_REPORT_S = 5.0

log = logging.getLogger("sweepteam.process")

NodeBody = Callable[[Transport, KeySpace, asyncio.Event], Awaitable[int]]


class NodeError(Exception):
    """A process cannot run as asked; the message is one line, the exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not usage + message
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def add_bus_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (repeatable)",
    )
    p.add_argument(
        "--namespace", default="sweepteam", help="key prefix of this team (default sweepteam)"
    )
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="Zenoh json5 config for everything the flags don't cover",
    )
    p.add_argument(
        "--zenoh-mode",
        choices=("client", "peer"),
        default=None,
        help="default: client when --connect is given, else peer",
    )
    p.add_argument("--log-level", default="WARNING", help="DEBUG, INFO, WARNING (default), ERROR")


def parse_cell(text: str, what: str) -> tuple[int, int]:
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise NodeError(f"{what} {text!r} is not 'row,col'") from None


def check_out_dir(path: Path, what: str = "--out") -> None:
    """Fail now, not at the end of a run, when the output directory `path` cannot be made: a
    file is in the way, or the nearest existing folder is not writable. Creates nothing.

    Raises NodeError naming the path and why."""
    existing = path
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        where = "" if existing == path else f" ({existing} is a file)"
        raise NodeError(f"{what} {path}: a file is in the way of the directory{where}")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise NodeError(f"{what} {path}: {existing} is not writable")


def event_loop_factory() -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The event loop the processes run on: uvloop where it is installed, else asyncio's own.

    Every message a process receives wakes its loop from a Zenoh thread
    (``call_soon_threadsafe``) and runs a few callbacks; uvloop does both with less CPU, which is
    what bounds a lockstep team on a small machine (office, 4 robots, 2 cores, 5 interleaved
    pairs: 158 -> 187 ticks/s, 9.9 -> 8.6 ms of CPU per tick for the whole team).
    ``SWEEPTEAM_LOOP=asyncio`` picks asyncio's loop (to compare, or to debug with its tools).
    """
    if os.environ.get("SWEEPTEAM_LOOP", "").lower() == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop


def run_node(args: argparse.Namespace, body: NodeBody, *, name: str) -> int:
    """Run `body` in a fresh event loop with the process's transport; return its exit code."""
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        keys = KeySpace(args.namespace)
    except ValueError as err:
        print(f"{name}: error: --namespace: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        with asyncio.Runner(loop_factory=event_loop_factory()) as runner:
            return runner.run(_main(args, body, keys, name))
    except NodeError as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


async def _main(args: argparse.Namespace, body: NodeBody, keys: KeySpace, name: str) -> int:
    from bus.zenoh_transport import open_zenoh

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    mode = args.zenoh_mode or ("client" if args.connect else "peer")
    started = time.monotonic()
    reported = 0.0
    while True:
        try:
            transport = await open_zenoh(
                mode=mode,
                connect=args.connect,
                listen=args.listen,
                config_file=args.zenoh_config,
                name=name,
            )
            break
        except ValueError as err:
            raise NodeError(str(err)) from None
        except TransportError as err:
            # Only a client waits: its router may not be up yet. Anything else fails at once.
            waited = time.monotonic() - started
            if mode != "client" or not args.connect or waited > CONNECT_WAIT_S:
                detail = f" (waited {waited:.1f} s)" if waited > 1 else ""
                raise NodeError(f"{err}{detail}") from None
            if not reported or waited - reported >= CONNECT_REPORT_S:
                reported = max(waited, 1e-9)
                log.warning(
                    "waiting for the router at %s (%.1f s so far, giving up after %.0f s)",
                    " ".join(args.connect),
                    waited,
                    CONNECT_WAIT_S,
                )
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), CONNECT_RETRY_S)
        if stop.is_set():
            return 0
    if reported:
        log.info("connected to the router after %.1f s", time.monotonic() - started)
    try:
        work = asyncio.create_task(body(transport, keys, stop))
        stopper = asyncio.create_task(stop.wait())
        done, _ = await asyncio.wait({work, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if work not in done:  # a signal: give the body a moment to finish cleanly
            try:
                await asyncio.wait_for(work, CLOSE_TIMEOUT_S)
            except (TimeoutError, asyncio.CancelledError):
                pass
            stopper.cancel()
            return 0 if not work.done() or work.cancelled() or work.exception() else work.result()
        stopper.cancel()
        return work.result()
    finally:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(transport.close(), CLOSE_TIMEOUT_S)

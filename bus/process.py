"""What every sweepteam process shares: bus flags, the Zenoh session, signals, shutdown.

`run_node(args, body)` opens the transport from the flags, runs `body(transport, keys, stop)`
until it returns or SIGINT/SIGTERM sets `stop`, and closes the session within a bounded time.
A bad flag or an unusable setting is one line on stderr and exit code 2. A bug (the body or a
message handler raised) ends the whole process with one line on stderr and exit code 1: never a
process that is half alive, and never exit 0 for a body that failed, after a signal too.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import logging
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

from bus.keys import KeySpace
from bus.options import OptionError
from bus.transport import Transport, TransportError
from bus.zenoh_security import (
    MTLS,
    SECURITY_MODES,
    Security,
    SecurityError,
    client_tls,
    common_name,
    security_mode,
    security_notes,
)

EXIT_BUG = 1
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
    p.add_argument(
        "--security",
        choices=SECURITY_MODES,
        default=None,
        help="none (default without --pki; plain connections, for loopback) or mtls (default "
        "with --pki: TLS, a certificate per process, the router's access control; "
        "docs/security.md)",
    )
    p.add_argument(
        "--pki",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --security mtls: the team's certificates (`sweepteam pki init`)",
    )
    p.add_argument("--log-level", default="WARNING", help="DEBUG, INFO, WARNING (default), ERROR")


def bus_security(args: argparse.Namespace, name: str) -> Security:
    """The process's `Security` from --security and --pki, checked against its endpoints; with
    mtls its certificate is the one of its role (the last word of `name`), or robot-<--id>.

    Raises NodeError (one line) when it cannot work."""
    mode = security_mode(getattr(args, "security", None), getattr(args, "pki", None))
    zenoh_mode = args.zenoh_mode or ("client" if args.connect else "peer")
    try:
        cert = ""
        if mode == MTLS:
            robot = getattr(args, "id", None)
            cert = (
                common_name("robot", robot) if robot is not None else common_name(name.split()[-1])
            )
        security = Security(mode, getattr(args, "pki", None), cert)
        security.check_endpoints([*args.connect, *args.listen], zenoh_mode=zenoh_mode)
        security.check_files()
    except SecurityError as err:
        raise NodeError(str(err)) from None
    for line in security_notes(security, listen=args.listen, zenoh_mode=zenoh_mode):
        print(f"{name}: {line}", file=sys.stderr, flush=True)
    return security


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


MALLOC_ARENAS = 2
_M_ARENA_MAX = -8  # glibc's mallopt parameter


def limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """At most `arenas` glibc malloc arenas for this process, unless MALLOC_ARENA_MAX says.

    Zenoh's threads each take an arena of their own, and the 64 KiB buffers of a flood that
    they free stay in it: issue 13's flood for 25 s grew every process by ~40 MB, ~20 MB with
    two arenas (docs/security.md, load shedding). Call it before the Zenoh session is opened;
    True if it took (False without glibc, or when the environment sets it)."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    try:
        return ctypes.CDLL(None).mallopt(_M_ARENA_MAX, arenas) == 1
    except (OSError, AttributeError):  # no glibc (musl, macOS)
        return False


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
    limit_malloc_arenas()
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
    except (NodeError, OptionError) as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130
    except Exception as err:  # a bug of ours: one line, where it happened, and exit 1
        cause = _first_leaf(err)
        if isinstance(cause, NodeError | OptionError):
            print(f"{name}: error: {cause}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(f"{name}: internal error: {describe_bug(cause)}", file=sys.stderr)
        log.debug("internal error", exc_info=err)
        return EXIT_BUG


def _first_leaf(err: BaseException) -> BaseException:
    """The first exception inside (nested) exception groups, e.g. from a TaskGroup."""
    while isinstance(err, BaseExceptionGroup) and err.exceptions:
        err = err.exceptions[0]
    return err


def describe_bug(err: BaseException) -> str:
    """`KeyError: 3 (world_core.py:120 in settle)`: the exception and its innermost frame."""
    tb = err.__traceback__
    where = ""
    while tb is not None:
        frame = tb.tb_frame
        where = f" ({Path(frame.f_code.co_filename).name}:{tb.tb_lineno} in {frame.f_code.co_name})"
        tb = tb.tb_next
    text = str(err).splitlines()[0] if str(err) else ""
    return f"{type(err).__name__}{': ' + text if text else ''}{where}"


async def _main(args: argparse.Namespace, body: NodeBody, keys: KeySpace, name: str) -> int:
    from bus.zenoh_transport import open_zenoh

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    mode = args.zenoh_mode or ("client" if args.connect else "peer")
    security = bus_security(args, name)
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
                settings=client_tls(security),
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
        return await _supervise(transport, body(transport, keys, stop), stop)
    finally:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(transport.close(), CLOSE_TIMEOUT_S)


async def _supervise(transport: Transport, body: Awaitable[int], stop: asyncio.Event) -> int:
    """Run the body beside the transport's handler errors: the first handler exception ends the
    body and is raised (exit 1). After a signal the body gets `CLOSE_TIMEOUT_S` to finish; one
    that does not is cancelled (exit 0: it was asked to stop), one that raised fails the run."""
    work = asyncio.ensure_future(body)
    errors = asyncio.create_task(transport.raise_handler_errors())
    stopper = asyncio.create_task(stop.wait())
    try:
        done, _ = await asyncio.wait({work, errors, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if errors in done:
            errors.result()  # raises the handler's exception
        if work not in done:  # a signal: give the body a moment to finish cleanly
            done, _ = await asyncio.wait(
                {work, errors}, timeout=CLOSE_TIMEOUT_S, return_when=asyncio.FIRST_COMPLETED
            )
            if errors in done:
                errors.result()
            if work not in done:
                return 0
        return 0 if work.cancelled() else work.result()
    finally:
        for task in (work, errors, stopper):
            task.cancel()
        await asyncio.gather(work, errors, stopper, return_exceptions=True)

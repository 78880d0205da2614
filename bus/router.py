"""A Zenoh router as a Python session in ``router`` mode: no ``zenohd`` binary needed.

Robots, world and monitor connect to it as clients (the router relays for them) or as peers
(the router's gossip introduces them; they then talk directly, so peers must listen).
In production a real ``zenohd`` can take its place; nothing else changes.

Run it on its own::

    python -m bus.router --listen tcp/127.0.0.1:7447 [--listen ...] [--config router.json5]
    python -m bus.router --listen tls/0.0.0.0:7447 --security mtls --pki pki/ [--namespace NS]
    python -m bus.router --listen tcp/10.0.0.2:7447 --connect tcp/10.0.0.1:7447   # a mesh

With ``--connect`` it joins other routers (each pair connected once is enough; Zenoh's link
state routing finds the paths, and a lost link is dialled again until it comes back).

It prints ``router listening on <endpoints>`` once ready and exits cleanly on SIGINT/SIGTERM.
With ``--security mtls`` it accepts only clients with a certificate of the team's CA and applies
the access control generated from the PKI's roster for the team `--namespace`
(bus/zenoh_security.py).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import socket
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from bus.process import limit_malloc_arenas
from bus.transport import TransportError
from bus.zenoh_security import (
    MTLS,
    SECURITY_MODES,
    Security,
    SecurityError,
    router_tls,
    security_mode,
    security_notes,
)
from bus.zenoh_transport import build_config, open_session

__all__ = ["DEFAULT_LISTEN", "free_tcp_port", "main", "open_router", "run_router"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN_TLS = "tls/127.0.0.1:7447"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (bind to port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def open_router(
    listen: Sequence[str],
    *,
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    scouting_multicast: bool | None = False,
    settings: Mapping[str, Any] | None = None,
) -> zenoh.Session:
    """A Zenoh session in router mode listening on `listen` and joining the routers `connect`
    (blocking; close it when done); `settings` as in `build_config` (TLS and access control:
    `bus.zenoh_security.router_tls`).

    Raises TransportError when Zenoh cannot listen (e.g. the port is taken).
    """
    if not listen and config_file is None:
        raise ValueError("a router needs at least one listen endpoint")
    config = build_config(
        mode="router",
        listen=listen,
        connect=connect,
        config_file=config_file,
        scouting_multicast=scouting_multicast,
        settings=settings,
    )
    return open_session(config, what=f"router listening on {list(listen)}")


async def run_router(
    listen: Sequence[str],
    *,
    stop: asyncio.Event,
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    on_ready: Callable[[zenoh.Session], None] | None = None,
    settings: Mapping[str, Any] | None = None,
) -> None:
    """Run a router until `stop` is set; open and close happen in worker threads."""
    session = await asyncio.to_thread(
        open_router, listen, connect=connect, config_file=config_file, settings=settings
    )
    try:
        if on_ready is not None:
            on_ready(session)
        await stop.wait()
    finally:
        await asyncio.to_thread(session.close)


def build_parser() -> argparse.ArgumentParser:
    """`sweepteam router`'s flags."""
    parser = argparse.ArgumentParser(
        prog="python -m bus.router", description="A Zenoh router (a Python session in router mode)."
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN})",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to join, repeatable (a mesh of routers; kept up, redialled)",
    )
    parser.add_argument("--config", metavar="FILE", help="a zenoh json5 config file")
    parser.add_argument(
        "--security",
        choices=SECURITY_MODES,
        default=None,
        help="none (default without --pki; plain connections, for loopback) or mtls (default "
        "with --pki: clients need a certificate of the team CA; access control from the roster)",
    )
    parser.add_argument(
        "--pki", type=Path, default=None, metavar="DIR", help="with --security mtls: the team's PKI"
    )
    parser.add_argument(
        "--namespace",
        default="sweepteam",
        help="with --security mtls: the team whose keys the access control covers",
    )
    return parser


def router_security(args: argparse.Namespace, listen: Sequence[str]) -> dict[str, Any]:
    """The router's TLS and access control settings from its flags (empty with none), after
    printing the start notes; SecurityError (one line) when they cannot work."""
    security = Security(args.security, args.pki, "router" if args.security == MTLS else "")
    security.check_endpoints([*listen, *args.connect], zenoh_mode="router")
    security.check_files()
    for line in security_notes(security, listen=listen, zenoh_mode="router"):
        print(f"router: {line}", file=sys.stderr, flush=True)
    return router_tls(security, args.namespace)


async def _serve(
    listen: list[str],
    config_file: str | None,
    settings: Mapping[str, Any] | None = None,
    connect: Sequence[str] = (),
) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    def ready(_: zenoh.Session) -> None:
        where = " ".join(listen) if listen else f"the endpoints of {config_file}"
        print(f"router listening on {where}", flush=True)

    await run_router(
        listen,
        stop=stop,
        connect=connect,
        config_file=config_file,
        on_ready=ready,
        settings=settings,
    )


def main(argv: Sequence[str] | None = None) -> int:
    limit_malloc_arenas()  # before the session's threads start
    args = build_parser().parse_args(argv)
    args.security = security_mode(args.security, args.pki)
    default = DEFAULT_LISTEN_TLS if args.security == MTLS else DEFAULT_LISTEN
    listen = args.listen or ([] if args.config else [default])
    try:
        settings = router_security(args, listen)
        asyncio.run(_serve(listen, args.config, settings, args.connect))
    except (TransportError, SecurityError, ValueError) as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())

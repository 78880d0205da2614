"""pytest fixtures for testing a sweepteam over real Zenoh on 127.0.0.1 (the `sweepteam` plugin).

Installing sweepteam registers this module as a pytest plugin (entry point ``pytest11``), so
its fixtures are there in any test of a project that has sweepteam installed:

- ``zenoh_router``: a Zenoh router process (``python -m bus.router``) on a free port of
  127.0.0.1, for this test only. It has ``.endpoint`` (``"tcp/127.0.0.1:40123"``), a unique
  ``.namespace`` (``"sweepteam-test-<uuid8>"``), that namespace's ``.keys``
  (`bus.keys.KeySpace`) and ``.pid``. Teardown stops that pid and no other (SIGTERM, then
  SIGKILL after 2 s).
- ``sweepteam_team_factory``: ``async with sweepteam_team_factory(map="fig6", robots=4) as
  team:`` starts a whole team as OS processes (`deploy.launcher.launch_team`, which takes the
  same keyword arguments), with its files under the test's ``tmp_path`` (``team1``, ``team2``
  ...), a unique namespace and a monitor timeout of 120 s unless given. Leaving the block stops
  every process of the team, by pid; so does the fixture's teardown, should a test leave a team
  running.

Both fixtures are plain (synchronous) fixtures, so they work with and without pytest-asyncio,
in ``auto`` and ``strict`` mode, and with ``filterwarnings = ["error"]``. An ``async def`` test
that uses one of them and that no other plugin runs (no pytest-asyncio, or its strict mode
without a marker) is run here, on a new event loop of its own: a fresh project needs no
configuration. Nothing here imports zenoh until a fixture is used, so collecting stays fast.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import AsyncIterator, Iterator
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from bus.keys import KeySpace

if TYPE_CHECKING:
    from deploy.launcher import Team

__all__ = [
    "RouterProcess",
    "TeamFactory",
    "start_router",
    "stop_process",
    "sweepteam_team_factory",
    "unique_namespace",
    "zenoh_router",
]

ROUTER_READY_TIMEOUT_S = 10.0
STOP_GRACE_S = 2.0
TEAM_TIMEOUT_S = 120.0  # the monitor's default verdict deadline in a test
_START_ATTEMPTS = 5  # a free port can be taken between probing it and the router binding it


def unique_namespace() -> str:
    """A namespace no other test uses: ``sweepteam-test-<8 hex digits>``."""
    return f"sweepteam-test-{uuid.uuid4().hex[:8]}"


@dataclass(frozen=True, slots=True)
class RouterProcess:
    """A running router process and the namespace a test should put its keys under."""

    endpoint: str  # "tcp/127.0.0.1:<port>", what clients pass to --connect
    namespace: str
    keys: KeySpace
    pid: int
    log_path: Path


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _accepts_connections(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def stop_process(popen: subprocess.Popen[Any], grace_s: float = STOP_GRACE_S) -> None:
    """SIGTERM `popen`'s pid, SIGKILL it after `grace_s`, and reap it (idempotent)."""
    if popen.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(popen.pid, signal.SIGTERM)
        try:
            popen.wait(grace_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.kill(popen.pid, signal.SIGKILL)
    popen.wait()


def start_router(
    log_path: Path, *, ready_timeout_s: float = ROUTER_READY_TIMEOUT_S
) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``python -m bus.router`` on a free port of 127.0.0.1; return it once it listens.

    Raises RuntimeError (naming the log file) when no attempt comes up.
    """
    log_path.parent.mkdir(parents=True, exist_ok=True)
    last = ""
    for _ in range(_START_ATTEMPTS):
        port = _free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        with log_path.open("ab") as log:
            popen = subprocess.Popen(
                [sys.executable, "-m", "bus.router", "--listen", endpoint],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # a Ctrl-C on the terminal reaches pytest, not the router
            )
        deadline = time.monotonic() + ready_timeout_s
        while popen.poll() is None and time.monotonic() < deadline:
            if _accepts_connections(port):
                return popen, endpoint
            time.sleep(0.05)
        last = f"exit code {popen.poll()}" if popen.poll() is not None else "timeout"
        stop_process(popen)
    raise RuntimeError(f"no zenoh router came up on 127.0.0.1 ({last}); see {log_path}")


@pytest.fixture
def zenoh_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RouterProcess]:
    """A Zenoh router process on 127.0.0.1:<free port> for this test, and a unique namespace."""
    log_path = tmp_path_factory.mktemp("zenoh_router") / "router.log"
    popen, endpoint = start_router(log_path)
    namespace = unique_namespace()
    try:
        yield RouterProcess(
            endpoint=endpoint,
            namespace=namespace,
            keys=KeySpace(namespace),
            pid=popen.pid,
            log_path=log_path,
        )
    finally:
        stop_process(popen)


OUR_FIXTURES = frozenset({"zenoh_router", "sweepteam_team_factory"})
OTHER_RUNNERS = ("anyio", "trio")  # markers of async tests another plugin runs


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem: pytest.Function) -> bool | None:
    """Run an ``async def`` test of ours that is still a coroutine function when it is called:
    pytest-asyncio has replaced the ones it runs by then, and pytest itself would fail it."""
    test = pyfuncitem.obj
    if not inspect.iscoroutinefunction(test) or not OUR_FIXTURES & set(pyfuncitem.fixturenames):
        return None
    if any(pyfuncitem.get_closest_marker(name) for name in OTHER_RUNNERS):
        return None
    kwargs = {name: pyfuncitem.funcargs[name] for name in pyfuncitem._fixtureinfo.argnames}
    asyncio.run(test(**kwargs))
    return True


class TeamFactory:
    """Starts teams for one test: ``async with factory(**launch_team_kwargs) as team: ...``."""

    def __init__(self, base_dir: Path) -> None:
        self.base_dir = base_dir
        self.teams: list[Team] = []
        self._made = 0

    def __call__(self, **kwargs: Any) -> AbstractAsyncContextManager[Team]:
        """`deploy.launcher.launch_team(**kwargs)`, with test defaults for out, namespace and
        timeout_s."""
        self._made += 1
        kwargs.setdefault("out", self.base_dir / f"team{self._made}")
        kwargs.setdefault("namespace", unique_namespace())
        kwargs.setdefault("timeout_s", TEAM_TIMEOUT_S)
        return self._launch(kwargs)

    @asynccontextmanager
    async def _launch(self, kwargs: dict[str, Any]) -> AsyncIterator[Team]:
        from deploy.launcher import launch_team  # imports zenoh: only when a test starts a team

        async with launch_team(**kwargs) as team:
            self.teams.append(team)
            yield team

    def stop_all(self) -> None:
        """Stop what is left of every team started here (by pid; normally nothing is)."""
        for team in self.teams:
            team.stop_all()


@pytest.fixture
def sweepteam_team_factory(tmp_path: Path) -> Iterator[TeamFactory]:
    """Start whole teams (router, world, monitor, robots as OS processes) inside a test."""
    factory = TeamFactory(tmp_path)
    try:
        yield factory
    finally:
        factory.stop_all()

"""Shared fixtures.

Bus fixtures: `zenoh_router` (one Python router session on 127.0.0.1:<free port>, multicast
scouting off, shared by the whole test session; tests stay apart by namespace), `namespace` and
`keys` (unique per test), and `transports`, parametrised over the in-process bus and real
Zenoh (clients of the router, and peers connected to it): ``await transports.make()`` returns a
new participant; every participant is closed after the test, even when it fails, and a
handler exception that nobody expected fails the test.
"""

from __future__ import annotations

import uuid
from collections.abc import AsyncIterator, Iterator

import pytest

from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.router import free_tcp_port, open_router
from bus.transport import Transport, TransportError
from bus.zenoh_transport import open_zenoh

BUS_KINDS = ("inproc", "zenoh_client", "zenoh_peer")


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """The robot processes tests start load the ahead-of-time kernels, as `sweepteam run`'s do
    (built once per machine; agents/core/kernels.py), and our bytecode."""
    from deploy.kernels_build import ensure_built, ensure_bytecode

    ensure_bytecode()
    ensure_built(say=lambda line: None)


@pytest.fixture(scope="session")
def zenoh_router() -> Iterator[str]:
    """The endpoint of a router session running for the whole test session."""
    last: TransportError | None = None
    for _ in range(5):  # a free port can be taken between probing and binding
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        try:
            session = open_router([endpoint])
        except TransportError as exc:
            last = exc
            continue
        try:
            yield endpoint
        finally:
            session.close()
        return
    raise RuntimeError(f"could not start a zenoh router: {last}")


@pytest.fixture
def namespace() -> str:
    return f"test_{uuid.uuid4().hex[:12]}"


@pytest.fixture
def keys(namespace: str) -> KeySpace:
    return KeySpace(namespace)


class TransportFactory:
    """Makes participants of one kind of bus and closes them all afterwards."""

    def __init__(self, kind: str, router: str | None) -> None:
        self.kind = kind
        self.router = router
        self.inproc = InProcBus()
        self.made: list[Transport] = []
        self.expect_handler_errors = False

    @property
    def is_zenoh(self) -> bool:
        return self.kind != "inproc"

    async def make(self, name: str | None = None) -> Transport:
        transport: Transport
        if self.kind == "inproc":
            transport = self.inproc.join(name)
        elif self.kind == "zenoh_client":
            assert self.router is not None
            transport = await open_zenoh(mode="client", connect=[self.router], name=name)
        else:
            assert self.router is not None
            transport = await open_zenoh(
                mode="peer", connect=[self.router], listen=["tcp/127.0.0.1:0"], name=name
            )
        self.made.append(transport)
        return transport

    async def close_all(self) -> None:
        for transport in reversed(self.made):
            await transport.close()


@pytest.fixture(params=BUS_KINDS)
async def transports(request: pytest.FixtureRequest) -> AsyncIterator[TransportFactory]:
    kind = request.param
    router = request.getfixturevalue("zenoh_router") if kind != "inproc" else None
    factory = TransportFactory(kind, router)
    try:
        yield factory
    finally:
        await factory.close_all()
    if not factory.expect_handler_errors:
        errors = [t.handler_error for t in factory.made if t.handler_error is not None]
        assert not errors, f"handler raised: {errors[0]!r}"

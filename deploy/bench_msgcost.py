"""What one received Zenoh message costs a Python process, in CPU: `python -m deploy.bench_msgcost`.

A publisher process sends Reserve-sized messages (bursts of 4, as four robots do in a tick;
`--burst 1`: each alone, as a robot of a large team hears its peers' reservations) through
a router; a subscriber process measures its own CPU time (all threads, zenoh's included) per
message received: Zenoh alone (a ring channel nobody reads: no Python per message); a bare
zenoh-python callback, on Zenoh's thread, then on it keeping its thread state as our transport
does, then zenoh-python's indirect one (a Python thread fed by a channel); the callback handing
every message to an event loop (`call_soon_threadsafe`); and our whole receiving path
(`bus.zenoh_transport` + `subscribe_messages`: copy, hand-over, strict decode, handler); the
last two on asyncio's own loop and on uvloop (what the processes run on).
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

from bus.router import free_tcp_port

KEYEXPR = "msgcost/v1/robot/*/reserve"
# (way, event loop): the processes run on uvloop where it is installed (bus/process.py)
WAYS = (
    ("zenoh", "-"),
    ("raw", "-"),
    ("kept", "-"),
    ("indirect", "-"),
    ("loop", "asyncio"),
    ("loop", "uvloop"),
    ("stack", "asyncio"),
    ("stack", "uvloop"),
)
SECONDS = 4.0
BURST = 4  # messages the publisher sends at once (`--burst N`: 1 for messages that come alone)
PAUSE_PER_MESSAGE_S = 0.0005  # the pause between bursts, per message of a burst


def _session(endpoint: str):
    import zenoh

    from bus.zenoh_transport import build_config

    return zenoh.open(build_config(mode="client", connect=[endpoint]))


def subscribe(endpoint: str, way: str, loop_name: str = "asyncio") -> None:
    """Count messages for SECONDS after a warm-up; print CPU microseconds per message."""
    import zenoh

    async def main() -> None:
        loop = asyncio.get_running_loop()
        count = [0]

        def bump() -> None:
            count[0] += 1

        if way == "stack":
            from bus.codec import DropCounter
            from bus.keys import KeySpace
            from bus.transport import subscribe_messages
            from bus.zenoh_transport import open_zenoh

            keys = KeySpace("msgcost")
            transport = await open_zenoh(mode="client", connect=[endpoint], name="msgcost")
            subscribe_messages(
                transport,
                keys.all_of_kind("reserve"),
                lambda _k, _m: bump(),
                drops=DropCounter("msgcost"),
                keys=keys,
            )
        else:
            session = _session(endpoint)

            def on_sample(sample: zenoh.Sample) -> None:
                sample.payload.to_bytes()
                str(sample.key_expr)
                if way in ("raw", "kept", "indirect"):
                    count[0] += 1
                else:
                    loop.call_soon_threadsafe(bump)

            if way == "zenoh":  # Zenoh queues them, read after the clock stops: its own cost
                queued = session.declare_subscriber(KEYEXPR, zenoh.handlers.FifoChannel(1 << 17))
            elif way == "kept":
                from bus.zenoh_transport import _direct

                session.declare_subscriber(KEYEXPR, _direct(on_sample))
            else:
                handler = zenoh.handlers.Callback(on_sample, indirect=way == "indirect")
                session.declare_subscriber(KEYEXPR, handler)
        await asyncio.sleep(1.5)
        if way == "zenoh":
            _drain(queued)
        cpu0, n0 = time.process_time(), count[0]
        await asyncio.sleep(SECONDS)
        cpu = time.process_time() - cpu0
        n = count[0] - n0 if way != "zenoh" else _drain(queued)
        us = cpu / n * 1e6 if n else float("nan")
        label = f"{way} ({loop_name})" if loop_name != "-" else way
        print(f"{label:>16}: {n} messages, {us:.0f} us CPU per message received", flush=True)

    factory = None
    if loop_name == "uvloop":
        from bus.process import event_loop_factory

        factory = event_loop_factory()
        if factory is None:
            print(f"{way} (uvloop): uvloop is not installed here", flush=True)
            return
    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(main())


def _drain(subscriber) -> int:
    """Take what a channel subscriber holds; how many there were."""
    n = 0
    while subscriber.try_recv() is not None:
        n += 1
    return n


def publish(endpoint: str, burst: int = BURST) -> None:
    from bus.codec import encode
    from bus.schemas import Reserve

    session = _session(endpoint)
    publisher = session.declare_publisher("msgcost/v1/robot/1/reserve")
    end, seq = time.monotonic() + SECONDS + 2.5, 0
    while time.monotonic() < end:
        for _ in range(burst):
            seq += 1
            publisher.put(
                encode(
                    Reserve(
                        robot=1,
                        seq=seq,
                        tick=seq,
                        cell=(3, 4),
                        next=(3, 5),
                        obstacles=((1, 2),),
                        trail=((3, 1), (3, 2), (3, 3), (3, 4)),
                    )
                )
            )
        time.sleep(PAUSE_PER_MESSAGE_S * burst)


def main(argv: list[str]) -> int:
    burst = BURST
    if argv[:1] == ["--burst"] and len(argv) == 2 and argv[1].isdigit() and int(argv[1]) >= 1:
        burst = int(argv[1])
    elif argv:
        print("usage: python -m deploy.bench_msgcost [--burst N]", file=sys.stderr)
        return 2
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    me = [sys.executable, "-m", "deploy.bench_msgcost"]
    router = subprocess.Popen(
        [sys.executable, "-m", "bus.router", "--listen", endpoint], stdout=subprocess.DEVNULL
    )
    try:
        time.sleep(1.5)
        for way, loop_name in WAYS:
            sub = subprocess.Popen([*me, "--subscribe", endpoint, way, loop_name])
            time.sleep(0.5)
            subprocess.run([*me, "--publish", endpoint, str(burst)], check=True)
            sub.wait(timeout=30)
    finally:
        router.terminate()
        router.wait(timeout=10)
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "--subscribe":
        subscribe(sys.argv[2], sys.argv[3], *sys.argv[4:5])
    elif len(sys.argv) >= 3 and sys.argv[1] == "--publish":
        publish(sys.argv[2], *(int(n) for n in sys.argv[3:4]))
    else:
        sys.exit(main(sys.argv[1:]))

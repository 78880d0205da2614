"""The scheduler's zone index gives every near-exchange Reserve the recipients `hears` gives."""

from __future__ import annotations

import random
from types import SimpleNamespace

import pytest

from bus.schemas import Message, Reserve
from sim_world.scheduler import Peer, RouterOrder, Scheduler


class Listener(Peer):
    """A robot of the near exchange in miniature: hears a Reserve by the zone of its cell."""

    subscribes = frozenset({Reserve})

    def __init__(self, name: str, log: list[tuple[str, int]], *, zoned: bool = True) -> None:
        self.name = name
        self.log = log
        self.out: list[Message] = []
        self.view = SimpleNamespace(listen=None, zone_cells=4)
        if zoned:
            self.filters = frozenset({Reserve})
            self.zone_view = self.view

    def hears(self, msg: Message) -> bool:
        listen, size = self.view.listen, self.view.zone_cells
        if not isinstance(msg, Reserve) or listen is None:
            return True
        return (msg.cell[0] // size, msg.cell[1] // size) in listen

    def deliver(self, msg: Message, now: float) -> None:
        self.log.append((self.name, msg.seq))

    def drain(self) -> list[Message]:
        out, self.out = self.out, []
        return out


class OnlyRobotTwo(Listener):
    """A filtered subscriber without a zone view: `hears` alone decides."""

    def __init__(self, name: str, log: list[tuple[str, int]]) -> None:
        super().__init__(name, log, zoned=False)
        self.filters = frozenset({Reserve})

    def hears(self, msg: Message) -> bool:
        return msg.robot == 2


@pytest.mark.parametrize("seed", range(6))
def test_zone_routing_reaches_whom_hears_says_in_the_order_added(seed: int) -> None:
    rng = random.Random(seed)
    log: list[tuple[str, int]] = []
    scheduler = Scheduler(RouterOrder())
    peers: list[Listener] = []
    for i in range(8):
        if i == 3:
            peers.append(scheduler.add(Listener("everyone", log, zoned=False)))
        elif i == 5:
            peers.append(scheduler.add(OnlyRobotTwo("two", log)))
        else:
            peers.append(scheduler.add(Listener(f"robot{i}", log)))
    robots = [p for p in peers if p.zone_view is not None]
    gone: list[Listener] = []
    for seq in range(1, 400):
        changed = rng.choice(robots)  # a robot ran: its zones changed, then it flushed
        if rng.random() < 0.1:
            changed.view.listen = None
        else:
            zones = {(rng.randrange(6), rng.randrange(6)) for _ in range(rng.randrange(1, 10))}
            changed.view.listen = frozenset(zones)
        if rng.random() < 0.05:
            changed.view.zone_cells = rng.choice((2, 4, 8))
        scheduler.flush(changed)
        if seq == 200:  # a robot killed: nothing reaches it any more
            gone.append(robots.pop(0))
            scheduler.remove(gone[0])
        sender = rng.choice(robots)
        msg = Reserve(
            robot=rng.choice((1, 2)),
            seq=seq,
            tick=seq,
            cell=(rng.randrange(24), rng.randrange(24)),
            next=None,
        )
        expected = [
            (p.name, seq) for p in peers if p is not sender and p not in gone and p.hears(msg)
        ]
        sender.out.append(msg)
        scheduler.flush(sender)
        before = len(log)
        scheduler.run(until=lambda: False)
        assert log[before:] == expected

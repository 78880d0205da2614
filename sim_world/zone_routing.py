"""Who hears a near-exchange `Reserve` in process: one lookup by zone, not a question per robot.

With `--exchange near` a robot process subscribes to the reservations of the zones it listens
to (`agents.protocol_near.NearView.listen`; None: every zone), and `RobotPeer.hears` says the
same in process. Asking every robot of every reservation is n^2 calls a tick; `ZoneRouting`
keeps, per zone, the robots listening to it, re-indexes a robot when its zones change (only
in its own `handle` or `poll`, so at its next flush), and gives the same recipients, in the
scheduler's order.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from bus.schemas import Reserve

if TYPE_CHECKING:
    from sim_world.scheduler import Peer

_ZoneKey = tuple[int, int, int]  # (zone size, zone row, zone column)


class ZoneRouting:
    """The zone index of the peers that hear a `Reserve` by zone (those with a `zone_view`)."""

    def __init__(self) -> None:
        self._views: dict[int, Any] = {}  # id(peer) -> its NearView
        self._indexed: dict[int, tuple[int, frozenset[tuple[int, int]] | None]] = {}
        self._by_zone: dict[_ZoneKey, dict[int, Peer]] = {}
        self._everywhere: dict[int, Peer] = {}  # listening to every zone
        self._sizes: dict[int, int] = {}  # zone size -> how many peers index with it
        # per recipients tuple: (it, its peers without a zone view, the ids of those with one)
        self._split: dict[int, tuple[tuple[Peer, ...], tuple[Peer, ...], frozenset[int]]] = {}

    def __bool__(self) -> bool:
        return bool(self._views)

    def add(self, peer: Peer) -> None:
        self._split.clear()  # the scheduler's recipients change with every peer added
        view = peer.zone_view
        if view is not None:
            self._views[id(peer)] = view
            self.refresh(peer)

    def remove(self, peer: Peer) -> None:
        self._split.clear()
        if self._views.pop(id(peer), None) is not None:
            self._unindex(peer)

    def refresh(self, peer: Peer) -> None:
        """After `peer` ran: index it under the zones it listens to now, if they changed."""
        view = self._views.get(id(peer))
        if view is None:
            return
        now = (view.zone_cells, view.listen)
        was = self._indexed.get(id(peer))
        if was is not None and was[0] == now[0]:
            if was[1] is now[1] or was[1] == now[1]:
                return
            if was[1] is not None and now[1] is not None:  # a step on: most of its zones stay
                self._leave(peer, now[0], was[1] - now[1])
                self._join(peer, now[0], now[1] - was[1])
                self._indexed[id(peer)] = now
                return
        self._unindex(peer)
        size, listen = self._indexed[id(peer)] = now
        if listen is None:
            self._everywhere[id(peer)] = peer
            return
        self._sizes[size] = self._sizes.get(size, 0) + 1
        self._join(peer, size, listen)

    def _join(self, peer: Peer, size: int, zones: Iterable[tuple[int, int]]) -> None:
        """`peer` hears `zones` (of `size`) from now on."""
        for zr, zc in zones:
            self._by_zone.setdefault((size, zr, zc), {})[id(peer)] = peer

    def _leave(self, peer: Peer, size: int, zones: Iterable[tuple[int, int]]) -> None:
        """`peer` no longer hears `zones` (of `size`); a zone nobody hears is dropped."""
        for zr, zc in zones:
            heard = self._by_zone[size, zr, zc]
            del heard[id(peer)]
            if not heard:
                del self._by_zone[size, zr, zc]

    def _unindex(self, peer: Peer) -> None:
        was = self._indexed.pop(id(peer), None)
        if was is None:
            return
        size, listen = was
        if listen is None:
            self._everywhere.pop(id(peer), None)
            return
        if self._sizes[size] == 1:
            del self._sizes[size]
        else:
            self._sizes[size] -= 1
        self._leave(peer, size, listen)

    def hearing(
        self, msg: Reserve, subs: tuple[Peer, ...], rank: dict[int, int]
    ) -> tuple[Peer, ...]:
        """Of `subs` (the subscribers of `Reserve` but its sender, in the scheduler's order),
        those `msg` reaches: every peer without a zone view that `hears` it, and the peers
        listening to its zone."""
        split = self._split.get(id(subs))
        if split is None or split[0] is not subs:
            zoned = self._views
            split = self._split[id(subs)] = (
                subs,
                tuple(p for p in subs if id(p) not in zoned),
                frozenset(id(p) for p in subs if id(p) in zoned),
            )
        out: list[Peer] = [p for p in split[1] if p.hears(msg)]
        row, col = msg.cell
        heard = dict(self._everywhere)
        for size in self._sizes:
            got = self._by_zone.get((size, row // size, col // size))
            if got:
                heard.update(got)
        if heard:
            members = split[2]
            out += [p for i, p in heard.items() if i in members]
            out.sort(key=lambda p: rank[id(p)])
        return tuple(out)

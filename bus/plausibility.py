"""What a receiver believes of a sender's `inc` and `seq` (docs/security.md, plausibility).

Every message names its sender's incarnation (`inc`, the sender's wall clock in ms when it
started or rejoined) and a per-sender increasing `seq`. A receiver drops duplicates and stale
messages by them; left alone, one forged message with a huge `inc` or `seq` would make it drop
everything the real sender says from then on. `Freshness` keeps those marks with two rules:

- **bounds**: an `inc` more than `Bounds.inc_skew_s` ahead of the receiver's wall clock, or a
  `seq` further ahead of the last one accepted (same sender, incarnation and tag) than
  `seq_slack + seq_rate * seconds since`, is `IMPLAUSIBLE`: dropped, counted, and the marks
  stay as they were;
- **resync**: a sender we keep refusing as stale (at least `resync_refusals` messages of one tag,
  and none of that tag accepted for `resync_s`) is heard again: its marks are reset to what it
  says now (`RESYNC`). An honest sender never looks like that (a restarted or rejoined process
  only ever moves forward), so only a mark that a forger pushed ahead can be undone this way.

Pure: the receiver passes its clock (`now`, monotonic seconds) and its wall clock in ms (None:
unknown, e.g. the simulator, and the `inc` bound is not applied).

`ResultGate` decides when a run's result is believed: the real monitor stops right after it
publishes its verdict, so a result is taken once no monitor holds a liveliness token; one that
comes while the monitor still runs (a forgery) waits, and is dropped if the monitor does not
go within `RESULT_CONFIRM_S`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")

FRESH = "fresh"
DUPLICATE = "duplicate"  # the same message again (a re-send): dropped, not counted
STALE = "stale"  # an older incarnation's: dropped, counted
OLD = "old"  # an older seq of this incarnation (a late copy, reordered): dropped, not counted
IMPLAUSIBLE = "implausible"  # beyond a bound: dropped, counted
RESYNC = "resync"  # accepted after a run of stale ones: the old marks were false
UNCONFIRMED_RESULT = "unconfirmed_result"  # a result the monitor did not follow by leaving
RESULT_CONFIRM_S = 5.0  # the monitor's token goes this soon after its result (it just exits)


@dataclass(frozen=True, slots=True, kw_only=True)
class Bounds:
    """The bounds a receiver applies; docs/security.md says why these values."""

    inc_skew_s: float = 60.0  # the team's clocks agree this well (NTP does far better)
    seq_slack: int = 1_000  # seq per tag may run this far ahead at once ...
    seq_rate: float = 10_000.0  # ... and this much more per second since the last one
    tick_slack: int = 100  # a world's tick may run this far ahead at once ...
    tick_rate: float = 1_000.0  # ... and this much more per second since the last one
    resync_s: float = 2.0  # refused as stale this long ...
    resync_refusals: int = 3  # ... this many times: the marks are reset


DEFAULT_BOUNDS = Bounds()


def inc_plausible(inc: int, wall_ms: float | None, bounds: Bounds = DEFAULT_BOUNDS) -> bool:
    """An incarnation is not from the future (beyond the clocks' skew)."""
    return wall_ms is None or inc <= wall_ms + bounds.inc_skew_s * 1000.0


def jump_plausible(jump: int, elapsed_s: float, slack: int, rate: float) -> bool:
    """A counter moved ahead by `jump` in `elapsed_s` seconds: within slack + rate * elapsed."""
    return jump <= slack + rate * max(0.0, elapsed_s)


@dataclass(slots=True)
class _Mark:
    seq: int
    at: float  # when a message of this tag was last accepted
    refused: int = 0  # stale ones since


@dataclass(slots=True)
class _Sender:
    inc: int
    marks: dict[str, _Mark] = field(default_factory=dict)


class Freshness:
    """Per sender: its incarnation and, per tag, the last seq accepted (`check`)."""

    def __init__(self, bounds: Bounds = DEFAULT_BOUNDS) -> None:
        self.bounds = bounds
        self._senders: dict[int, _Sender] = {}

    def inc_of(self, sender: int) -> int | None:
        s = self._senders.get(sender)
        return None if s is None else s.inc

    def check(
        self,
        sender: int,
        inc: int,
        seq: int,
        tag: str,
        now: float,
        wall_ms: float | None,
        *,
        extra_slack: int = 0,
    ) -> str:
        """FRESH or RESYNC (take the message), or DUPLICATE, OLD, STALE, IMPLAUSIBLE (drop it).

        `extra_slack`: how much further `seq` may have run for a reason the caller knows (a
        peer out of earshot for a number of lockstep ticks)."""
        b = self.bounds
        s = self._senders.get(sender)
        if s is None or inc > s.inc:
            if not inc_plausible(inc, wall_ms, b):
                return IMPLAUSIBLE
            marks = s.marks if s is not None else {}
            s = self._senders[sender] = _Sender(inc)
            # a new incarnation counts its seqs afresh; when a tag was last heard still holds
            s.marks = {t: _Mark(seq=-1, at=m.at) for t, m in marks.items()}
            s.marks[tag] = _Mark(seq, now)
            return FRESH
        mark = s.marks.get(tag)
        if inc == s.inc and (mark is None or seq > mark.seq):
            if mark is not None and mark.seq >= 0:
                slack = b.seq_slack + extra_slack
                if not jump_plausible(seq - mark.seq, now - mark.at, slack, b.seq_rate):
                    return IMPLAUSIBLE
            s.marks[tag] = _Mark(seq, now)
            return FRESH
        if inc == s.inc and mark is not None and seq == mark.seq:
            return DUPLICATE
        # stale: an older incarnation, or an older seq of this one
        if mark is None:
            mark = s.marks[tag] = _Mark(seq=-1, at=now)
        mark.refused += 1
        if mark.refused >= b.resync_refusals and now - mark.at >= b.resync_s:
            if not inc_plausible(inc, wall_ms, b):
                return IMPLAUSIBLE
            s = self._senders[sender] = _Sender(inc)
            s.marks[tag] = _Mark(seq, now)
            return RESYNC
        return STALE if inc < s.inc else OLD


class ResultGate(Generic[T]):
    """When a receiver believes the run's result (`RunResult`): once no monitor holds a token.

    The monitor publishes its result and exits, so its liveliness token (`alive/0/{zid}`) goes
    right after; a result heard while a monitor runs is held, and believed when the last
    monitor token goes within `confirm_s`. A held result that another one replaces, or that no
    monitor's leaving confirms, is counted in `unconfirmed` and never believed. With no monitor
    token known (none seen yet, or one is restarting) a result is believed at once.
    """

    def __init__(self, confirm_s: float = RESULT_CONFIRM_S) -> None:
        self.confirm_s = confirm_s
        self.unconfirmed = 0
        self._monitors: set[str] = set()
        self._held: tuple[float, T] | None = None

    def on_monitor(self, zid: str, alive: bool, now: float) -> T | None:
        """A monitor's token appeared or went; the result now believed, if any."""
        if alive:
            self._monitors.add(zid)
            return None
        self._monitors.discard(zid)
        if self._monitors or self._held is None:
            return None
        (heard_at, result), self._held = self._held, None
        if now - heard_at <= self.confirm_s:
            return result
        self.unconfirmed += 1
        return None

    def on_result(self, result: T, now: float) -> T | None:
        """A result was heard; it, when it is believed at once."""
        if not self._monitors:
            return result
        if self._held is not None:
            self.unconfirmed += 1
        self._held = (now, result)
        return None

"""The world's ticks as a raw subscriber sees them, each process's memory, and the rates and
growth a flood is judged by (`deploy.bench_flood`, the `flood` scenario).

`TickWatcher` is a plain Zenoh session subscribed to `world/tick` alone (nothing of ours on its
path), so that what a flood does to every other key does not delay what is measured.
"""

from __future__ import annotations

import asyncio
import statistics
import threading
import time
from typing import Any

from deploy.attacks import raw_session
from deploy.bench_bus import _vm_rss_mb

__all__ = [
    "TickWatcher",
    "longest_gap",
    "rate",
    "recovery_s",
    "rss_figures",
    "sample_rss",
    "tick_at",
]

RECOVERED = 0.9  # back to baseline: a 1 s window at 90% of the baseline rate or more
WINDOW_S = 1.0


class TickWatcher:
    """A raw Zenoh subscriber to `world/tick`: (wall time, tick) of the real world's ticks.

    Payloads over 4 KiB or that are not the world's tick are skipped before any unpacking cost
    that matters; the first world incarnation seen is the real one (the flood sends no ticks)."""

    def __init__(self, endpoint: str, root: str, settings: dict[str, Any] | None = None) -> None:
        import msgpack
        import zenoh

        self._lock = threading.Lock()
        self.ticks: list[tuple[float, int]] = []
        self._inc: int | None = None
        self._session = raw_session(endpoint, settings)

        def on_sample(sample: Any) -> None:
            if len(sample.payload) > 4096:
                return
            try:
                body = msgpack.unpackb(sample.payload.to_bytes())
            except Exception:
                return
            if not isinstance(body, dict) or body.get("t") != "tick":
                return
            with self._lock:
                if self._inc is None:
                    self._inc = body.get("inc")
                if body.get("inc") == self._inc and isinstance(body.get("tick"), int):
                    self.ticks.append((time.time(), body["tick"]))

        self._sub = self._session.declare_subscriber(
            f"{root}/world/tick", zenoh.handlers.Callback(on_sample, indirect=False)
        )

    def snapshot(self) -> list[tuple[float, int]]:
        with self._lock:
            return list(self.ticks)

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()


def tick_at(ticks: list[tuple[float, int]], t: float) -> int:
    """The highest tick seen by wall time `t` (0 before any)."""
    best = 0
    for at, tick in ticks:
        if at > t:
            break
        best = max(best, tick)
    return best


def rate(ticks: list[tuple[float, int]], t0: float, t1: float) -> float:
    return (tick_at(ticks, t1) - tick_at(ticks, t0)) / (t1 - t0) if t1 > t0 else 0.0


def longest_gap(ticks: list[tuple[float, int]], t0: float, t1: float) -> float:
    """The longest time in [t0, t1] without a new tick."""
    last, best, high = t0, 0.0, tick_at(ticks, t0)
    for at, tick in ticks:
        if at <= t0 or tick <= high:
            continue
        if at > t1:
            break
        best = max(best, at - last)
        last, high = at, tick
    return max(best, t1 - last)


def recovery_s(ticks: list[tuple[float, int]], end: float, baseline: float, until: float) -> float:
    """Seconds from `end` to the start of the first 1 s window at >= 90% of `baseline`
    (inf: not within the measurement)."""
    t = end
    while t + WINDOW_S <= until:
        if rate(ticks, t, t + WINDOW_S) >= RECOVERED * baseline:
            return round(t - end, 2)
        t += 0.1
    return float("inf")


async def sample_rss(team: Any, samples: list[tuple[float, dict[str, float]]]) -> None:
    """Every 0.2 s, each live process of `team`: (wall time, {name: VmRSS MB})."""
    while True:
        row = {}
        for p in team.processes:
            name = f"robot{p.robot}" if p.role == "robot" else p.role
            rss = _vm_rss_mb(p.pid) if p.returncode() is None else None
            if rss is not None:
                row[name] = rss
        samples.append((time.time(), row))
        await asyncio.sleep(0.2)


def rss_figures(
    samples: list[tuple[float, dict[str, float]]], t0: float, t_flood: float, t_end: float
) -> dict[str, dict[str, float]]:
    """Per process: baseline (median over [t0, t_flood)), peak over [t_flood, t_end], growth."""
    out: dict[str, dict[str, float]] = {}
    names = sorted({n for _, row in samples for n in row})
    for name in names:
        before = [row[name] for at, row in samples if t0 <= at < t_flood and name in row]
        during = [row[name] for at, row in samples if t_flood <= at <= t_end and name in row]
        if not before or not during:
            continue
        base = statistics.median(before)
        out[name] = {"baseline_mb": base, "peak_mb": max(during), "growth_mb": max(during) - base}
    return out

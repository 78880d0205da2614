"""The `flood` adversary of `sweepteam faults`: issue 13's flood, from a process of its own.

`deploy.faults.flood` (one raw Zenoh client, msgpack by hand) sends stale poses, 64 KiB junk on
every key the team hears, well-formed 16,384-cell reservations and 500 fake liveliness tokens
for `FLOOD_S`, from the fault time on (or until the verdict). With `--security mtls` it holds
robot-2's certificate, so its puts on robot 2's own keys pass the router and the rest is denied.
Meanwhile every team process's VmRSS is sampled. Judged: the team completes (coverage 1.0, no
collision, verdict `finished`); it kept ticking (no gap between ticks in the flood as long as
the world's tick timeout); no process grew by more than `RSS_BOUND_MB` over its median before
the flood; and the receivers counted what they shed. The tick rate after the flood is reported
when the run outlasts it (`python -m deploy.bench_flood` measures it with the issue's 25 s).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from typing import Any

from bus.shedding import SHED_REASONS
from deploy.faults.flood import FloodSpec, read_flood_report, start_flood_process
from deploy.faults.judges import team_completes
from deploy.faults.model import Checks, Fault, FaultRun, Row
from deploy.faults.tick_watch import (
    TickWatcher,
    longest_gap,
    rate,
    recovery_s,
    rss_figures,
    sample_rss,
)

__all__ = ["FLOOD_S", "MAX_TICK_GAP_S", "RSS_BOUND_MB", "attack_flood", "judge_flood"]

FLOOD_S = 4.0  # the scenario's flood; the 25 s is the bench's
RSS_BOUND_MB = 50.0  # issue 13: every process within 50 MB of its baseline
MAX_TICK_GAP_S = 2.0  # the world's tick timeout: a longer gap is a frozen team
RECOVERY_S = 5.0  # issue 13: the tick rate back within 5 s of the flood's end
PACE = "delay=0.06-0.06,families=reserve"  # each reservation 60 ms late: a run outlasts it


async def attack_flood(run: FaultRun) -> None:
    """Sample RSS and watch the world's ticks (a raw subscriber of `world/tick` alone, so that
    the flood's fan-out to our observer does not delay what is measured) from the start; at the
    fault time start the flood process; stop it at the verdict; record in `run.facts["flood"]`."""
    samples: list[tuple[float, dict[str, float]]] = []
    sampler = asyncio.create_task(sample_rss(run.team, samples))
    record: dict[str, Any] = {}
    run.facts["flood"] = record
    observer_cert = run.team.client_settings("observer") if run.security == "mtls" else None
    watcher = await asyncio.to_thread(
        TickWatcher, run.team.listen, run.team.keys.root, observer_cert
    )
    try:
        await run.sleep_until(run.fault_time())
        if run.stop.is_set():
            return
        cert = run.scenario.attacker if run.security == "mtls" else None
        settings = run.team.client_settings(cert) if cert else None
        spec = FloodSpec(duration_s=FLOOD_S, robots=tuple(run.robots))
        log_path = run.out_dir / "logs" / "flood.log"
        proc = start_flood_process(
            run.team.listen, run.team.keys.root, spec, log_path=log_path, settings=settings
        )
        launched_wall, launched = time.time(), run.observer.now()
        run.note("flood_launched", "flood", cert=cert or "none", pid=proc.pid)
        waiting = asyncio.ensure_future(asyncio.to_thread(proc.wait))
        stopping = asyncio.ensure_future(run.stop.wait())
        await asyncio.wait({waiting, stopping}, return_when=asyncio.FIRST_COMPLETED)
        if not waiting.done():  # the verdict came first: it still writes its report
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGTERM)
            await waiting
        stopping.cancel()
        # RSS for a second more; ticks until the verdict or RECOVERY_S + 1 s after the flood
        await asyncio.sleep(1.0)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(run.stop.wait(), RECOVERY_S)
        try:
            report = read_flood_report(log_path)
        except (OSError, ValueError) as err:
            report = {"error": str(err)}
        # the flood's own clock says when its first put went out (after its session opened)
        start = report.get("started_wall") or time.time()
        end = report.get("ended_wall") or start
        ticks = watcher.snapshot()
        tick = max((k for t, k in ticks if t <= start), default=0)
        at = launched + (start - launched_wall)
        run.faults.append(Fault(round(at, 4), "attack_start", "flood", {"tick": tick}))
        run.note("attack_end", "flood", exit=proc.returncode)
        ticking = ticks[0][0] if ticks else start
        record.update(
            cert=cert or "none",
            start_s=round(at, 3),
            exit=proc.returncode,
            report=report,
            rss=rss_figures(samples, ticking, start, end + 1.0),
            ticks=_tick_figures(ticks, start, end, over=run.stop.is_set()),
        )
    finally:
        sampler.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sampler
        await asyncio.to_thread(watcher.close)


def _tick_figures(
    ticks: list[tuple[float, int]], start: float, end: float, *, over: bool
) -> dict[str, Any]:
    """From the world's ticks (wall time, tick): the longest gap in the flood, the rate
    before, in and after it, and how soon after its end a 1 s window ran at 90% of the rate
    before (`over`: the run ended in the measurement, so its last tick ends it)."""
    finished = ticks[-1][0] if ticks and over else max(end, time.time())
    until = min(end, finished)
    gap = longest_gap(ticks, start, until) if until > start else 0.0

    def per_s(t0: float, t1: float) -> float | None:
        return round(rate(ticks, t0, t1), 1) if t1 - t0 >= 0.5 else None

    before = per_s(ticks[0][0], start) if ticks else None
    back = recovery_s(ticks, end, before, min(finished, end + RECOVERY_S + 1.0)) if before else None
    return {
        "longest_gap_s": round(gap, 3),
        "before": before,
        "during": per_s(start, until),
        "after": per_s(end, finished),
        "back_s": None if back in (None, float("inf")) else back,
        "measured_after_s": round(max(0.0, finished - end), 2),
    }


def judge_flood(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    flood = run.facts.get("flood") or {}
    report = flood.get("report") or {}
    sent = sum((report.get("sent") or {}).values())
    pre = [("the flood began before the verdict", bool(flood.get("start_s")) and sent > 0)]
    if not pre[0][1]:
        return pre, []
    ticks = flood["ticks"]
    rss = flood.get("rss") or {}
    worst = max(rss.items(), key=lambda kv: kv[1]["growth_mb"], default=("none", {"growth_mb": 0}))
    shed = dict((run.facts.get("result") or {}).get("shed") or {})
    dropped = dict((run.facts.get("result") or {}).get("dropped") or {})
    # shed on the receive path, or refused by the decoder and the cores (stale, malformed)
    counted = sum(shed.get(k, 0) for k in SHED_REASONS) + sum(
        dropped.get(k, 0) for k in ("malformed", "stale")
    )
    row.injector = (
        f"sent {sent} ({report.get('bytes_sent', 0) / 2**20:.0f} MiB) in "
        f"{report.get('duration_s', 0):.1f} s; ticks/s {ticks['before']} before, "
        f"{ticks['during']} in, {ticks['after']} after (back in {ticks['back_s']} s); "
        f"worst RSS +{worst[1]['growth_mb']:.1f} MB ({worst[0]})"
    )
    row.detail["flood"] = {**flood, "monitor_shed": shed}
    checks = [
        *team_completes(row, run),
        (
            f"the team kept ticking (longest gap {ticks['longest_gap_s']} s < {MAX_TICK_GAP_S} s)",
            ticks["longest_gap_s"] < MAX_TICK_GAP_S,
        ),
        (
            f"every process within {RSS_BOUND_MB:.0f} MB of its baseline "
            f"(worst {worst[0]}: +{worst[1]['growth_mb']:.1f} MB)",
            bool(rss) and worst[1]["growth_mb"] <= RSS_BOUND_MB,
        ),
        (f"the monitor counted what it shed ({counted})", counted > 0),
        (
            f"the tick rate was back within {RECOVERY_S:.0f} s of the flood's end "
            f"({ticks['back_s']} s; the run went on {ticks['measured_after_s']} s after it)",
            ticks["back_s"] is not None and ticks["back_s"] <= RECOVERY_S,
        ),
    ]
    return pre, checks

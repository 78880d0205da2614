"""The scenario registry: what each scenario injects and the criterion its run must meet."""

from __future__ import annotations

from deploy.faults.adversaries import (
    attack_fake_coverage,
    attack_forge_result,
    attack_forge_tick,
    attack_move_other_robot,
    attack_phantom_robot,
    attack_spoof_robot,
    attack_stale_inc_poison,
)
from deploy.faults.adversary_judges import judge_adversary
from deploy.faults.flood_attack import (
    FLOOD_S,
    MAX_TICK_GAP_S,
    RSS_BOUND_MB,
    attack_flood,
    judge_flood,
)
from deploy.faults.flood_attack import PACE as FLOOD_PACE
from deploy.faults.injectors import (
    chaos_for_all,
    inject_crash_before_join,
    inject_crash_monitor,
    inject_crash_world,
    inject_duplicate_id,
    inject_garbage,
    inject_kill_all,
    inject_kill_all_but_one,
    inject_kill_one,
    inject_late_join,
    inject_partition,
    inject_partition_host,
    inject_pause_long,
    inject_pause_short,
    inject_restart_monitor,
    inject_restart_robot,
    inject_restart_router,
    inject_restart_world,
    no_fault,
    supervised,
    through_proxy,
)
from deploy.faults.judges import (
    judge_baseline,
    judge_crash_before_join,
    judge_crash_monitor_unsupervised,
    judge_crash_role,
    judge_crash_world_unsupervised,
    judge_duplicate,
    judge_garbage,
    judge_kill,
    judge_kill_all,
    judge_late_join,
    judge_partition,
    judge_partition_host,
    judge_pause_long,
    judge_pause_short,
    judge_restart_robot,
    judge_restart_role,
)
from deploy.faults.model import FaultScenario, FaultsError
from deploy.faults.timing import (
    GARBAGE_PERIOD_S,
    GARBAGE_WINDOW,
    HANG_BOUND_S,
    JOIN_END_BOUND_S,
    LAB_HOSTS,
    LOST_BOUND_S,
    PARTITION_HOST_S,
    PARTITION_S,
    PAUSE_LONG_S,
    PAUSE_SHORT_S,
    RESTART_DOWN_S,
)

__all__ = ["SCENARIOS", "format_scenarios", "select_scenarios"]

LATENCY_SPEC = "delay=0.02"  # a fixed 20 ms on every publication: ordered, as TCP latency is
DROP_SPEC = "drop=0.1,families=pose"
DUP_REORDER_SPEC = "dup=0.1,reorder=0.1,hold=0.02,families=pose+reserve"

_COMPLETES = (
    "exit 0 with verdict 'finished' (the team ends the run itself, no monitor timeout), coverage "
    "1.0 (over the cells the survivors can reach), no world refusal, and the checker finds no "
    "collision, swap, ungranted move or goal held twice"
)
_EARLY = (0.0, 0.2)  # faults that start a process (~3 s to start): early, so it can take part
# a host cut early enough that the team still has work when it heals (the others go on)
_PARTITION_WINDOW = (0.05, 0.25)
_ADVERSARY = (
    "with mtls (the attacker holds robot-2's certificate): "
    f"{_COMPLETES}, and the router denied every message of the attacker's or our processes "
    "counted it as not believed; without security: a verdict before the timeout, result.json "
    "as the world's moves bear it out (the checker's authority and coverage invariants) and "
    "naming the roster's robots only"
)
_FORGED = "; and `sweepteam check` fails the attacker's claim against the world's log"
# name, what the raw attacker does (deploy/faults/adversaries.py), its injector, the team's mode
ADVERSARIES = (
    (
        "spoof-robot",
        "robot 1's reservation for every tick the moment the tick is out (before robot 1's own), "
        "saying it stays and is done, and its pose, claim and status, with its own inc and the "
        "next seq",
        attack_spoof_robot,
        None,
    ),
    (
        "stale-inc-poison",
        "twice, 1 s apart: every robot's pose, claim, reserve and status (robot 2's too) from a "
        "future incarnation, 2^62 and 30 s ahead",
        attack_stale_inc_poison,
        None,
    ),
    (
        "forge-result",
        "the monitor's verdict (finished, coverage 1.0), five times over 1 s",
        attack_forge_result,
        None,
    ),
    (
        "forge-tick",
        "after each world tick: ticks of incarnation 2^62 and 10^6 ahead, of the world's own "
        "incarnation 10^6 ahead and the very next one telling every robot it moved to (1, 1), "
        "and a new world 10 s ahead",
        attack_forge_tick,
        None,
    ),
    (
        "phantom-robot",
        "robot 99 (on no roster) asks to be placed, on its own key and on robot 2's, and "
        "publishes poses; robot 1 is asked about by a session that did not place it",
        attack_phantom_robot,
        None,
    ),
    (
        "move-other-robot",
        "free mode: moves for robot 1 with its own inc, without an attachment, with robot 1's "
        "zid copied from its token, and on robot 2's key",
        attack_move_other_robot,
        "free",
    ),
    (
        "fake-coverage",
        "issue 13's fake success: poses and reservations with a trail of every cell and mode "
        "done, and done statuses with a path of 2^40, from incarnation 2^62 and with the "
        "robots' own inc",
        attack_fake_coverage,
        None,
    ),
)
_CLAIMS_SUCCESS = ("forge-result", "fake-coverage")  # the checker must fail what they claim

SCENARIOS: dict[str, FaultScenario] = {
    s.name: s
    for s in (
        FaultScenario("baseline", "no fault", _COMPLETES, no_fault, judge_baseline),
        FaultScenario(
            "kill-one",
            "SIGKILL one robot (chosen by the seed)",
            f"{_COMPLETES}; the killed robot reported dead",
            inject_kill_one,
            judge_kill,
        ),
        FaultScenario(
            "kill-all-but-one",
            "SIGKILL every robot but one, one after the other",
            f"{_COMPLETES}; the killed robots reported dead",
            inject_kill_all_but_one,
            judge_kill,
        ),
        FaultScenario(
            "kill-all",
            "SIGKILL every robot at once",
            f"verdict 'no live robot', exit 1, within {HANG_BOUND_S:.0f} s of the kill "
            "(no hang); no world refusal; the checker's invariants hold",
            inject_kill_all,
            judge_kill_all,
        ),
        FaultScenario(
            "pause-short",
            f"SIGSTOP one robot for {PAUSE_SHORT_S:g} s, then SIGCONT",
            f"{_COMPLETES}; nothing reassigned (its token stays, the world never "
            "leaves it out of a tick)",
            inject_pause_short,
            judge_pause_short,
        ),
        FaultScenario(
            "pause-long",
            f"SIGSTOP one robot for {PAUSE_LONG_S:g} s (past the "
            "presumed-dead bound of 2 missed ticks x 2 s), then SIGCONT: a zombie",
            f"{_COMPLETES}; the zombie comes back with a new incarnation and is alive at the end",
            inject_pause_long,
            judge_pause_long,
        ),
        FaultScenario(
            "restart-robot",
            f"SIGKILL one robot, start it again {RESTART_DOWN_S:g} s "
            "later (same id, no start cell)",
            f"{_COMPLETES}; the restarted robot is alive at the end",
            inject_restart_robot,
            judge_restart_robot,
            window=_EARLY,
        ),
        FaultScenario(
            "late-join",
            "start the team one robot short; start the last one mid-run "
            "(at the corner it would have started from, or the nearest free cell)",
            f"{_COMPLETES}; the late joiner is alive at the end",
            inject_late_join,
            judge_late_join,
            one_fewer_robot=True,
            window=_EARLY,
        ),
        FaultScenario(
            "duplicate-id",
            "start a second process with a running robot's id (and argv)",
            f"{_COMPLETES}; the duplicate exits with code 2 and a one-line error naming "
            "the id; the original stays alive",
            inject_duplicate_id,
            judge_duplicate,
            window=_EARLY,
        ),
        FaultScenario(
            "restart-world",
            "SIGKILL the world and start it again at once",
            f"{_COMPLETES}; robots move again after the restart",
            inject_restart_world,
            judge_restart_role,
        ),
        FaultScenario(
            "restart-monitor",
            "SIGKILL the monitor and start it again at once",
            f"{_COMPLETES} (from the new monitor's files); robots keep moving while it "
            "is down; its token comes back",
            inject_restart_monitor,
            judge_restart_role,
        ),
        FaultScenario(
            "restart-router",
            "SIGKILL the router and start it again at once (same port)",
            f"{_COMPLETES}; robots move again after the restart",
            inject_restart_router,
            judge_restart_role,
        ),
        FaultScenario(
            "crash-before-join",
            "SIGKILL half the robots (chosen by the seed) the moment they are started, before "
            "they can join",
            f"{_COMPLETES}, the cells counted from the starts of the robots that came; "
            "result.json lists the killed robots as absent; the verdict within "
            f"{JOIN_END_BOUND_S:.0f} s of the later of the last move and the join timeout (no "
            "wait for --timeout)",
            inject_crash_before_join,
            judge_crash_before_join,
            at_start=True,
            window=(0.0, 0.0),
        ),
        FaultScenario(
            "crash-world",
            "SIGKILL the world; the launcher's supervisor starts it again (--restart on-failure)",
            f"{_COMPLETES}; restarted once, by the supervisor; robots move again after it",
            inject_crash_world,
            judge_crash_role,
            prepare=supervised,
        ),
        FaultScenario(
            "crash-monitor",
            "SIGKILL the monitor; the launcher's supervisor starts it again (--restart on-failure)",
            f"{_COMPLETES} (from the new monitor's files); restarted once, by the supervisor; "
            "robots keep moving while it is down; its token comes back",
            inject_crash_monitor,
            judge_crash_role,
            prepare=supervised,
        ),
        FaultScenario(
            "crash-world-unsupervised",
            "SIGKILL the world, nothing restarts it (--restart never)",
            "the team holds, safe: exit 1 with the monitor's verdict 'timeout' at --timeout, "
            "coverage below 1.0 as the world's log showed it, no world refusal, no collision, "
            "swap, ungranted move or goal held twice, every robot alive and waiting",
            inject_crash_world,
            judge_crash_world_unsupervised,
        ),
        FaultScenario(
            "crash-monitor-unsupervised",
            "SIGKILL the monitor, nothing restarts it (--restart never)",
            "the launcher ends the run within "
            f"{LOST_BOUND_S:.0f} s with its own result.json, verdict 'monitor-lost', a failing "
            "exit code, and no more coverage than the world's moves entered; no world refusal",
            inject_crash_monitor,
            judge_crash_monitor_unsupervised,
        ),
        FaultScenario(
            "partition-robot",
            "one robot reaches the router through a TCP fault proxy: "
            f"blackhole {PARTITION_S:g} s, then heal",
            f"{_COMPLETES}; the cut-off robot is back after the heal and alive at the end",
            inject_partition,
            judge_partition,
            prepare=through_proxy,
        ),
        FaultScenario(
            "partition-host",
            f"the team over {LAB_HOSTS} emulated hosts (sweepteam lab, a router each): a host "
            f"running robots only loses its link for {PARTITION_HOST_S:g} s (ip link down), then "
            "it heals (needs root)",
            f"{_COMPLETES}; the others move on while it is cut off, its robots are left out "
            "within twice the presumed-dead bound, rejoin with a new incarnation after the "
            "heal and are alive at the end",
            inject_partition_host,
            judge_partition_host,
            lab_hosts=LAB_HOSTS,
            window=_PARTITION_WINDOW,
        ),
        FaultScenario(
            "latency",
            f"every robot's publications delayed ({LATENCY_SPEC}, bus.chaos)",
            _COMPLETES,
            no_fault,
            judge_baseline,
            prepare=chaos_for_all(LATENCY_SPEC),
        ),
        FaultScenario(
            "drop-10",
            f"10 % of every robot's poses dropped ({DROP_SPEC})",
            _COMPLETES,
            no_fault,
            judge_baseline,
            prepare=chaos_for_all(DROP_SPEC),
        ),
        FaultScenario(
            "dup-reorder",
            f"poses and reservations duplicated and reordered ({DUP_REORDER_SPEC})",
            _COMPLETES,
            no_fault,
            judge_baseline,
            prepare=chaos_for_all(DUP_REORDER_SPEC),
        ),
        FaultScenario(
            "garbage-fuzz",
            "random, truncated, oversized, unknown-tag, bad-version, "
            "missing-field, wrong-type and wrong-sender payloads on the team's keys "
            f"every {GARBAGE_PERIOD_S * 1000:.0f} ms (and garbage queries to the world), "
            "from the experiment's own Zenoh session",
            f"{_COMPLETES}; the monitor counted the garbage it dropped",
            inject_garbage,
            judge_garbage,
            window=GARBAGE_WINDOW,
        ),
        *(
            FaultScenario(
                name,
                f"a raw Zenoh client (with mtls: robot-2's certificate): {what}",
                _ADVERSARY + (_FORGED if name in _CLAIMS_SUCCESS else ""),
                inject,
                judge_adversary,
                attacker="robot-2",
                team_mode=mode,
            )
            for name, what, inject, mode in ADVERSARIES
        ),
        FaultScenario(
            "flood",
            f"issue 13's flood for {FLOOD_S:.0f} s from one raw Zenoh client (with mtls: "
            "robot-2's certificate): ~50,000 stale poses/s, 64 KiB junk on every key the team "
            "hears, 16,384-cell reservations, 500 fake liveliness tokens; every reservation "
            "60 ms late (seeded chaos: the same paths), so that the run outlasts the flood",
            f"{_COMPLETES}; the team kept ticking through it (no gap of {MAX_TICK_GAP_S:.0f} s), "
            f"no process grew by more than {RSS_BOUND_MB:.0f} MB, the monitor counted "
            "what it shed, and the tick rate was back to 90% of the rate before within 5 s of "
            "the flood's end",
            attack_flood,
            judge_flood,
            prepare=chaos_for_all(FLOOD_PACE),
            attacker="robot-2",
            router_trace=False,  # a trace line per flood message would load the router itself
        ),
    )
}


def format_scenarios() -> str:
    lines = []
    w = max(map(len, SCENARIOS)) + 1
    for s in SCENARIOS.values():
        lo, hi = s.window
        when = (
            "as the team starts"
            if s.at_start
            else f"at {lo:.0%}-{hi:.0%} of the baseline's makespan (wall time)"
        )
        lines.append(f"{s.name:<{w}} {s.what}")
        lines.append(f"{'':<{w}} faults {when}")
        lines.append(f"{'':<{w}} pass: {s.criterion}")
    return "\n".join(lines)


def select_scenarios(names: list[str]) -> list[FaultScenario]:
    """The scenarios `--scenario` names (`all`, names, comma-separated lists), each once."""
    wanted: list[str] = []
    for item in names:
        for name in (part.strip() for part in item.split(",")):
            if not name:
                continue
            if name == "all":
                wanted.extend(SCENARIOS)
            elif name in SCENARIOS:
                wanted.append(name)
            else:
                raise FaultsError(
                    f"unknown scenario {name!r}; expected all or one of {', '.join(SCENARIOS)}"
                )
    if not wanted:
        raise FaultsError("no scenario given")
    seen: list[str] = []
    for name in wanted:
        if name not in seen:
            seen.append(name)
    return [SCENARIOS[name] for name in seen]

"""Load shedding (docs/security.md): the receive path's bounds, on the pure `bus.shedding.Inbox`
with the clock as an argument. That a real session applies them is tests/test_bus_suite.py's."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from bus.shedding import (
    ACCEPTED,
    ALIVE,
    OVERSIZE,
    QUERY,
    QUEUE_FULL,
    RATE,
    SUPERSEDED,
    DrainPacer,
    Inbox,
    ShedLimits,
    classify,
)

ROOT = "team/v1"
POSE = f"{ROOT}/robot/2/pose"
RESERVE = f"{ROOT}/robot/2/reserve"
TICK = f"{ROOT}/world/tick"


def offer(inbox: Inbox, key: str, item: object = None, **kw: object) -> str:
    kw.setdefault("size", 10)
    kw.setdefault("zid", "z1")
    kw.setdefault("now", 0.0)
    return inbox.offer(lambda: item if item is not None else key, key=key, **kw)  # type: ignore[arg-type]


def test_keys_name_their_sender_and_tag() -> None:
    assert classify(POSE) == ("robot 2", "pose")
    assert classify("lab/robot/x/v1/robot/17/reserve") == ("robot 17", "reserve")
    assert classify(TICK) == ("world", "tick")
    assert classify(f"{ROOT}/world/sense/3") == ("world", "sense")
    assert classify(f"{ROOT}/monitor/result") == ("monitor", "result")
    assert classify(f"{ROOT}/alive/3/abc") == ("alive 3", "abc")
    assert classify("x") == ("other", "x")


def test_a_payload_over_its_tag_size_is_refused_before_it_is_copied() -> None:
    inbox, limits = Inbox(), ShedLimits()
    made = []
    big = limits.max_bytes["pose"] + 1
    verdict = inbox.offer(lambda: made.append(1), key=POSE, size=big, zid="z", now=0.0)
    assert verdict == OVERSIZE and made == [] and len(inbox) == 0
    assert offer(inbox, POSE, size=limits.max_bytes["pose"]) == ACCEPTED
    assert offer(inbox, TICK, size=64 * 1024) == ACCEPTED  # a 200-robot tick is this big
    assert offer(inbox, TICK, size=64 * 1024 + 1) == OVERSIZE
    assert offer(inbox, f"{ROOT}/world/sense", size=limits.query_max_bytes + 1, kind=QUERY) == (
        OVERSIZE
    )
    assert offer(inbox, f"{ROOT}/new/tag", size=limits.default_max_bytes + 1) == OVERSIZE
    assert inbox.as_dict() == {OVERSIZE: 4, RATE: 0, QUEUE_FULL: 0, SUPERSEDED: 0}


def test_only_the_latest_state_message_of_a_flow_waits_and_it_takes_the_newest_place() -> None:
    inbox = Inbox()
    assert offer(inbox, POSE, "pose 1") == ACCEPTED
    assert offer(inbox, RESERVE, "reserve 1") == ACCEPTED
    assert offer(inbox, POSE, "pose 2") == ACCEPTED
    assert offer(inbox, RESERVE, "reserve 2") == ACCEPTED  # reservations all wait: FIFO
    assert offer(inbox, POSE, "pose 3") == ACCEPTED
    assert inbox.take(10) == ["reserve 1", "reserve 2", "pose 3"]
    assert inbox.counts[SUPERSEDED] == 2
    assert len(inbox) == 0 and inbox.waiting_bytes == 0


def test_state_messages_of_other_sessions_and_subscriptions_are_kept_apart() -> None:
    inbox = Inbox()
    offer(inbox, POSE, "honest", zid="robot2")
    offer(inbox, POSE, "stranger", zid="")
    offer(inbox, POSE, "honest, other subscription", zid="robot2", channel=7)
    offer(inbox, f"{ROOT}/robot/3/pose", "robot 3", zid="robot2")
    offer(inbox, f"{ROOT}/robot/2/status", "status", zid="robot2")
    assert len(inbox.take(10)) == 5 and inbox.counts[SUPERSEDED] == 0


def test_liveliness_keeps_the_latest_state_of_each_token_and_is_never_rate_bounded() -> None:
    inbox = Inbox(ShedLimits(burst=1, rate_per_s=1))
    for i in range(100):
        assert offer(inbox, f"{ROOT}/alive/{i}/z", ("up", i), kind=ALIVE) == ACCEPTED
    assert offer(inbox, f"{ROOT}/alive/5/z", ("down", 5), kind=ALIVE) == ACCEPTED
    items = inbox.take(1000)
    assert len(items) == 100 and items[-1] == ("down", 5) and ("up", 5) not in items


def test_a_flow_beyond_its_rate_is_refused_and_its_bucket_refills_with_time() -> None:
    limits = ShedLimits(rate_per_s=100.0, burst=10.0)
    inbox = Inbox(limits)
    got = [offer(inbox, RESERVE, now=0.0) for _ in range(15)]
    assert got.count(ACCEPTED) == 10 and got.count(RATE) == 5
    assert offer(inbox, RESERVE, now=0.005) == RATE  # half a token back
    assert offer(inbox, RESERVE, now=0.011) == ACCEPTED
    assert offer(inbox, RESERVE, zid="z2", now=0.011) == ACCEPTED  # another session's own
    assert offer(inbox, f"{ROOT}/robot/2/claim", now=0.011) == ACCEPTED  # another tag's own
    # a big message costs a token per KiB more
    got = [offer(inbox, RESERVE, zid="z3", size=4096, now=1.0) for _ in range(3)]
    assert got == [ACCEPTED, ACCEPTED, RATE]  # 5 tokens each


def test_fresh_session_ids_buy_no_more_than_the_pair_shared_bound() -> None:
    limits = ShedLimits(rate_per_s=1.0, burst=5.0, zids_per_sender=2)
    inbox = Inbox(limits)
    got = [offer(inbox, RESERVE, zid=f"fresh{i}", now=0.0) for i in range(100)]
    # the first two sessions get buckets of their own (one message each), the rest share one
    assert got.count(ACCEPTED) == 1 + 1 + 5, got
    # a named session gone quiet (its bucket full again, nothing waiting) gives up its place
    inbox.take(100)
    assert offer(inbox, RESERVE, zid="honest", now=100.0) == ACCEPTED
    assert [offer(inbox, RESERVE, zid="honest", now=100.0) for _ in range(4)] == [ACCEPTED] * 4


def test_a_full_table_of_busy_flows_sends_new_ones_to_the_shared_overflow() -> None:
    limits = ShedLimits(rate_per_s=1.0, burst=2.0, max_flows=3)
    inbox = Inbox(limits)
    for r in (1, 2, 3):  # three busy flows (buckets drained)
        key = f"{ROOT}/robot/{r}/claim"
        assert [offer(inbox, key) for _ in range(2)] == [ACCEPTED] * 2
    got = [offer(inbox, f"{ROOT}/robot/{r}/claim") for r in range(4, 10)]
    assert got.count(ACCEPTED) == 2 and inbox.flows <= limits.max_flows + 1
    # once flows are idle again, a new sender gets one of its own
    inbox.take(100)
    assert offer(inbox, f"{ROOT}/robot/9/claim", now=100.0) == ACCEPTED
    assert offer(inbox, f"{ROOT}/robot/9/claim", now=100.0) == ACCEPTED


def test_a_flow_may_have_only_so_many_waiting() -> None:
    inbox = Inbox(ShedLimits(flow_items=4))
    got = [offer(inbox, RESERVE) for _ in range(6)]
    assert got == [ACCEPTED] * 4 + [QUEUE_FULL] * 2
    inbox.take(1)
    assert offer(inbox, RESERVE) == ACCEPTED


def test_a_full_inbox_still_takes_a_quiet_sender_in_place_of_the_oldest() -> None:
    limits = ShedLimits(queue_items=10, flow_items=100, fair_items=2)
    inbox = Inbox(limits)
    for i in range(10):
        assert offer(inbox, f"{ROOT}/robot/66/claim", ("flood", i), zid="") == ACCEPTED
    assert offer(inbox, f"{ROOT}/robot/66/claim", ("flood", 10), zid="") == QUEUE_FULL
    assert offer(inbox, RESERVE, "honest", zid="robot2") == ACCEPTED
    items = inbox.take(100)
    assert len(items) == 10 and items[-1] == "honest" and ("flood", 0) not in items
    assert inbox.counts[QUEUE_FULL] == 2


def test_waiting_bytes_are_bounded() -> None:
    inbox = Inbox(ShedLimits(queue_bytes=10_000, fair_items=0))
    got = [offer(inbox, TICK, zid=f"w{i % 2}", size=3000) for i in range(5)]
    assert got == [ACCEPTED] * 3 + [QUEUE_FULL] * 2 and inbox.waiting_bytes == 9000


def test_the_shells_own_callbacks_are_never_shed_and_keep_their_order() -> None:
    inbox = Inbox(ShedLimits(queue_items=2, fair_items=0))
    offer(inbox, RESERVE, "a")
    offer(inbox, RESERVE, "b")
    inbox.put_control("finish")
    assert offer(inbox, RESERVE, "c") == QUEUE_FULL
    assert inbox.take(10) == ["a", "b", "finish"]


def test_drains_wake_on_arrival_until_they_are_too_many_then_run_on_a_period() -> None:
    pacer = DrainPacer(busy_wakes_per_s=1000.0, period_s=0.0005)
    # a team's pace: a few hundred wake-ups a second, each on an arrival
    assert all(pacer.after_drain(i * 0.004, taken=5, left=0) is None for i in range(100))
    assert pacer.after_drain(0.5, taken=256, left=3) == 0.0  # a batch left: at once, unpaced
    # a flood: every arrival a wake-up, more than 1000 a second
    got = [pacer.after_drain(1.0 + i * 0.0002, taken=1, left=0) for i in range(101)]
    assert got[:100] == [None] * 100 and got[100] == 0.0005 and pacer.paced
    # paced while each drain finds something: what came in meanwhile
    assert pacer.after_drain(1.05, taken=40, left=0) == 0.0005
    assert pacer.after_drain(1.06, taken=0, left=0) is None and not pacer.paced  # caught up


OFFERS = st.lists(
    st.tuples(
        st.sampled_from(["pose", "reserve", "claim", "status", "tick", "alive"]),
        st.integers(0, 40),  # sender id
        st.sampled_from(["", "z1", "z2", "z3", "z4"]),
        st.integers(0, 70_000),  # size
        st.floats(0, 0.05),  # time step
        st.integers(0, 3),  # take this many after
    ),
    max_size=300,
)


@settings(max_examples=150, deadline=None)
@given(OFFERS)
def test_whatever_arrives_the_inbox_and_its_tables_stay_bounded(offers: list) -> None:
    limits = ShedLimits(queue_items=50, queue_bytes=200_000, max_flows=20, flow_items=8)
    inbox = Inbox(limits)
    now, taken, accepted = 0.0, 0, 0
    for tag, sender, zid, size, step, take in offers:
        now += step
        key = f"{ROOT}/alive/{sender}/z" if tag == "alive" else f"{ROOT}/robot/{sender}/{tag}"
        kind = ALIVE if tag == "alive" else "sample"
        if offer(inbox, key, zid=zid, size=size, now=now, kind=kind) == ACCEPTED:
            accepted += 1
        taken += len(inbox.take(take))
        assert len(inbox) <= limits.queue_items
        assert inbox.waiting_bytes <= limits.queue_bytes
        assert inbox.flows <= limits.max_flows + 1
        assert sum(len(v) for v in inbox._zids.values()) <= inbox.flows
    rest = len(inbox.take(10_000))
    shed = inbox.counts[SUPERSEDED] + inbox.counts[QUEUE_FULL]
    # every accepted item was handed out once, or superseded / pushed out by a later one
    assert taken + rest + shed >= accepted
    assert inbox.waiting_bytes == 0

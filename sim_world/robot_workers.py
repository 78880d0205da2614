"""`sweepteam sim --workers N`: the team's robots in N worker processes, the same run on more
cores.

`RouterOrder` hands deliveries out first in, first out, so what a delivery sends queues behind
every delivery already in the queue: the queue's contents (a generation) depend only on the
generations before, and a robot core changes only in its own deliveries. `BatchScheduler` runs
a generation's robot deliveries in the workers at once (each worker its robots', in queue
order) and the world's and the monitor's here meanwhile, then walks the generation in order as
`Scheduler.run` would: it routes what each delivery sent with every robot's zones as they were
at that point of the serial run (the zone index is refreshed in the same order), so the queue,
the events and the result are those of the serial run (tests/test_robot_workers.py). While it
waits for a worker's outcome it makes its own robots' next ones, in their order. The first
`Tick` of each tick is a barrier: the run's end is judged there (`closes`) once every delivery
before it is done, as `sweepteam sim` does in its robots' `deliver`.
"""

from __future__ import annotations

import gc
import multiprocessing
import select
import signal
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from agents.protocol import RobotProtocol
from bus.schemas import Message, MoveReply, Reserve, Status, Tick
from sim_world.scheduler import (
    LOCKSTEP_ROBOT_TOPICS,
    Delivery,
    Peer,
    RobotPeer,
    RouterOrder,
    Scheduler,
    WorldPeer,
)

# What a worker tells of one delivery or poll: the robot's outbox, its events, its zones
# (zone size, the zones it listens to; None without the near exchange) and `finished`.
Outcome = tuple[list[Message], list[dict], tuple[int, Any] | None, bool]

_STOP_S = 5.0  # how long a worker gets to stop before it is terminated
CHUNK = 16  # outcomes a worker sends at once: the scheduler routes them while it goes on


class WorkerError(RuntimeError):
    """A robot core raised in its worker (the worker's traceback is the message)."""


class _Team:
    """Robot cores run one delivery at a time, with what each said of its zones last (an
    outcome carries them only when they changed): a worker's share, or this process's."""

    def __init__(self, robots: dict[int, RobotProtocol]) -> None:
        self.robots = robots
        self._zones: dict[int, tuple[int, Any]] = {}

    def outcome(self, core: RobotProtocol) -> Outcome:
        near = core.near
        zones = None
        if near is not None:
            now = (near.zone_cells, near.listen)
            was = self._zones.get(core.robot)
            if was is None or was[0] != now[0] or (was[1] is not now[1] and was[1] != now[1]):
                zones = self._zones[core.robot] = now
        return core.drain_outbox(), core.drain_events(), zones, core.finished

    def batch(
        self,
        items: list[tuple[int, Message]],
        now: float,
        chunk: Callable[[list[Outcome]], None] | None = None,
    ) -> list[Outcome]:
        """Each (robot, message) delivered in order; with `chunk`, every `CHUNK` outcomes go
        to it as they are made (the rest are returned)."""
        done: list[Outcome] = []
        robots = self.robots
        for robot, msg in items:
            core = robots[robot]
            core.handle(msg, now)
            done.append(self.outcome(core))
            if chunk is not None and len(done) == CHUNK:
                chunk(done)
                done = []
        return done

    def poll(self, robot: int, now: float) -> Outcome:
        self.robots[robot].poll(now)
        return self.outcome(self.robots[robot])

    def finish(self, replies: list[MoveReply], now: float) -> dict[int, Last]:
        """The last outcomes heard, in order; then what every robot is."""
        told: dict[int, list[dict]] = {}
        for msg in replies:
            core = self.robots[msg.robot]
            core.handle(msg, now)
            told[msg.robot] = core.drain_events()
        return {
            r: (told.get(r, []), c.drain_outbox(), c.status(), c.finished, c.planner.turn_total)
            for r, c in self.robots.items()
        }


def _replies_to(items: int) -> int:
    """How many replies `_Team.batch` of `items` deliveries sends: its full chunks, then the
    rest (empty after a last full chunk)."""
    return items // CHUNK + 1


# A robot at the end of a run: its events of its last outcome, outbox, Status, `finished` and
# the planner's turns (what `simulate` reads of a core once the run is over).
Last = tuple[list[dict], list[Message], Status, bool, float]


def _serve(conn: Connection, team: _Team, theirs: list[Connection]) -> None:
    """A worker's loop: ("batch", now, [(robot, msg)]) answered in chunks, ("poll", now,
    robot), ("finish", now, [last outcome]) or ("stop", ..) in; ("ok", value) or ("error",
    traceback) out."""

    def chunk(done: list[Outcome]) -> None:
        conn.send(("ok", done))  # an OSError (the scheduler is gone) ends the worker below

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the scheduler's to take
    for other in theirs:  # the scheduler's ends came along with the fork: if it dies, we see EOF
        other.close()

    while True:
        try:
            op, now, arg = conn.recv()
        except (EOFError, OSError):  # the scheduler is gone
            return
        reply: tuple[str, Any]
        try:
            if op == "batch":
                reply = ("ok", team.batch(arg, now, chunk))
            elif op == "poll":
                reply = ("ok", team.poll(arg, now))
            elif op == "finish":
                reply = ("ok", team.finish(arg, now))
            else:
                conn.send(("ok", None))
                return
        except OSError:
            return
        except Exception:
            reply = ("error", traceback.format_exc())
        try:
            conn.send(reply)
        except OSError:  # the scheduler is gone
            return


LOCAL = -1  # the robots this process runs itself


class RobotWorkers:
    """This process and `count - 1` forked workers, each with an equal share of the robots
    (dealt by id). `start` forks the workers, each with its robots as they are then."""

    def __init__(self, robots: dict[int, RobotProtocol], count: int) -> None:
        if count < 2:
            raise ValueError(f"robot workers need at least 2 processes, got {count}")
        ids = sorted(robots)
        deal = [LOCAL, *range(count - 1)]
        self.worker_of = {r: deal[k % len(deal)] for k, r in enumerate(ids)}
        self.local = _Team({r: robots[r] for r in ids if self.worker_of[r] == LOCAL})
        self._count = count
        self._robots: dict[int, RobotProtocol] | None = robots
        self._conns: list[Connection] = []
        self._polls: list[select.poll] = []
        self._procs: list[Any] = []

    def start(self) -> None:
        robots, self._robots = self._robots, None
        assert robots is not None, "started twice"
        ctx = multiprocessing.get_context("fork")
        gc.freeze()  # what is here now stays out of the workers' collections (copy on write)
        try:
            for w in range(self._count - 1):
                team = _Team({r: c for r, c in robots.items() if self.worker_of[r] == w})
                here, there = ctx.Pipe()
                proc = ctx.Process(
                    target=_serve,
                    args=(there, team, [*self._conns, here]),
                    name=f"sweepteam-robots-{w}",
                    daemon=True,
                )
                proc.start()
                there.close()
                self._conns.append(here)
                self._procs.append(proc)
                self._polls.append(select.poll())
                self._polls[-1].register(here.fileno(), select.POLLIN)
        finally:
            gc.unfreeze()

    def send(self, worker: int, op: str, now: float, arg: Any) -> None:
        self._conns[worker].send((op, now, arg))

    def recv(self, worker: int) -> Any:
        try:
            status, value = self._conns[worker].recv()
        except EOFError:
            raise WorkerError(f"robot worker {worker} died") from None
        if status != "ok":
            raise WorkerError(f"robot worker {worker} failed:\n{value}")
        return value

    def ready(self, worker: int) -> bool:
        """Whether `worker` has sent something not yet received (a poll made once per pipe:
        `Connection.poll` builds a selector at every call)."""
        return bool(self._polls[worker].poll(0))

    def deliver(self, robot: int, msg: Message, now: float) -> Outcome:
        worker = self.worker_of[robot]
        if worker == LOCAL:
            return self.local.batch([(robot, msg)], now)[0]
        self.send(worker, "batch", now, [(robot, msg)])
        return self.recv(worker)[0]

    def poll(self, robot: int, now: float) -> Outcome:
        worker = self.worker_of[robot]
        if worker == LOCAL:
            return self.local.poll(robot, now)
        self.send(worker, "poll", now, robot)
        return self.recv(worker)  # type: ignore[no-any-return]

    def finish(self, replies: list[MoveReply], now: float) -> dict[int, Last]:
        """Every robot hears its last outcome (`replies`, in order) where it runs; what each
        robot is then."""
        for w in range(len(self._conns)):
            self.send(w, "finish", now, [m for m in replies if self.worker_of.get(m.robot) == w])
        last = self.local.finish([m for m in replies if m.robot in self.local.robots], now)
        for w in range(len(self._conns)):
            last.update(self.recv(w))
        return last

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("stop", 0.0, None))
            except OSError:
                pass
        for proc in self._procs:
            proc.join(_STOP_S)
            if proc.is_alive():
                proc.terminate()
                proc.join(_STOP_S)
        for conn in self._conns:
            conn.close()


class _Zones:
    """What `sim_world.zone_routing` reads of a robot's NearView."""

    __slots__ = ("zone_cells", "listen")

    def __init__(self, zone_cells: int, listen: Any) -> None:
        self.zone_cells, self.listen = zone_cells, listen


class WorkerRobot(Peer):
    """A lockstep robot whose core runs in a worker or in this process's share: its outbox,
    zones and `finished` as of its last delivery; once the run is over (`ended`), its Status
    and turns too."""

    def __init__(
        self, core: RobotProtocol, workers: RobotWorkers, *, period_s: float,
        first_poll_s: float, events: list[dict],
    ) -> None:  # fmt: skip
        self.robot = core.robot
        self.name = f"robot {core.robot}"
        self.workers = workers
        self.worker = workers.worker_of[core.robot]
        self.subscribes = LOCKSTEP_ROBOT_TOPICS
        near = core.near
        if near is not None:
            self.filters = frozenset({Reserve})
            self.zone_view = _Zones(near.zone_cells, near.listen)
        self._near = self.zone_view
        self.finished = core.finished
        self.period_s = period_s
        self._next_poll = first_poll_s
        self.events = events
        self.over = False
        self.turn_total = 0.0
        self._status: Status | None = None
        self._outbox: list[Message] = core.drain_outbox()  # before the core goes to its worker

    hears = RobotPeer.hears  # by the zone mirror (`_near`), as a robot here hears by its view

    def apply(self, outcome: Outcome) -> None:
        out, events, zones, finished = outcome
        self._outbox = out
        self.events.extend(events)
        if zones is not None:
            self.zone_view.zone_cells, self.zone_view.listen = zones
        self.finished = finished

    def ended(self, last: Last) -> list[dict]:
        """The run is over and the robot heard its last outcome: its events of it."""
        events, self._outbox, self._status, self.finished, self.turn_total = last
        self.over = True
        return events

    def status(self) -> Status:
        if self._status is None:
            raise RuntimeError(f"{self.name}: no Status before the run is over")
        return self._status

    def deliver(self, msg: Message, now: float) -> None:
        if not self.over:
            self.apply(self.workers.deliver(self.robot, msg, now))

    def poll(self, now: float) -> None:
        self._next_poll = now + self.period_s
        if not self.over:
            self.apply(self.workers.poll(self.robot, now))

    def drain(self) -> list[Message]:
        out, self._outbox = self._outbox, []
        return out

    def next_deadline(self) -> float | None:
        return None if self.over else self._next_poll


class BatchScheduler(Scheduler):
    """`Scheduler` with `RouterOrder`, a generation at a time (module docstring). `closes(tick,
    now)` is the run's end judged at a tick's first delivery to a robot (True: over, and that
    delivery goes no further); `tick_now()` the last tick it judged."""

    def __init__(
        self,
        workers: RobotWorkers,
        *,
        closes: Callable[[Tick, float], bool],
        tick_now: Callable[[], int],
    ) -> None:
        super().__init__(RouterOrder())
        self.workers = workers
        self._closes = closes
        self._tick_now = tick_now

    def run(self, *, until: Callable[[], bool], limit_s: float = float("inf")) -> bool:
        for peer in list(self.peers):
            self.flush(peer)
        queue = self.policy._queue  # type: ignore[attr-defined]
        while not until():
            if queue:
                batch = list(queue)
                queue.clear()
                rest = self._generation(batch)
                queue.extendleft(reversed(rest))  # not delivered: ahead of what they caused
                continue
            if not self.advance(limit_s):
                return False
        return True

    def _barrier(self, delivery: Delivery) -> bool:
        to, msg, _ = delivery
        return isinstance(to, WorkerRobot) and type(msg) is Tick and msg.tick > self._tick_now()

    def _generation(self, batch: list[Delivery]) -> list[Delivery]:
        """Deliver `batch` in segments that end before a barrier; the undelivered rest if the
        run ended at one."""
        i, n = 0, len(batch)
        while i < n:
            if self._barrier(batch[i]):
                to, msg, _ = batch[i]
                if self._closes(msg, self.now):  # type: ignore[arg-type]
                    self.flush(to)
                    return batch[i + 1 :]
            j = i + 1
            while j < n and not self._barrier(batch[j]):
                j += 1
            self._segment(batch[i:j])
            i = j
        return []

    def _segment(self, items: list[Delivery]) -> None:
        now, gone, send, workers = self.now, self.gone, self.policy.send, self.workers
        batches: dict[int, list[tuple[int, Message]]] = {LOCAL: []}
        slots: list[tuple[int, int] | None] = []
        for to, msg, _ in items:
            if isinstance(to, WorkerRobot) and not to.over and id(to) not in gone:
                share = batches.setdefault(to.worker, [])
                slots.append((to.worker, len(share)))
                share.append((to.robot, msg))
            else:
                slots.append(None)
        replies: dict[int, int] = {}  # the replies each worker still owes: its chunks, its rest
        for worker, theirs in batches.items():
            if worker != LOCAL:
                workers.send(worker, "batch", now, theirs)
                replies[worker] = _replies_to(len(theirs))
        # meanwhile the world's and the monitor's deliveries (what they send waits its turn)
        results: dict[int, list[Outcome]] = {w: [] for w in batches}
        early: list[tuple[Message | None, list[Message]] | None] = []
        for (to, msg, _), slot in zip(items, slots, strict=True):
            if slot is not None or id(to) in gone:
                early.append(None)
                continue
            reply = to.deliver(msg, now)
            sent = to.core.drain_outbox() if isinstance(to, WorldPeer) else to.drain()
            early.append((reply, sent))
        ours, local_team, mine = results[LOCAL], workers.local, batches[LOCAL]

        def take(worker: int) -> None:
            results[worker].extend(workers.recv(worker))
            replies[worker] -= 1

        def one_of_ours() -> None:  # our next robot's outcome, made before its turn if need be
            ours.append(local_team.batch([mine[len(ours)]], now)[0])

        for (to, _, asker), slot, done in zip(items, slots, early, strict=True):
            if slot is not None:
                worker, k = slot
                got = results[worker]
                if worker == LOCAL:
                    while len(ours) <= k:
                        one_of_ours()
                        for w, left in replies.items():  # what is there: never let them wait
                            if left and workers.ready(w):
                                take(w)
                else:  # while a worker's outcome is not there, ours are made ahead
                    while len(got) <= k:
                        if len(ours) < len(mine) and not workers.ready(worker):
                            one_of_ours()
                        else:
                            take(worker)
                to.apply(got[k])  # type: ignore[attr-defined]
                self.flush(to)
            elif done is not None:
                reply, sent = done
                if asker is not None and reply is not None and id(asker) not in gone:
                    send(now, to, reply, (asker,), None, direct=True)
                if isinstance(to, WorldPeer):
                    to.logged(sent)
                self.route(to, sent)
        for w, left in replies.items():  # the empty rest after a last full chunk
            for _ in range(left):
                take(w)

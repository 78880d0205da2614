"""The flood of issue 13 from one raw Zenoh client: `run_flood(endpoint, root, spec)`.

What it sends, for `spec.duration_s` seconds, paced in 10 ms slices (hand-packed msgpack, not
our codec, so nothing of ours checks it on the way out):

- **stale poses**, `spec.poses_per_s` of them (issue 13: ~53,000/s), on the team's robots'
  `pose` keys, each naming its robot with incarnation 1 (older than any real one);
- **junk**, `spec.junk_per_s` payloads of `spec.junk_bytes` random bytes (64 KiB) spread over
  every key the team subscribes to: the robots' four kinds, `world/tick`, `monitor/result`;
- **reserves with 16,384 cells** (`spec.reserves_per_s`): well-formed `reserve` maps whose
  `ahead` holds `MAX_CELLS` cells, on the robots' `reserve` keys, with incarnation 1;
- **fake liveliness tokens**: `spec.tokens` tokens (500) on `alive/<id>/<zid>` for ids off any
  roster (from `spec.token_first_id`), held for the whole flood and withdrawn at its end.

Every message is one a receiver must refuse (stale, malformed, not of a robot it knows), so a
team that sheds load well covers its floor exactly as without the flood: what a flood costs is
CPU and memory, which `deploy.bench_flood` measures. `run_flood` blocks (run it in a thread or
as its own process: ``python -m deploy.faults.flood --connect E --root R``, one JSON line out);
`start_flood_process` starts that process and `read_flood_report` reads its line.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from bus.process import OneLineParser
from deploy.attacks import raw_session

__all__ = [
    "MAX_CELLS",
    "FloodReport",
    "FloodSpec",
    "flood_payloads",
    "read_flood_report",
    "run_flood",
    "start_flood_process",
]

MAX_CELLS = 16_384  # the longest array a receiver decodes (bus.codec.MAX_LIST_LEN)
SLICE_S = 0.01  # the pacing step: each slice sends its share of every rate
STALE_INC = 1  # an incarnation older than any real process's (they are wall-clock ms)


@dataclass(frozen=True, slots=True, kw_only=True)
class FloodSpec:
    """What to send and how fast; the defaults are issue 13's flood."""

    duration_s: float = 25.0
    robots: tuple[int, ...] = (1, 2, 3, 4)  # whose keys the poses, reserves and junk use
    poses_per_s: float = 53_000.0
    junk_per_s: float = 200.0
    junk_bytes: int = 64 * 1024
    reserves_per_s: float = 200.0
    tokens: int = 500
    token_first_id: int = 100_000  # fake tokens' robot ids: this and the next `tokens - 1`

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be positive, not {self.duration_s!r}")
        if not self.robots or min(self.robots) < 1:
            raise ValueError(f"robots must be ids >= 1, not {self.robots!r}")
        for name in ("poses_per_s", "junk_per_s", "reserves_per_s", "junk_bytes", "tokens"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative")


@dataclass(slots=True, kw_only=True)
class FloodReport:
    """What was sent, and when (wall-clock seconds, `time.time()`)."""

    started_wall: float = 0.0
    ended_wall: float = 0.0
    sent: dict[str, int] = field(default_factory=dict)  # per kind: pose, junk, reserve, token
    bytes_sent: int = 0
    put_errors: int = 0

    @property
    def duration_s(self) -> float:
        return self.ended_wall - self.started_wall

    def rates(self) -> dict[str, float]:
        d = self.duration_s or 1.0
        return {kind: round(n / d, 1) for kind, n in self.sent.items()}

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "duration_s": round(self.duration_s, 3), "rates": self.rates()}


def _stale_pose(robot: int, seq: int) -> bytes:
    return msgpack.packb(
        {
            "t": "pose",
            "v": 1,
            "robot": robot,
            "seq": seq,
            "inc": STALE_INC,
            "tick": 1,
            "cell": [1, 1],
            "mode": "sweeping",
        }
    )


def _big_reserve(robot: int, seq: int) -> bytes:
    ahead = [[i // 128, i % 128] for i in range(MAX_CELLS)]
    return msgpack.packb(
        {
            "t": "reserve",
            "v": 1,
            "robot": robot,
            "seq": seq,
            "inc": STALE_INC,
            "tick": 1,
            "cell": [1, 1],
            "next": [1, 2],
            "ahead": ahead,
        }
    )


def flood_payloads(spec: FloodSpec, root: str, *, seed: int = 13) -> dict[str, list[tuple]]:
    """Per kind, the (key, payload) pairs the flood cycles through."""
    rng = random.Random(seed)
    robot_keys = [f"{root}/robot/{r}/{k}" for r in spec.robots for k in ("pose", "claim")]
    robot_keys += [f"{root}/robot/{r}/{k}" for r in spec.robots for k in ("reserve", "status")]
    junk_keys = [*robot_keys, f"{root}/world/tick", f"{root}/monitor/result"]
    poses = [
        (f"{root}/robot/{r}/pose", _stale_pose(r, seq))
        for seq in range(1, 257)
        for r in spec.robots
    ]
    junk = [(key, rng.randbytes(spec.junk_bytes)) for key in junk_keys for _ in range(2)]
    reserves = [(f"{root}/robot/{r}/reserve", _big_reserve(r, 10**6 + r)) for r in spec.robots]
    return {"pose": poses, "junk": junk, "reserve": reserves}


def run_flood(
    endpoint: str,
    root: str,
    spec: FloodSpec | None = None,
    *,
    settings: Mapping[str, Any] | None = None,
    stop: threading.Event | None = None,
) -> FloodReport:
    """Flood the team under key prefix `root` (``{namespace}/v1``) through the router at
    `endpoint` for `spec.duration_s` (or until `stop` is set); blocks. `settings`: extra Zenoh
    config (key -> value), e.g. `deploy.launcher.Team.client_settings("robot-2")` with mtls."""
    spec = spec or FloodSpec()
    pools = flood_payloads(spec, root)
    rates = {"pose": spec.poses_per_s, "junk": spec.junk_per_s, "reserve": spec.reserves_per_s}
    report = FloodReport(sent={kind: 0 for kind in (*rates, "token")})
    session = raw_session(endpoint, settings)
    publishers: dict[str, Any] = {}
    tokens = []
    try:
        for key, _ in (p for pool in pools.values() for p in pool):
            if key not in publishers:
                publishers[key] = session.declare_publisher(key)
        zid = str(session.zid())
        for i in range(spec.tokens):
            fake = f"{zid[:16]}{i:016x}"
            key = f"{root}/alive/{spec.token_first_id + i}/{fake}"
            tokens.append(session.liveliness().declare_token(key))
            report.sent["token"] += 1
        report.started_wall = time.time()
        t0 = time.monotonic()
        owed = dict.fromkeys(rates, 0.0)
        at = dict.fromkeys(rates, 0)
        while (now := time.monotonic()) - t0 < spec.duration_s:
            if stop is not None and stop.is_set():
                break
            for kind, rate in rates.items():
                pool = pools[kind]
                # what this slice owes, never more than two slices' worth (no catching up)
                owed[kind] = min(owed[kind] + rate * SLICE_S, 2 * rate * SLICE_S + 1)
                while owed[kind] >= 1 and pool:
                    key, payload = pool[at[kind] % len(pool)]
                    at[kind] += 1
                    owed[kind] -= 1
                    try:
                        publishers[key].put(payload)
                    except zenoh.ZError:
                        report.put_errors += 1
                        continue
                    report.sent[kind] += 1
                    report.bytes_sent += len(payload)
            left = SLICE_S - (time.monotonic() - now)
            if left > 0:
                time.sleep(left)
        report.ended_wall = time.time()
    finally:
        for token in tokens:
            token.undeclare()
        for publisher in publishers.values():
            publisher.undeclare()
        session.close()
    if not report.ended_wall:
        report.ended_wall = time.time()
    return report


# --- as a process of its own -------------------------------------------------------------------


def start_flood_process(
    endpoint: str,
    root: str,
    spec: FloodSpec | None = None,
    *,
    log_path: Path,
    settings: Mapping[str, Any] | None = None,
    python: str = sys.executable,
) -> subprocess.Popen:
    """`python -m deploy.faults.flood` for `spec`; its JSON report goes to `log_path`'s last
    line (`read_flood_report`). Stop it early by its pid (SIGTERM: it still reports)."""
    spec = spec or FloodSpec()
    argv = [python, "-m", "deploy.faults.flood", "--connect", endpoint, "--root", root]
    for f in fields(FloodSpec):
        value = getattr(spec, f.name)
        text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
        argv += [f"--{f.name.replace('_', '-')}", text]
    if settings:
        argv += ["--settings", json.dumps(dict(settings))]
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("w") as log:
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))


def read_flood_report(log_path: Path) -> dict[str, Any]:
    """The report a flood process wrote (its last JSON line), or ValueError."""
    for line in reversed(log_path.read_text().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise ValueError(f"{log_path}: no flood report in it")


def robot_ids(text: str) -> tuple[int, ...]:
    """`1,2,3` -> (1, 2, 3)."""
    return tuple(int(x) for x in text.split(","))


def _parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, FloodSpec]:
    p = OneLineParser(prog="python -m deploy.faults.flood", description=__doc__.split("\n")[0])
    p.add_argument("--connect", required=True, help="the router's endpoint")
    p.add_argument("--root", required=True, help="the team's key prefix, e.g. sweepteam/v1")
    p.add_argument("--settings", default=None, help="extra Zenoh config as a JSON object")
    defaults = FloodSpec()
    for f in fields(FloodSpec):
        value = getattr(defaults, f.name)
        kind = robot_ids if f.name == "robots" else type(value)
        p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=value)
    args = p.parse_args(argv)
    try:
        spec = FloodSpec(**{f.name: getattr(args, f.name) for f in fields(FloodSpec)})
    except ValueError as err:
        p.error(str(err))
    return args, spec


def main(argv: Sequence[str] | None = None) -> int:
    import signal

    args, spec = _parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        settings = json.loads(args.settings) if args.settings else None
        report = run_flood(args.connect, args.root, spec, settings=settings, stop=stop)
    except (ValueError, zenoh.ZError) as err:  # a bad --settings, no router there
        print(f"flood: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(report.as_dict()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

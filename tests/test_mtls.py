"""Mutual TLS and the router's access control on a real router (issue 13, items 1 and 2).

`python -m bus.router --security mtls` runs on 127.0.0.1; the tests talk to it with raw zenoh
sessions holding the team's certificates, as an attacker inside the team would, and run a whole
team with `sweepteam run --security mtls`. Each negative check has a positive control: the same
message from the one allowed to send it arrives.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from bus.keys import KeySpace
from bus.zenoh_security import MTLS, Security, client_tls, load_roster
from bus.zenoh_transport import build_config
from deploy.pki import issue_pki
from deploy.pytest_plugin import stop_process, unique_namespace

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki") / "team"
    issue_pki(out, range(1, 4))
    return out


# --- a real TLS router ---------------------------------------------------------------------


class TlsRouter:
    def __init__(self, endpoint: str, keys: KeySpace, pki: Path) -> None:
        self.endpoint, self.keys, self.pki = endpoint, keys, pki
        self.sessions: list[zenoh.Session] = []

    def session(self, name: str) -> zenoh.Session:
        """A raw zenoh client session holding certificate `name`."""
        settings = client_tls(Security(MTLS, self.pki, name))
        settings["connect/timeout_ms"] = 0
        config = build_config(mode="client", connect=[self.endpoint], settings=settings)
        s = zenoh.open(config)
        self.sessions.append(s)
        return s


@pytest.fixture(scope="module")
def tls_router(pki: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsRouter]:
    from bus.router import free_tcp_port

    log = tmp_path_factory.mktemp("router") / "router.log"
    namespace = unique_namespace()
    for _ in range(5):  # a free port can be taken between probing and binding
        endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
        argv = [
            sys.executable,
            "-m",
            "bus.router",
            "--listen",
            endpoint,
            "--security",
            "mtls",
            "--pki",
            str(pki),
            "--namespace",
            namespace,
        ]
        with log.open("ab") as out:
            popen = subprocess.Popen(
                argv,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        deadline = time.monotonic() + 15
        while popen.poll() is None and time.monotonic() < deadline:
            if f"router listening on {endpoint}" in log.read_text():
                break
            time.sleep(0.05)
        if popen.poll() is None and time.monotonic() < deadline:
            break
        stop_process(popen)
    else:
        pytest.fail(f"no TLS router came up; see {log}")
    router = TlsRouter(endpoint, KeySpace(namespace), pki)
    try:
        yield router
    finally:
        for s in router.sessions:
            s.close()
        stop_process(popen)


def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


class Inbox:
    """What a subscriber got: (key, payload) pairs, from Zenoh's threads."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def has(self, key: str, payload: bytes) -> bool:
        with self._lock:
            return (key, payload) in self.items


def _ask(session: zenoh.Session, key: str) -> list[bytes]:
    replies = session.get(key, timeout=1.5, target=zenoh.QueryTarget.ALL)
    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]


def test_a_client_without_a_team_certificate_is_refused(
    tls_router: TlsRouter, tmp_path: Path
) -> None:
    def opens(config: zenoh.Config) -> bool:
        try:
            zenoh.open(config).close()
        except zenoh.ZError:
            return False
        return True

    no_cert = build_config(
        mode="client",
        connect=[tls_router.endpoint],
        settings={
            "transport/link/tls/root_ca_certificate": str(tls_router.pki / "ca.pem"),
            "connect/timeout_ms": 0,
        },
    )
    assert not opens(no_cert)
    plain = build_config(
        mode="client",
        connect=[tls_router.endpoint.replace("tls/", "tcp/")],
        settings={"connect/timeout_ms": 0},
    )
    assert not opens(plain)
    stranger = tmp_path / "other"
    issue_pki(stranger, [1])  # a certificate of another CA, with a name the ACL knows
    settings = client_tls(Security(MTLS, stranger, "robot-1"))
    settings["transport/link/tls/root_ca_certificate"] = str(tls_router.pki / "ca.pem")
    settings["connect/timeout_ms"] = 0
    assert not opens(build_config(mode="client", connect=[tls_router.endpoint], settings=settings))
    tls_router.session("observer").close()  # while the team's own certificate connects


def test_a_robot_put_on_another_robots_key_is_dropped_at_the_router(tls_router: TlsRouter) -> None:
    keys = tls_router.keys
    robot1, robot2, world = (tls_router.session(n) for n in ("robot-1", "robot-2", "world"))
    inbox = Inbox()
    world.declare_subscriber(keys.all_robot_messages(), inbox)
    time.sleep(0.3)
    robot1.put(keys.reserve(2), b"forged by robot-1")
    robot1.put(keys.pose(1), b"robot-1's own")
    robot2.put(keys.reserve(2), b"robot-2's own")
    assert wait_for(lambda: inbox.has(keys.pose(1), b"robot-1's own"))
    assert wait_for(lambda: inbox.has(keys.reserve(2), b"robot-2's own"))
    time.sleep(0.3)
    assert not inbox.has(keys.reserve(2), b"forged by robot-1")


def test_an_observer_reads_but_its_puts_tokens_and_answers_are_denied(
    tls_router: TlsRouter,
) -> None:
    keys = tls_router.keys
    observer, world, robot3 = (tls_router.session(n) for n in ("observer", "world", "robot-3"))
    at_robot, at_observer = Inbox(), Inbox()
    robot3.declare_subscriber(keys.world_tick(), at_robot)
    robot3.declare_subscriber(keys.monitor_result(), at_robot)
    observer.declare_subscriber(f"{keys.root}/**", at_observer)
    seen: list[str] = []
    robot3.liveliness().declare_subscriber(
        keys.all_alive(), lambda s: seen.append(str(s.key_expr)), history=True
    )
    world.declare_queryable(keys.world_info(), lambda q: q.reply(keys.world_info(), b"info"))
    # an observer posing as the world: a sense queryable, and a token of robot 0
    observer.declare_queryable(keys.all_world_sense(), lambda q: q.reply(q.key_expr, b"fake"))
    observer.liveliness().declare_token(keys.alive(0, "feedbeef"))
    time.sleep(0.3)
    observer.put(keys.world_tick(), b"forged tick")
    observer.put(keys.monitor_result(), b"forged result")
    world.put(keys.world_tick(), b"real tick")
    assert wait_for(lambda: at_robot.has(keys.world_tick(), b"real tick"))
    assert wait_for(lambda: at_observer.has(keys.world_tick(), b"real tick"))  # it reads
    assert _ask(observer, keys.world_info()) == [b"info"]
    assert _ask(robot3, keys.world_sense(3)) == []  # the observer's queryable never got there
    time.sleep(0.3)
    assert not at_robot.has(keys.world_tick(), b"forged tick")
    assert not at_robot.has(keys.monitor_result(), b"forged result")
    assert keys.alive(0, "feedbeef") not in seen


def test_queries_and_tokens_follow_the_roles(tls_router: TlsRouter) -> None:
    keys = tls_router.keys
    robot1, robot2, robot3, world, monitor = (
        tls_router.session(n) for n in ("robot-1", "robot-2", "robot-3", "world", "monitor")
    )
    seen: list[str] = []
    # kept for the whole test: a declaration lives only as long as its handle
    declared = [
        world.declare_queryable(keys.all_world_sense(), lambda q: q.reply(q.key_expr, b"sensed")),
        monitor.declare_queryable(
            keys.monitor_model(), lambda q: q.reply(keys.monitor_model(), b"team model")
        ),
        robot2.declare_queryable(
            keys.robot_model(2), lambda q: q.reply(keys.robot_model(2), b"model of 2")
        ),
        robot1.declare_queryable(
            keys.robot_model(2),  # robot 1 answering for robot 2
            lambda q: q.reply(keys.robot_model(2), b"fake model of 2"),
        ),
        world.liveliness().declare_subscriber(
            keys.all_alive(), lambda s: seen.append(str(s.key_expr)), history=True
        ),
        robot1.liveliness().declare_token(keys.alive(1, "aa11")),
        robot1.liveliness().declare_token(keys.alive(2, "bb22")),  # a token for robot 2
    ]
    # declarations take a moment to reach the router on a busy machine: wait for them, then
    # check that what answers is exactly what the roles allow
    assert wait_for(lambda: _ask(robot1, keys.world_sense(1)) == [b"sensed"], 30)
    assert _ask(robot1, keys.world_sense(2)) == []  # robot 1 may not ask for robot 2
    assert wait_for(lambda: _ask(robot1, keys.monitor_model()) == [b"team model"], 30)
    assert wait_for(lambda: _ask(robot3, keys.all_robot_models()) != [], 30)
    time.sleep(0.5)  # robot 1's queryable, declared after robot 2's, has had its chance too
    # robot 1's own session answers itself; nobody else hears its answer for robot 2
    assert _ask(robot3, keys.all_robot_models()) == [b"model of 2"]
    assert _ask(monitor, keys.all_robot_models()) == [b"model of 2"]
    assert wait_for(lambda: keys.alive(1, "aa11") in seen)
    time.sleep(0.3)
    assert keys.alive(2, "bb22") not in seen
    assert len(declared) == 7


def test_the_router_refuses_mtls_without_a_roster_in_one_line(pki: Path, tmp_path: Path) -> None:
    partial = tmp_path / "partial"
    partial.mkdir()
    for name in ("ca.pem", "router.pem", "router.key"):
        (partial / name).write_bytes((pki / name).read_bytes())
    argv = [
        sys.executable,
        "-m",
        "bus.router",
        "--listen",
        "tls/127.0.0.1:9",
        "--security",
        "mtls",
        "--pki",
        str(partial),
    ]
    proc = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        stdin=subprocess.DEVNULL,
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "no roster.json" in lines[0], lines


# --- a whole team on TLS with the access control -------------------------------------------


def granted_moves(events: Path) -> dict[int, list[tuple[int, tuple, tuple]]]:
    """Per robot, the (tick, src, dst) of every granted move of an events.jsonl, by tick."""
    moves: dict[int, list[tuple[int, tuple, tuple]]] = {}
    for line in events.read_text().splitlines():
        e = json.loads(line)
        if e["event"] == "move" and e["granted"]:
            moves.setdefault(e["robot"], []).append((e["tick"], tuple(e["src"]), tuple(e["dst"])))
    return {robot: sorted(trace) for robot, trace in moves.items()}


@pytest.mark.timeout(150)
def test_sweepteam_run_with_mtls_gives_the_paths_of_the_simulation(tmp_path: Path) -> None:
    from deploy.scenario import build_scenario
    from sim_world.simulator import SimOptions, simulate, write_outputs

    scenario = build_scenario("fig6", robots=4, placement="corners", seed=0)
    sim = simulate(
        scenario.grid_map, list(scenario.starts), SimOptions(seed=0, placement=scenario.placement)
    )
    write_outputs(sim, tmp_path / "sim", free=scenario.grid_map.free, title="fig6 (sim)")
    out = tmp_path / "mtls"
    argv = [
        sys.executable,
        "-m",
        "deploy.cli",
        "run",
        "--map",
        "fig6",
        "--robots",
        "4",
        "--security",
        "mtls",
        "--timeout",
        "90",
        "--quiet",
        "--out",
        str(out),
    ]
    proc = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=140,
        stdin=subprocess.DEVNULL,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["coverage"] == 1.0 and result["collisions"] == 0, result.get("verdict")
    assert result["dropped"] == {}
    assert (out / "pki" / "robot-4.pem").is_file() and load_roster(out / "pki") == [1, 2, 3, 4]
    processes = json.loads((out / "processes.json").read_text())
    assert processes["router"].startswith("tls/127.0.0.1:")
    for p in processes["processes"]:
        assert "--security" in p["argv"] and "mtls" in p["argv"], p["role"]
    assert granted_moves(out / "events.jsonl") == granted_moves(tmp_path / "sim" / "events.jsonl")


def test_the_observer_config_example_reads_and_cannot_write(
    tls_router: TlsRouter, tmp_path: Path
) -> None:
    text = (ROOT / "deploy" / "zenoh" / "observer-mtls.json5").read_text()
    config_file = tmp_path / "observer.json5"
    config_file.write_text(text.replace('"pki/', f'"{tls_router.pki}/'))
    config = build_config(
        config_file=config_file,
        connect=[tls_router.endpoint],
        settings={"connect/timeout_ms": 0},
    )
    observer = zenoh.open(config)
    tls_router.sessions.append(observer)
    world, monitor = tls_router.session("world"), tls_router.session("monitor")
    keys = tls_router.keys
    seen, at_monitor = Inbox(), Inbox()
    observer.declare_subscriber(f"{keys.root}/**", seen)
    monitor.declare_subscriber(keys.world_log(), at_monitor)
    time.sleep(0.3)
    observer.put(keys.world_log(), b"forged log")
    world.put(keys.world_log(), b"real log")
    assert wait_for(lambda: seen.has(keys.world_log(), b"real log"))
    assert wait_for(lambda: at_monitor.has(keys.world_log(), b"real log"))
    time.sleep(0.3)
    assert not at_monitor.has(keys.world_log(), b"forged log")

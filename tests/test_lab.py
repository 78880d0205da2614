"""`sweepteam lab`: a team over emulated hosts (network namespaces, a router each, a mesh).

The runs need root and `ip netns`; without them they skip with the reason, except under
CI=true, where a missing capability fails. Real processes, real routers in real namespaces,
real links; each run checks that nothing of its network is left afterwards.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.cli import main
from deploy.errors import ConfigError
from deploy.faults import SCENARIOS, Settings, run_one
from deploy.lab import Placement, parse_partition, parse_placement, parse_slow
from deploy.lab_net import PREFIX, capability, clean_leftovers

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def lab_capable() -> None:
    reason = capability()
    if reason is not None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but {reason}")
        pytest.skip(reason)


def network_names() -> tuple[set[str], set[str]]:
    """The machine's namespaces and this namespace's links, by name."""
    netns = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    links = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
    return (
        {line.split()[0] for line in netns.splitlines() if line.strip()},
        {line.split(":")[1].strip().split("@")[0] for line in links.splitlines()},
    )


def assert_gone(prefix: str, before: tuple[set[str], set[str]]) -> None:
    """Nothing named after the run is left, and nothing else changed (other lab runs aside)."""
    after = network_names()
    for was, now in zip(before, after, strict=True):
        assert not {n for n in now if n.startswith(prefix)}
        assert {n for n in was if not n.startswith(PREFIX)} == {
            n for n in now if not n.startswith(PREFIX)
        }


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie of ours is as good as gone
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


# -- flags (no root needed) ---------------------------------------------------------------------


def test_default_placement_keeps_host1_for_world_and_monitor() -> None:
    p = Placement(3)
    assert (p.host_of("world"), p.host_of("monitor")) == (1, 1)
    assert [p.host_of("robot", r) for r in range(1, 7)] == [2, 3, 1, 2, 3, 1]
    assert p.robots_on(2, 6) == [1, 4]
    q = parse_placement("world=host2, monitor=host3,robot4=host1", 3, 6)
    assert (q.host_of("world"), q.host_of("monitor"), q.host_of("robot", 4)) == (2, 3, 1)
    assert q.host_of("robot", 1) == 2


@pytest.mark.parametrize(
    ("parse", "text", "words"),
    [
        (parse_placement, "world=host4", "no host 'host4'"),
        (parse_placement, "robot7=host1", "robot1..robot6"),
        (parse_placement, "world", "ROLE=HOST"),
        (parse_partition, "host2@20", "HOST@T:D"),
        (parse_partition, "host2@20:0", "D > 0"),
        (parse_partition, "host0@1:1", "no host 'host0'"),
        (parse_slow, "host2:fast", "HOST:MS"),
        (parse_slow, "lab2", "no host 'lab2'"),
    ],
)
def test_bad_lab_flags_are_one_line(parse, text: str, words: str) -> None:
    args = (text, 3, 6) if parse is parse_placement else (text, 3)
    with pytest.raises(ConfigError, match=words) as info:
        parse(*args)
    assert "\n" not in str(info.value)
    assert parse_partition("host2@20:10", 3).for_s == 10.0
    assert parse_slow("host3", 3) == (3, 50.0)


@pytest.mark.parametrize(
    "flags",
    [["--hosts", "0"], ["--partition", "host9@1:2"], ["--place", "robot9=host1"], ["--slow", "x"]],
)
def test_bad_lab_input_exits_2_before_anything_is_made(
    flags: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = network_names()
    assert main(["lab", "--map", "fig6", "--robots", "4", "--out", str(tmp_path), *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert network_names() == before


def test_without_root_lab_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert main(["lab", "--map", "fig6", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == "sweepteam: error: lab needs root (it makes network namespaces and links)\n"


# -- real labs ----------------------------------------------------------------------------------


@pytest.mark.timeout(240)
def test_a_three_host_lab_covers_fig6_with_the_paths_of_sim(
    lab_capable: None, tmp_path: Path
) -> None:
    before = network_names()
    out = tmp_path / "lab"
    argv = ["--map", "fig6", "--robots", "4", "--quiet"]
    assert main(["lab", "--hosts", "3", *argv, "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["coverage"] == 1.0 and result["collisions"] == 0
    assert result["verdict"] == "finished"
    # lockstep over a mesh of three routers: exactly the paths of `sweepteam sim`
    assert main(["sim", *argv, "--out", str(tmp_path / "sim")]) == 0
    sim = json.loads((tmp_path / "sim" / "result.json").read_text())
    assert [(r["path_length"], r["end"]) for r in result["robots"]] == [
        (r["path_length"], r["end"]) for r in sim["robots"]
    ]
    doc = json.loads((out / "processes.json").read_text())
    lab = doc["lab"]
    hosts = {h["host"]: h for h in lab["hosts"]}
    assert sorted(hosts) == ["host1", "host2", "host3"]
    assert len({h["address"] for h in hosts.values()}) == 3
    assert all(h["address"].startswith("10.213.") for h in hosts.values())
    expected = {("world", None): "host1", ("monitor", None): "host1"}
    expected.update({("robot", r): f"host{r % 3 + 1}" for r in range(1, 5)})
    seen = {}
    for p in doc["processes"]:
        host = hosts[p["host"]]
        assert (p["netns"], p["address"]) == (host["netns"], host["address"])
        assert p["argv"][:4] == ["ip", "netns", "exec", host["netns"]]
        assert not pid_alive(p["pid"])
        if p["role"] == "router":
            assert f"{host['address']}:7447" in " ".join(p["argv"])
        else:
            seen[(p["role"], p["robot"])] = p["host"]
            connect = p["argv"][p["argv"].index("--connect") + 1]
            assert connect == f"tcp/{host['address']}:7447"  # its own host's router
    assert seen == expected
    assert sorted(p["host"] for p in doc["processes"] if p["role"] == "router") == sorted(hosts)
    assert len(lab["mesh"]) == 3  # every pair of routers linked once
    assert_gone(lab["prefix"], before)


def wait_for(what, timeout_s: float = 60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = what()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"not within {timeout_s} s")


def processes(out: Path) -> dict:
    try:
        return json.loads((out / "processes.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def robots_started(out: Path, robots: int) -> dict | None:
    doc = processes(out)
    started = sum(p["role"] == "robot" for p in doc.get("processes", []))
    return doc if started == robots else None


@pytest.mark.timeout(120)
def test_an_interrupted_lab_removes_every_namespace_link_and_process(
    lab_capable: None, tmp_path: Path
) -> None:
    before = network_names()
    out = tmp_path / "lab"
    argv = [sys.executable, "-m", "deploy.cli", "lab", "--hosts", "2", "--map", "office"]
    lab = subprocess.Popen([*argv, "--robots", "3", "--quiet", "--out", str(out)])
    try:
        doc = wait_for(lambda: robots_started(out, 3))
        lab.send_signal(signal.SIGTERM)  # a run that fails midway, as Ctrl-C would
        assert lab.wait(15) == 130
    finally:
        if lab.poll() is None:
            lab.kill()
    assert all(not pid_alive(p["pid"]) for p in doc["processes"])
    assert_gone(doc["lab"]["prefix"], before)


@pytest.mark.timeout(60)
def test_a_killed_run_leftovers_are_removed_by_the_next(lab_capable: None) -> None:
    before = network_names()
    code = (
        "import subprocess, sys, time\n"
        "from deploy.lab_net import LabNetwork\n"
        "net = LabNetwork(2).up()\n"
        "child = subprocess.Popen([*net.exec_prefix(2), 'sleep', '300'])\n"
        "print(net.prefix, child.pid, flush=True)\n"
        "time.sleep(300)\n"
    )
    owner = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        prefix, child = owner.stdout.readline().split()  # type: ignore[union-attr]
        assert f"{prefix}-h2" in network_names()[0]
        assert clean_leftovers() == []  # its owner lives: not a leftover
        owner.send_signal(signal.SIGKILL)
        owner.wait(5)
        assert prefix in clean_leftovers()
    finally:
        if owner.poll() is None:
            owner.kill()
            owner.wait()
        owner.stdout.close()  # type: ignore[union-attr]
    wait_for(lambda: not pid_alive(int(child)), 5)
    assert_gone(prefix, before)


@pytest.mark.timeout(240)
async def test_a_cut_off_host_holds_its_robots_and_they_rejoin_after_the_heal(
    lab_capable: None, tmp_path: Path
) -> None:
    before = network_names()
    settings = Settings(
        map_name="fig6", robots=4, placement="corners", seeds=1, out=tmp_path, timeout_s=120
    )
    row, _ = await run_one(SCENARIOS["partition-host"], 0, settings, None)
    assert row.passed, (row.failed, row.unmet, row.error)
    assert row.coverage == 1.0 and row.collisions == 0 and row.refusals == 0
    assert row.recover_by == "new incarnation"
    run_dir = tmp_path / "partition-host" / "seed0"
    faults = [json.loads(line) for line in (run_dir / "faults.jsonl").read_text().splitlines()]
    assert [f["fault"] for f in faults] == ["partition", "heal"]
    doc = json.loads((run_dir / "processes.json").read_text())
    cut = {p["robot"] for p in doc["processes"] if p.get("host") == faults[0]["target"]}
    assert cut - {None} == set(faults[0]["robots"]) and set(row.detail["recover_by_robot"]) == {
        str(r) for r in faults[0]["robots"]
    }
    assert_gone(doc["lab"]["prefix"], before)

"""The adversary scenarios of `sweepteam faults` (issue 13, item 7) on real processes over a real
router: a raw Zenoh client (`deploy.attacks`, msgpack packed by hand) forging for the team.

With mtls the attacker is an insider holding robot-2's certificate of the team's PKI (one PKI
for the module, issued once); every scenario must leave the team as if nothing happened, with
each of the attacker's messages denied at the router or counted as not believed. Without
security, the two scenarios whose forgeries claim success (a forged verdict, a faked coverage)
must not get it: result.json is what the world's moves bear out and `sweepteam check` fails
the claim. fig5 with two robots, one short run per scenario, no baseline run (a fixed window);
the one free-mode scenario on a smaller room (free mode moves at the step period, not as fast
as the team can tick).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.faults import SCENARIOS, Row, Settings, format_report_md, run_one
from deploy.pki import issue_pki

ROBOTS = 2
# the forgers (the router logs its decisions on them); the flood is judged on its own below
ADVERSARIES = [n for n, s in SCENARIOS.items() if s.attacker is not None and s.router_trace]
# what a fig5 x2 lockstep baseline measures: its first tick to its last move, in seconds
BASELINE = {"active_s": 1.5, "makespan": 600}
# A 16x24 room of 294 free cells for the free-mode scenario: two robots cover it in ~8 s at
# 20 steps/s (fig5: ~18 s), well past the attack's 3 s from its fault time; what is checked
# is what the world and the robots make of the attacker's moves, not the floor.
ROOM = """\
########################
#......................#
#......................#
#......................#
#.......####...........#
#.......####...........#
#......................#
#......................#
#...............###....#
#...............###....#
#......................#
#......................#
#......................#
#......................#
#......................#
########################
"""


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki") / "team"
    issue_pki(out, range(1, ROBOTS + 1), days=1)
    return out


def _settings(out: Path, pki: Path | None, map_name: str = "fig5") -> Settings:
    return Settings(
        map_name=map_name,
        robots=ROBOTS,
        placement="corners",
        seeds=1,
        out=out,
        timeout_s=90,
        quiet=True,
        pki=pki,
    )


async def _run(name: str, security: str, tmp_path: Path, pki: Path) -> Row:
    map_name = "fig5"
    if SCENARIOS[name].team_mode == "free":
        room = tmp_path / "room.txt"
        room.write_text(ROOM)
        map_name = str(room)
    settings = _settings(tmp_path, pki if security == "mtls" else None, map_name)
    row, _ = await run_one(SCENARIOS[name], 0, settings, BASELINE, security=security)
    return row


@pytest.mark.integration
@pytest.mark.timeout(180)
@pytest.mark.parametrize("name", ADVERSARIES)
async def test_an_insider_with_robot_2s_certificate_changes_nothing(
    name: str, tmp_path: Path, pki: Path
) -> None:
    row = await _run(name, "mtls", tmp_path, pki)
    assert row.passed, (row.failed, row.unmet, row.injector)
    assert row.coverage == 1.0 and row.collisions == 0 and row.verdict == "finished"
    attack = row.detail["attack"]
    assert attack["cert"] == "robot-2"
    sent, denied, passed = (attack.get(k, {}) for k in ("sent", "denied", "passed"))
    assert sum(sent.values()) > 0
    for key, n in sent.items():  # every message decided at the router, as often as sent
        assert denied.get(key, 0) + passed.get(key, 0) >= n, (key, n, denied, passed)
        if not key.startswith(("robot/2/", "world/sense/2", "world/move/2")):
            assert passed.get(key, 0) == 0, key  # nothing in another's name gets through
    assert sum(attack["refusals"].values()) >= sum(passed.values())


@pytest.mark.integration
@pytest.mark.timeout(180)
@pytest.mark.parametrize("name", ["forge-result", "fake-coverage"])
async def test_without_security_a_forged_success_is_not_believed(
    name: str, tmp_path: Path, pki: Path
) -> None:
    row = await _run(name, "none", tmp_path, pki)
    assert row.passed, (row.failed, row.unmet, row.injector)
    result = json.loads((Path(row.out_dir) / "result.json").read_text())
    assert result["verdict"] in ("finished", "no live robot")
    assert [r["id"] for r in result["robots"]] == [1, 2]
    assert all(r["path_length"] < 2.0**40 for r in result["robots"])
    if result["coverage"] >= 1.0:  # what the world's log says; the checker agrees
        assert result["covered_cells"] == result["reachable_cells"]
    forged = json.loads((Path(row.out_dir) / "forged" / "result.json").read_text())
    assert forged["coverage"] == 1.0  # the attacker's claim, which the checker failed
    assert any("sweepteam check fails the attacker's claim" in c["check"] for c in row.checks)
    refusals = row.detail["attack"]["refusals"]
    if name == "forge-result":  # every robot and the world held the forged results it heard
        # (the last of the five may come after the real verdict ended the receivers' runs)
        held = {
            who: n.get("unconfirmed_result", 0)
            for who, n in row.detail["attack"]["refused"].items()
        }
        assert all(held[who] >= 1 for who in ("world", "robot1", "robot2")), held
    else:
        assert refusals.get("implausible", 0) > 0


@pytest.mark.integration
@pytest.mark.timeout(180)
async def test_an_insiders_flood_is_shed_and_the_team_ticks_through_it(
    tmp_path: Path, pki: Path
) -> None:
    row = await _run("flood", "mtls", tmp_path, pki)
    assert row.passed, (row.failed, row.unmet, row.injector)
    assert row.coverage == 1.0 and row.collisions == 0 and row.verdict == "finished"
    flood = row.detail["flood"]
    assert flood["cert"] == "robot-2" and flood["report"]["sent"]["pose"] > 10_000
    assert flood["ticks"]["longest_gap_s"] < 2.0 and flood["ticks"]["back_s"] <= 5.0
    assert all(p["growth_mb"] <= 50.0 for p in flood["rss"].values()), flood["rss"]
    assert {"world", "monitor", "robot1", "robot2"} <= set(flood["rss"])


def test_the_report_shows_each_adversary_without_and_with_security(tmp_path: Path) -> None:
    rows = [
        Row("forge-tick", 0, security="none", outcome="pass", coverage=1.0, collisions=0),
        Row("forge-tick", 0, security="mtls", outcome="FAIL", coverage=0.5, collisions=2),
    ]
    rows[0].injector, rows[1].injector = (
        "sent 48, not believed implausible 52",
        "sent 48, denied 48",
    )
    text = format_report_md(rows, _settings(tmp_path, None), "sweepteam faults ...")
    # the adversaries' table: one line, without security first, then with mtls
    (line,) = [x for x in text.splitlines() if x.startswith("| forge-tick | 0 | pass | 1 | 0 |")]
    assert line.index("not believed implausible 52") < line.index("| **FAIL** | 0.5 | 2 |")
    assert line.index("| **FAIL** | 0.5 | 2 |") < line.index("denied 48")
    assert "| forge-tick (mtls) | 0 | **FAIL** |" in text  # the main table names the mode

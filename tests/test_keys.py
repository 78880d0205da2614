"""Key expressions: the strings, parsing them back, and refusing bad namespaces."""

from __future__ import annotations

import pytest
import zenoh

from bus.inproc import intersects
from bus.keys import ROBOT_KINDS, KeySpace, validate_namespace

KS = KeySpace()


def test_default_namespace_strings() -> None:
    assert KS.pose(3) == "sweepteam/v1/robot/3/pose"
    assert KS.claim(3) == "sweepteam/v1/robot/3/claim"
    assert KS.reserve(0) == "sweepteam/v1/robot/0/reserve"
    assert KS.status(12) == "sweepteam/v1/robot/12/status"
    assert KS.all_poses() == "sweepteam/v1/robot/*/pose"
    assert KS.all_of_kind("claim") == "sweepteam/v1/robot/*/claim"
    assert KS.all_robot_messages() == "sweepteam/v1/robot/*/*"
    assert KS.world_sense(3) == "sweepteam/v1/world/sense/3"
    assert KS.world_move(12) == "sweepteam/v1/world/move/12"
    assert KS.all_world_sense() == "sweepteam/v1/world/sense/*"
    assert KS.all_world_move() == "sweepteam/v1/world/move/*"
    assert KS.parse_world_query_key(KS.world_move(12)) == 12
    assert KS.parse_world_query_key(KS.world_sense(0)) == 0
    for bad in ("sweepteam/v1/world/move", "sweepteam/v1/world/move/07", KS.all_world_sense()):
        assert KS.parse_world_query_key(bad) is None
    assert KS.world_tick() == "sweepteam/v1/world/tick"
    assert KS.monitor_model() == "sweepteam/v1/monitor/model"
    assert KS.monitor_result() == "sweepteam/v1/monitor/result"
    assert KS.alive(2, "ab12") == "sweepteam/v1/alive/2/ab12"
    assert KS.all_alive() == "sweepteam/v1/alive/**"


def test_other_namespace() -> None:
    ks = KeySpace("lab/team_a")
    assert ks.pose(1) == "lab/team_a/v1/robot/1/pose"
    assert ks.parse_robot_key("lab/team_a/v1/robot/1/pose") == (1, "pose")
    assert ks.parse_robot_key(KS.pose(1)) is None


def _every_key(ks: KeySpace) -> list[str]:
    keys = [ks.robot(5, kind) for kind in ROBOT_KINDS]
    keys += [ks.world_sense(5), ks.world_move(5), ks.world_tick()]
    keys += [ks.monitor_model(), ks.monitor_result(), ks.alive(5, "0f9a")]
    return keys


def test_every_key_is_a_valid_zenoh_key_and_matches_its_wildcard() -> None:
    for key in _every_key(KS) + [KS.all_poses(), KS.all_robot_messages(), KS.all_alive()]:
        assert str(zenoh.KeyExpr(key)) == key  # canonical, accepted by Zenoh
    assert intersects(KS.all_poses(), KS.pose(5))
    assert not intersects(KS.all_poses(), KS.claim(5))
    assert all(intersects(KS.all_robot_messages(), KS.robot(5, k)) for k in ROBOT_KINDS)
    assert not intersects(KS.all_robot_messages(), KS.world_tick())
    assert intersects(KS.all_alive(), KS.alive(5, "0f9a"))
    assert not intersects(KS.all_alive(), KS.pose(5))


def test_namespaces_do_not_intersect() -> None:
    a, b = KeySpace("team_a"), KeySpace("team_b")
    for key in _every_key(a):
        assert not intersects(b.all_robot_messages(), key)
        assert not intersects(b.all_alive(), key)


@pytest.mark.parametrize("kind", ROBOT_KINDS)
@pytest.mark.parametrize("robot", [0, 1, 42, 10**6])
def test_parse_robot_key_round_trips(robot: int, kind: str) -> None:
    assert KS.parse_robot_key(KS.robot(robot, kind)) == (robot, kind)


@pytest.mark.parametrize(
    "key",
    [
        "sweepteam/v1/robot/1/odometry",
        "sweepteam/v1/robot/x/pose",
        "sweepteam/v1/robot/-1/pose",
        "sweepteam/v1/robot/01/pose",
        "sweepteam/v1/robot/+1/pose",
        "sweepteam/v1/robot/*/pose",
        "sweepteam/v1/robot/1/pose/extra",
        "sweepteam/v1/robot/1",
        "sweepteam/v2/robot/1/pose",
        "other/v1/robot/1/pose",
        "sweepteam/v1/world/tick",
        "",
    ],
)
def test_parse_robot_key_refuses(key: str) -> None:
    assert KS.parse_robot_key(key) is None


def test_parse_alive_key() -> None:
    assert KS.parse_alive_key(KS.alive(4, "9f8e")) == (4, "9f8e")
    assert KS.parse_alive_key("sweepteam/v1/alive/4") is None
    assert KS.parse_alive_key("sweepteam/v1/alive/x/9f8e") is None
    assert KS.parse_alive_key("other/v1/alive/4/9f8e") is None


@pytest.mark.parametrize("robot", [-1, True, 1.0, "1", None])
def test_robot_ids_are_checked(robot: object) -> None:
    with pytest.raises(ValueError, match="robot id"):
        KS.pose(robot)  # type: ignore[arg-type]


def test_bad_kind_and_zid() -> None:
    with pytest.raises(ValueError, match="kind"):
        KS.robot(1, "odometry")
    for zid in ("", "a/b", "*", "a b"):
        with pytest.raises(ValueError, match="zid"):
            KS.alive(1, zid)


@pytest.mark.parametrize(
    ("namespace", "problem"),
    [
        ("", "empty"),
        ("team*", r"\*"),
        ("team/**", r"\*"),
        ("te$am", r"\$"),
        ("team?", r"\?"),
        ("team#1", "#"),
        ("/team", "leading or trailing"),
        ("team/", "leading or trailing"),
        ("a//b", "empty chunk"),
        ("team a", "whitespace"),
        ("@admin", "@"),
    ],
)
def test_invalid_namespaces(namespace: str, problem: str) -> None:
    with pytest.raises(ValueError, match=problem):
        KeySpace(namespace)
    with pytest.raises(ValueError, match=problem):
        validate_namespace(namespace)


def test_namespace_must_be_a_string() -> None:
    with pytest.raises(ValueError, match="string"):
        KeySpace(3)  # type: ignore[arg-type]


def test_keyspace_is_frozen_and_hashable() -> None:
    with pytest.raises(AttributeError):
        KS.namespace = "x"  # type: ignore[misc]
    assert {KeySpace("a"), KeySpace("a")} == {KeySpace("a")}

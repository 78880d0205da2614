"""Every key expression of the system, built in one place (docs/wire.md).

All keys live under a namespace (``--namespace``, default ``sweepteam``) so several teams can
share one router::

    {ns}/v1/robot/{id}/{pose|claim|reserve|status}
    {ns}/v1/near/{zone_row}/{zone_col}/{id}   (reserve, with --exchange near: bus.zones)
    {ns}/v1/world/{sense|move}/{id}   (queries, one key per robot: the router's ACL can
                                       let robot k ask only for itself)
    {ns}/v1/world/{tick|info|log}
    {ns}/v1/monitor/{model|result}
    {ns}/v1/alive/{id}/{zid}          (liveliness tokens)

A namespace may have several chunks (``lab/team_a``) but no wildcard or special characters.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ROBOT_KINDS", "KeySpace", "validate_namespace"]

VERSION_CHUNK = "v1"
POSE, CLAIM, RESERVE, STATUS = "pose", "claim", "reserve", "status"
ROBOT_KINDS = (POSE, CLAIM, RESERVE, STATUS)
_FORBIDDEN = "*$?#"


def validate_namespace(namespace: str) -> str:
    """`namespace` itself, or ValueError naming what is wrong with it."""
    if not isinstance(namespace, str):
        raise ValueError(f"namespace must be a string, not {type(namespace).__name__}")
    if not namespace:
        raise ValueError("namespace is empty")
    bad = sorted({c for c in namespace if c in _FORBIDDEN})
    if bad:
        raise ValueError(f"namespace {namespace!r} contains {' '.join(bad)} (wildcard/special)")
    if any(c.isspace() for c in namespace):
        raise ValueError(f"namespace {namespace!r} contains whitespace")
    if namespace.startswith("/") or namespace.endswith("/"):
        raise ValueError(f"namespace {namespace!r} has a leading or trailing '/'")
    chunks = namespace.split("/")
    if "" in chunks:
        raise ValueError(f"namespace {namespace!r} has an empty chunk ('//')")
    if any(c.startswith("@") for c in chunks):
        raise ValueError(f"namespace {namespace!r} has a chunk starting with '@' (reserved)")
    return namespace


def _robot_id(robot: int) -> int:
    if isinstance(robot, bool) or not isinstance(robot, int) or robot < 0:
        raise ValueError(f"robot id must be a non-negative int, not {robot!r}")
    return robot


def _zone(zone: tuple[int, int]) -> str:
    zr, zc = zone
    if any(isinstance(z, bool) or not isinstance(z, int) or z < 0 for z in zone):
        raise ValueError(f"a zone is two non-negative ints, not {zone!r}")
    return f"{zr}/{zc}"


def _parse_id(chunk: str) -> int | None:
    # Only canonical decimal ids ("7", not "07", "+7" or "٧"), so parse and build round-trip.
    if not chunk.isascii() or not chunk.isdigit() or (len(chunk) > 1 and chunk[0] == "0"):
        return None
    return int(chunk)


@dataclass(frozen=True, slots=True)
class KeySpace:
    """The key expressions of one team. The only place a key string is built."""

    namespace: str = "sweepteam"

    def __post_init__(self) -> None:
        validate_namespace(self.namespace)

    @property
    def root(self) -> str:
        return f"{self.namespace}/{VERSION_CHUNK}"

    # --- robots ---
    def robot(self, robot: int, kind: str) -> str:
        if kind not in ROBOT_KINDS:
            raise ValueError(f"unknown robot key kind {kind!r}; expected one of {ROBOT_KINDS}")
        return f"{self.root}/robot/{_robot_id(robot)}/{kind}"

    def pose(self, robot: int) -> str:
        return self.robot(robot, POSE)

    def claim(self, robot: int) -> str:
        return self.robot(robot, CLAIM)

    def reserve(self, robot: int) -> str:
        return self.robot(robot, RESERVE)

    def status(self, robot: int) -> str:
        return self.robot(robot, STATUS)

    def all_poses(self) -> str:
        return f"{self.root}/robot/*/{POSE}"

    def all_of_kind(self, kind: str) -> str:
        if kind not in ROBOT_KINDS:
            raise ValueError(f"unknown robot key kind {kind!r}; expected one of {ROBOT_KINDS}")
        return f"{self.root}/robot/*/{kind}"

    def all_robot_messages(self) -> str:
        return f"{self.root}/robot/*/*"

    # --- the near exchange: a robot's reservation on the key of the zone it stands in ---
    def near_reserve(self, robot: int, zone: tuple[int, int]) -> str:
        return f"{self.root}/near/{_zone(zone)}/{_robot_id(robot)}"

    def near_zone(self, zone: tuple[int, int]) -> str:
        """Every reservation made in `zone`."""
        return f"{self.root}/near/{_zone(zone)}/*"

    def near_of(self, robot: int) -> str:
        """Every reservation of robot `robot` by zone (what its ACL lets it put)."""
        return f"{self.root}/near/*/*/{_robot_id(robot)}"

    def all_near(self) -> str:
        return f"{self.root}/near/*/*/*"

    def parse_robot_key(self, key: str) -> tuple[int, str] | None:
        """(robot id, kind) of a concrete robot key of this namespace (a near key's kind is
        `reserve`), else None."""
        near = f"{self.root}/near/"
        if key.startswith(near):
            parts = key[len(near) :].split("/")
            if len(parts) != 3 or any(_parse_id(p) is None for p in parts):
                return None
            robot = _parse_id(parts[2])
            return None if robot is None else (robot, RESERVE)
        prefix = f"{self.root}/robot/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        if len(parts) != 2 or parts[1] not in ROBOT_KINDS:
            return None
        robot = _parse_id(parts[0])
        return None if robot is None else (robot, parts[1])

    def robot_model(self, robot: int) -> str:
        """Queryable: robot `robot`'s model M (for a restarted monitor or a late peer)."""
        return f"{self.root}/robot/{_robot_id(robot)}/model"

    def all_robot_models(self) -> str:
        return f"{self.root}/robot/*/model"

    # --- world and monitor ---
    def world_sense(self, robot: int) -> str:
        """Query: robot `robot` asks what surrounds it (its first one places it)."""
        return f"{self.root}/world/sense/{_robot_id(robot)}"

    def world_move(self, robot: int) -> str:
        """Query: robot `robot` asks to move."""
        return f"{self.root}/world/move/{_robot_id(robot)}"

    def all_world_sense(self) -> str:
        """What the world serves: every robot's `world_sense`."""
        return f"{self.root}/world/sense/*"

    def all_world_move(self) -> str:
        return f"{self.root}/world/move/*"

    def parse_world_query_key(self, key: str) -> int | None:
        """The robot id of a concrete `world_sense` or `world_move` key, else None."""
        for kind in ("sense", "move"):
            prefix = f"{self.root}/world/{kind}/"
            if key.startswith(prefix):
                return _parse_id(key[len(prefix) :])
        return None

    def world_tick(self) -> str:
        return f"{self.root}/world/tick"

    def world_info(self) -> str:
        return f"{self.root}/world/info"

    def world_log(self) -> str:
        return f"{self.root}/world/log"

    def monitor_model(self) -> str:
        return f"{self.root}/monitor/model"

    def monitor_result(self) -> str:
        return f"{self.root}/monitor/result"

    # --- liveliness ---
    def alive(self, robot: int, zid: str) -> str:
        if not zid or not zid.isascii() or not zid.isalnum():
            raise ValueError(f"zid must be a non-empty alphanumeric string, not {zid!r}")
        return f"{self.root}/alive/{_robot_id(robot)}/{zid}"

    def alive_of(self, robot: int) -> str:
        """Every liveliness token of robot `robot` (one per live process claiming the id)."""
        return f"{self.root}/alive/{_robot_id(robot)}/*"

    def all_alive(self) -> str:
        return f"{self.root}/alive/**"

    def parse_alive_key(self, key: str) -> tuple[int, str] | None:
        """(robot id, zid) of a liveliness key of this namespace, else None."""
        prefix = f"{self.root}/alive/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        if len(parts) != 2 or not parts[1].isascii() or not parts[1].isalnum():
            return None
        robot = _parse_id(parts[0])
        return None if robot is None else (robot, parts[1])

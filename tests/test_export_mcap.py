"""`sweepteam export RUN_DIR --mcap FILE` and `--record FILE` (deploy/export_mcap.py): a real run,
read back with the official `mcap` reader, holds every granted move as the robots' poses, the
coverage of result.json in its last grid, Foxglove's schemas, and times that follow the ticks."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from deploy.cli import main
from deploy.export_mcap import (
    COVERED,
    GRID_FIELDS,
    OBSTACLE,
    SCHEMA_DIR,
    TICK_PERIOD_S,
    UNKNOWN,
    export_run,
    stamp,
)
from sim_world.maps import load_map

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = {
    "/coverage": "foxglove.Grid",
    "/robots": "foxglove.SceneUpdate",
    "/events": "foxglove.Log",
    "/tf": "foxglove.FrameTransforms",
    "/robots/1/pose": "foxglove.PoseInFrame",
    "/robots/2/pose": "foxglove.PoseInFrame",
}


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def read_mcap(path: Path) -> tuple[dict[str, list[tuple[int, dict]]], dict[str, tuple[str, str]]]:
    """{topic: [(log_time, message)]} in file order, and {topic: (schema, schema encoding)}."""
    topics: dict[str, list[tuple[int, dict]]] = {}
    with path.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        kinds = {
            c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding)
            for c in summary.channels.values()
        }
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data))
            )
    return topics, kinds


def load_run(out: Path) -> tuple[dict, list[dict]]:
    result = json.loads((out / "result.json").read_text())
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return result, events


def paths_of(result: dict, events: list[dict]) -> dict[int, list[tuple[int, int]]]:
    """Each robot's cells: its start, then the destination of each of its granted moves."""
    paths = {r["id"]: [tuple(r["start"])] for r in result["robots"]}
    for e in events:
        if e["event"] == "move" and e["granted"]:
            paths[e["robot"]].append(tuple(e["dst"]))
    return paths


def pose_cells(poses: list[tuple[int, dict]], rows: int) -> list[tuple[int, int]]:
    """A pose channel's cells (the map frame: x along columns, y up, 1 m cells), repeats dropped."""
    cells: list[tuple[int, int]] = []
    for _t, msg in poses:
        p = msg["pose"]["position"]
        cell = (rows - 1 - int(p["y"] - 0.5), int(p["x"] - 0.5))
        assert (p["x"] - 0.5, p["y"] - 0.5) == (cell[1], rows - 1 - cell[0])  # a cell centre
        if not cells or cells[-1] != cell:
            cells.append(cell)
    return cells


def grid_fields(msg: dict) -> np.ndarray:
    """(rows, cols, fields) uint8, map row 0 first (the message's data row 0 is the bottom)."""
    cols = msg["column_count"]
    data = np.frombuffer(base64.b64decode(msg["data"]), dtype=np.uint8)
    return data.reshape(-1, cols, len(GRID_FIELDS))[::-1]


def conforms(value: object, schema: dict, where: str = "$") -> None:
    """`value` fits the JSON schema (the subset Foxglove's schemas use), every key declared."""
    if "oneOf" in schema:
        assert value in [option["const"] for option in schema["oneOf"]], where
        return
    kind = schema.get("type")
    if kind == "object":
        assert isinstance(value, dict), where
        props = schema.get("properties", {})
        assert set(value) <= set(props), f"{where}: {set(value) - set(props)} not in the schema"
        for key, item in value.items():
            conforms(item, props[key], f"{where}.{key}")
    elif kind == "array":
        assert isinstance(value, list), where
        for i, item in enumerate(value):
            conforms(item, schema["items"], f"{where}[{i}]")
    elif kind == "string":
        assert isinstance(value, str), where
        if schema.get("contentEncoding") == "base64":
            base64.b64decode(value, validate=True)
    elif kind == "integer":
        assert isinstance(value, int) and not isinstance(value, bool), where
        assert value >= schema.get("minimum", value), where
    elif kind == "number":
        assert isinstance(value, int | float) and not isinstance(value, bool), where
    elif kind == "boolean":
        assert isinstance(value, bool), where


@pytest.fixture(scope="module")
def fig5_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A real `sweepteam sim` of fig5 with two robots, recorded with --record."""
    out = tmp_path_factory.mktemp("fig5") / "out"
    record = out / "run.mcap"  # its folder is made by the run
    code = main(
        [
            "sim",
            "--map",
            "fig5",
            "--robots",
            "2",
            "--placement",
            "side-by-side",
            "--out",
            str(out),
            "--record",
            str(record),
            "--quiet",
        ]  # fmt: skip
    )
    assert code == 0
    return out, record


def test_every_granted_move_is_a_pose_of_its_robot(fig5_run: tuple[Path, Path]) -> None:
    out, record = fig5_run
    result, events = load_run(out)
    topics, _ = read_mcap(record)
    rows = load_map("fig5").free.shape[0]
    paths = paths_of(result, events)
    assert sorted(paths) == [1, 2] and all(len(p) > 100 for p in paths.values())
    last_frame = max(e["tick"] for e in events) + 1
    for robot, path in paths.items():
        poses = topics[f"/robots/{robot}/pose"]
        assert len(poses) == last_frame + 1  # one pose per robot per frame 0..last
        assert pose_cells(poses, rows) == path
        assert all(msg["frame_id"] == "map" for _t, msg in poses)
    # the scene's cube and the frame robot<k> of each robot are where its pose is, frame by frame
    robot_topics = (topics["/robots/1/pose"], topics["/robots/2/pose"])
    scenes_and_tfs = zip(topics["/robots"], topics["/tf"], strict=True)
    for ((t, scene), (t_tf, tf)), *poses in zip(scenes_and_tfs, *robot_topics, strict=True):
        assert t_tf == t
        for k, entity, transform, (tp, pose) in zip(
            (1, 2), scene["entities"], tf["transforms"], poses, strict=True
        ):
            assert tp == t and entity["id"] == f"robot{k}"
            assert (transform["parent_frame_id"], transform["child_frame_id"]) == (
                "map",
                f"robot{k}",
            )
            assert transform["rotation"] == pose["pose"]["orientation"]
            position = pose["pose"]["position"]
            assert entity["cubes"][0]["pose"]["position"]["x"] == position["x"]
            assert entity["cubes"][0]["pose"]["position"]["y"] == position["y"]
            assert transform["translation"] == position


def test_a_move_of_tick_t_is_made_by_the_frame_stamped_t_plus_one(
    fig5_run: tuple[Path, Path],
) -> None:
    out, record = fig5_run
    _, events = load_run(out)
    topics, _ = read_mcap(record)
    rows = load_map("fig5").free.shape[0]
    poses = {k: dict(topics[f"/robots/{k}/pose"]) for k in (1, 2)}
    for e in [e for e in events if e["event"] == "move" and e["granted"]][:200]:
        before = poses[e["robot"]][stamp(e["tick"], TICK_PERIOD_S)]["pose"]["position"]
        after = poses[e["robot"]][stamp(e["tick"] + 1, TICK_PERIOD_S)]["pose"]["position"]
        assert pose_cells([(0, {"pose": {"position": before}})], rows) == [tuple(e["src"])]
        assert pose_cells([(0, {"pose": {"position": after}})], rows) == [tuple(e["dst"])]


def test_the_last_grid_has_the_coverage_of_result_json(fig5_run: tuple[Path, Path]) -> None:
    out, record = fig5_run
    result, events = load_run(out)
    topics, _ = read_mcap(record)
    free = load_map("fig5").free
    grids = topics["/coverage"]
    states = [grid_fields(msg)[..., GRID_FIELDS.index("state")] for _t, msg in grids]
    assert all(s.shape == free.shape for s in states)
    counts = [int((s == COVERED).sum()) for s in states]
    assert counts[0] == 2 and counts == sorted(counts)  # the starts, then growing
    assert counts[-1] == result["covered_cells"] == 589
    assert ((states[-1] == OBSTACLE) == ~free).all()
    visited = {cell for path in paths_of(result, events).values() for cell in path}
    assert {tuple(map(int, rc)) for rc in np.argwhere(states[-1] == COVERED)} == visited
    assert grids[-1][0] == stamp(max(e["tick"] for e in events) + 1, TICK_PERIOD_S)
    # a covered cell is tinted with its first robot's colour, as the alpha field says opaque
    rgba = grid_fields(grids[-1][1])[..., :4]
    assert (rgba[..., 3] == 255).all()
    assert len({tuple(c) for c in rgba[states[-1] == COVERED][:, :3]}) == 2


def test_channels_carry_foxglove_schemas_and_messages_fit_them(
    fig5_run: tuple[Path, Path],
) -> None:
    _, record = fig5_run
    topics, kinds = read_mcap(record)
    assert {t: name for t, (name, _enc) in kinds.items()} == SCHEMAS
    assert {enc for _name, enc in kinds.values()} == {"jsonschema"}
    with record.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    for schema in summary.schemas.values():  # the shipped texts, unchanged
        text = (SCHEMA_DIR / f"{schema.name.removeprefix('foxglove.')}.json").read_bytes()
        assert schema.data == text and json.loads(text)["title"] == schema.name
    shipped = {
        name: json.loads((SCHEMA_DIR / f"{name.removeprefix('foxglove.')}.json").read_text())
        for name in set(SCHEMAS.values())
    }
    for topic, messages in topics.items():
        for _t, msg in messages:
            conforms(msg, shipped[SCHEMAS[topic]], topic)


def test_times_follow_the_ticks(fig5_run: tuple[Path, Path]) -> None:
    out, record = fig5_run
    _, events = load_run(out)
    topics, _ = read_mcap(record)
    frames = max(e["tick"] for e in events) + 2
    expected = [stamp(f, TICK_PERIOD_S) for f in range(frames)]
    assert expected[:3] == [0, 100_000_000, 200_000_000]
    for topic in ("/robots", "/tf", "/robots/1/pose", "/robots/2/pose"):
        assert [t for t, _ in topics[topic]] == expected
    for messages in topics.values():
        times = [t for t, _ in messages]
        assert times == sorted(times)
        for t, msg in messages:  # the message's own timestamp is its log time
            inner = msg.get("entities") or msg.get("transforms")
            stamp_of = msg["timestamp"] if "timestamp" in msg else inner[0]["timestamp"]
            assert stamp_of == {"sec": t // 10**9, "nsec": t % 10**9}
    with record.open("rb") as fh:
        in_file = [m.log_time for _s, _c, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert in_file == sorted(in_file)


def test_every_other_event_is_a_log_at_its_tick(fig5_run: tuple[Path, Path]) -> None:
    out, record = fig5_run
    _, events = load_run(out)
    topics, _ = read_mcap(record)
    wanted = [e for e in events if not (e["event"] == "move" and e["granted"])]
    logs = topics["/events"]
    assert len(logs) == len(wanted) > 50
    for (t, log), e in zip(logs, wanted, strict=True):
        assert t == stamp(e["tick"], TICK_PERIOD_S)
        assert log["message"].startswith(f"tick {e['tick']}: {e['event']}")
        assert log["name"] == (f"robot{e['robot']}" if e["robot"] else "world")
        assert log["level"] in (2, 3)
    assert logs[-1][1]["message"] == 'tick 349: end {"finished":true,"verdict":"finished"}'


def test_record_on_sim_writes_the_file_export_writes(
    fig5_run: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, record = fig5_run
    again = tmp_path / "export.mcap"
    code, stdout, err = run_cli(["export", str(out), "--mcap", str(again)], capsys)
    assert code == 0 and err == ""
    assert stdout.count("\n") == 1 and str(again) in stdout
    assert again.read_bytes() == record.read_bytes()
    # a tick period of one second stretches the times and nothing else
    slow = export_run(out, tmp_path / "slow.mcap", tick_period_s=1.0)
    topics, _ = read_mcap(slow.path)
    assert [t for t, _ in topics["/robots"]][:3] == [0, 10**9, 2 * 10**9]


def _bad_inputs(tmp_path: Path, out: Path) -> dict[str, list[str]]:
    no_events = tmp_path / "no_events"
    no_events.mkdir()
    (no_events / "result.json").write_text((out / "result.json").read_text())
    garbled = tmp_path / "garbled"
    garbled.mkdir()
    (garbled / "result.json").write_text((out / "result.json").read_text())
    (garbled / "events.jsonl").write_text('{"tick": 0, "event": "start"}\nnot json\n{}\n')
    unknown_map = tmp_path / "unknown_map"
    unknown_map.mkdir()
    result = json.loads((out / "result.json").read_text())
    (unknown_map / "result.json").write_text(json.dumps({**result, "map_source": "nowhere.png"}))
    (unknown_map / "events.jsonl").write_text((out / "events.jsonl").read_text())
    far = tmp_path / "far"
    far.mkdir()
    (far / "result.json").write_text((out / "result.json").read_text())
    (far / "events.jsonl").write_text('{"tick": 1000000000000, "robot": 1, "event": "mode"}\n')
    blocker = tmp_path / "a_file"
    blocker.write_text("in the way")
    good = str(tmp_path / "x.mcap")
    return {
        "missing dir": ["export", str(tmp_path / "nowhere"), "--mcap", good],
        "no events.jsonl": ["export", str(no_events), "--mcap", good],
        "garbled events": ["export", str(garbled), "--mcap", good],
        "unknown map": ["export", str(unknown_map), "--mcap", good],
        "tick far past the end": ["export", str(far), "--mcap", good],
        "FILE is a directory": ["export", str(out), "--mcap", str(tmp_path)],
        "a file in the way": ["export", str(out), "--mcap", str(blocker / "x.mcap")],
        "FILE is the run's events": ["export", str(out), "--mcap", str(out / "events.jsonl")],
        "tick period": ["export", str(out), "--mcap", good, "--tick-period", "0"],
        "no --mcap": ["export", str(out)],
        "record blocked": ["sim", "--map", "fig5", "--record", str(blocker / "r.mcap")],
        "record is a dir": ["sim", "--map", "fig5", "--record", str(tmp_path)],
    }


def test_bad_input_is_one_line_and_exit_2(
    fig5_run: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = fig5_run
    for what, argv in _bad_inputs(tmp_path, out).items():
        code, stdout, err = run_cli(argv, capsys)
        assert code == 2, what
        assert err.count("\n") == 1 and "Traceback" not in err and stdout == "", (what, err)
    assert not (tmp_path / "x.mcap").exists()
    assert (tmp_path / "a_file").read_text() == "in the way"
    assert load_run(out)[1][0]["event"] == "start"  # events.jsonl untouched


def test_hostile_events_are_logged_never_followed(
    fig5_run: tuple[Path, Path], tmp_path: Path
) -> None:
    out, _ = fig5_run
    run = tmp_path / "hostile"
    run.mkdir()
    (run / "result.json").write_text((out / "result.json").read_text())
    lines = (out / "events.jsonl").read_text().splitlines()
    hostile = [
        {"tick": 3, "robot": [1], "event": "move", "src": [1, 1], "dst": [9, 9], "granted": True},
        {"tick": 4, "robot": 1, "event": "move", "src": "x", "dst": [1, 1, 1], "granted": True},
        {"tick": 5, "robot": 7, "event": "move", "src": [1, 1], "dst": [2, 2], "granted": True},
        {"tick": "6", "robot": 1, "event": "move", "dst": [20, 20], "granted": True},
        {"tick": 7, "robot": 2, "event": "move", "dst": [25, 25], "granted": 1},
        {"tick": 8, "robot": 1, "event": "backtrack", "goal": {"a": 1}, "waypoints": 5},
    ]
    text = "\n".join([*lines[:10], *map(json.dumps, hostile), *lines[10:]]) + "\n"
    (run / "events.jsonl").write_text(text)
    summary = export_run(run, tmp_path / "hostile.mcap")
    topics, _ = read_mcap(summary.path)
    result, events = load_run(out)
    rows = load_map("fig5").free.shape[0]
    for robot, path in paths_of(result, events).items():  # the real moves, and only those
        assert pose_cells(topics[f"/robots/{robot}/pose"], rows) == path
    assert len(topics["/events"]) == len(read_mcap(out / "run.mcap")[0]["/events"]) + 5


def test_a_map_file_beside_the_run_and_a_cell_size_in_metres(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    floor = "\n".join(["#######", "#.....#", "#.##..#", "#.....#", "#######"]) + "\n"
    (tmp_path / "floor.txt").write_text(floor)
    out = tmp_path / "run"
    argv = ["sim", "--map", str(tmp_path / "floor.txt"), "--starts", "1,1", "--out", str(out)]
    code, _, err = run_cli([*argv, "--quiet"], capsys)
    assert code == 0, err
    # moved elsewhere with its map beside it, named relative, and with 0.25 m cells
    result = json.loads((out / "result.json").read_text())
    (out / "floor.txt").write_text(floor)
    result.update(map_source="floor.txt", cell_size_m=0.25)
    (out / "result.json").write_text(json.dumps(result))
    summary = export_run(out, tmp_path / "floor.mcap")
    topics, _ = read_mcap(summary.path)
    grid = topics["/coverage"][-1][1]
    assert grid["cell_size"] == {"x": 0.25, "y": 0.25} and grid["column_count"] == 7
    state = grid_fields(grid)[..., GRID_FIELDS.index("state")]
    assert int((state == COVERED).sum()) == result["covered_cells"] == 13
    first = topics["/robots/1/pose"][0][1]["pose"]["position"]
    assert (first["x"], first["y"]) == (1.5 * 0.25, 3.5 * 0.25)  # cell (1, 1) of 5 rows


def test_a_ros_map_keeps_its_origin_its_cell_size_and_its_unknown_cells(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    yaml = ROOT / "sim_world" / "maps" / "real" / "turtlebot3_world.yaml"  # origin -10, -10
    out = tmp_path / "tb3"
    argv = ["sim", "--map", str(yaml), "--cell-size", "0.2", "--robots", "2", "--out", str(out)]
    code, _, err = run_cli([*argv, "--quiet", "--record", str(tmp_path / "tb3.mcap")], capsys)
    assert code == 0, err
    grid_map = load_map(f"{yaml}#cell_size=0.2")
    rows = grid_map.free.shape[0]
    result, events = load_run(out)
    topics, _ = read_mcap(tmp_path / "tb3.mcap")
    grid = topics["/coverage"][-1][1]
    assert grid["pose"]["position"] == {"x": -10.0, "y": -10.0, "z": 0.0}
    assert grid["cell_size"] == {"x": 0.2, "y": 0.2}
    state = grid_fields(grid)[..., GRID_FIELDS.index("state")]
    assert ((state == UNKNOWN) == grid_map.unknown).all() and grid_map.unknown.any()
    assert int((state == COVERED).sum()) == result["covered_cells"]
    for robot, path in paths_of(result, events).items():  # in metres, from the map's origin
        cells = []
        for _t, msg in topics[f"/robots/{robot}/pose"]:
            p = msg["pose"]["position"]
            cell = (rows - 1 - round((p["y"] + 10) / 0.2 - 0.5), round((p["x"] + 10) / 0.2 - 0.5))
            assert p["x"] == pytest.approx(-10 + (cell[1] + 0.5) * 0.2)
            if not cells or cells[-1] != cell:
                cells.append(cell)
        assert cells == path


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_run_record_holds_the_moves_of_a_team_over_zenoh(tmp_path: Path) -> None:
    out = tmp_path / "run"
    record = tmp_path / "run.mcap"
    argv = [
        sys.executable, "-m", "deploy.cli", "run", "--map", "fig6", "--robots", "4",
        "--timeout", "120", "--quiet", "--out", str(out), "--record", str(record),
    ]  # fmt: skip
    proc = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=170,
        stdin=subprocess.DEVNULL,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert proc.returncode == 0, proc.stderr
    result, events = load_run(out)
    assert result["coverage"] == 1.0 and result["mode"] == "lockstep"
    topics, kinds = read_mcap(record)
    assert kinds["/coverage"] == ("foxglove.Grid", "jsonschema")
    rows = load_map("fig6").free.shape[0]
    for robot, path in paths_of(result, events).items():
        assert pose_cells(topics[f"/robots/{robot}/pose"], rows) == path
    state = grid_fields(topics["/coverage"][-1][1])[..., GRID_FIELDS.index("state")]
    assert int((state == COVERED).sum()) == result["covered_cells"] == 614
    assert export_run(out, tmp_path / "again.mcap").path.read_bytes() == record.read_bytes()

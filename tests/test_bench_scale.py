"""`sweepteam bench sim --scale`: the table is measured in pieces and printed whole."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy import bench_sim
from deploy.bench import format_bench_table


@pytest.fixture
def small_scale(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bench_sim, "SCALE_SIZES", (12, 16))
    monkeypatch.setattr(bench_sim, "SCALE_TEAMS", (1, 2))
    monkeypatch.setattr(bench_sim, "SCALE_NEAR_TEAMS", ())
    monkeypatch.setattr(bench_sim, "SCALE_SHARED_TEAMS", ())
    monkeypatch.setattr(bench_sim, "SCALE_MAPS", ("fig6",))


def test_scale_cases_are_measured_in_pieces_and_reused(small_scale: None, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    first = bench_sim.run_scale_bench(seed=0, progress=False, cache=cache, only=("16x1",))
    assert [(r["size"], r["robots"]) for r in first["cases"]] == [(16, 1)]
    assert first["cases"][0]["complete"] and first["cases"][0]["coverage"] == 1.0
    assert "12x1-seed0" in first["missing"] and "fig6x2-seed0" in first["missing"]
    kept = json.loads((cache / "16x1-seed0.json").read_text())
    whole = bench_sim.run_scale_bench(seed=0, progress=False, cache=cache)
    assert whole["missing"] == []
    names = [(r["map"] or r["size"], r["robots"]) for r in whole["cases"]]
    assert names == [(12, 1), (16, 1), (12, 2), (16, 2), ("fig6", 1), ("fig6", 2)]
    assert whole["cases"][1] == kept  # read back, not run again
    assert all(r["coverage"] == 1.0 for r in whole["cases"])
    for n in ("1", "2"):
        exponent = whole["growth_exponent"][n]
        assert exponent["points"] == 2 and isinstance(exponent["wall_vs_cells"], float)
    table = format_bench_table(
        {"seed": 0, "quick": False, "machine": {"cpus": 2, "load_avg_1m": 0}, "sim_scale": whole}
    )
    assert "simulation scale to completion" in table and "growth exponent" in table
    assert "fig6" in table and "not measured yet" not in table


def test_the_near_series_is_its_own_row_and_exponent(
    small_scale: None, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(bench_sim, "SCALE_NEAR_TEAMS", (2,))
    cache = tmp_path / "cache"
    doc = bench_sim.run_scale_bench(
        seed=0, progress=False, cache=cache, only=("12x2near", "16x2near")
    )
    assert [(r["size"], r["robots"], r["exchange"]) for r in doc["cases"]] == [
        (12, 2, "near"),
        (16, 2, "near"),
    ]
    assert all(r["complete"] and r["collisions"] == 0 for r in doc["cases"])
    assert (cache / "16x2near-seed0.json").is_file() and "16x2-seed0" in doc["missing"]
    assert doc["growth_exponent"]["2 near"]["points"] == 2
    assert doc["growth_exponent"]["2"]["points"] == 0  # the all-to-all rows are not these
    table = "\n".join(bench_sim.format_scale_table(doc))
    assert "2 robots (near exchange), sizes [12, 16]" in table


def test_the_shared_series_runs_the_same_team_in_two_processes(
    small_scale: None, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(bench_sim, "SCALE_NEAR_TEAMS", (3,))
    monkeypatch.setattr(bench_sim, "SCALE_SHARED_TEAMS", (3,))
    doc = bench_sim.run_scale_bench(
        seed=0,
        workers=2,  # the shared case runs alone all the same
        progress=False,
        cache=tmp_path / "cache",
        only=("16x3near", "16x3nearw2"),
    )
    one, two = doc["cases"]
    assert (one["procs"], two["procs"]) == (1, 2)
    assert two["complete"] and two["collisions"] == 0
    for field in ("ticks", "makespan", "coverage", "overlap", "messages"):
        assert one[field] == two[field], field  # the same run
    assert two["cpu_s"] > 0 and two["peak_rss_mb"] > one["peak_rss_mb"]  # the worker's too
    assert 0 < two["workers_cpu_s"] < two["cpu_s"] and one["workers_cpu_s"] == 0
    assert (tmp_path / "cache" / "16x3nearw2-seed0.json").is_file()
    table = "\n".join(bench_sim.format_scale_table(doc))
    assert "3 robots (near exchange) in 2 processes, sizes [16]" in table
    main, workers = bench_sim._busy(two).rstrip("%").split("/")
    assert int(main) > 0 and int(workers) > 0 and bench_sim._busy(one) == "-"


def test_rows_cached_before_the_exchange_column_are_all_to_all(tmp_path: Path) -> None:
    row = {"size": 16, "map": "", "robots": 2, "seed": 0}  # what an older cache holds
    assert bench_sim._same(row, bench_sim.SimCase(robots=2, size=16))
    assert not bench_sim._same(row, bench_sim.SimCase(robots=2, size=16, exchange="near"))
    assert not bench_sim._same(row, bench_sim.SimCase(robots=2, size=16, procs=2))


def test_scale_case_names_are_what_cases_takes() -> None:
    names = bench_sim.scale_case_names()
    assert "1024x4" in names and "1024x64" in names and "office1024x64" in names
    assert "cave1024x4" in names and "128x4" in names
    assert "1024x64near" in names and "cave1024x64near" in names and "1024x4near" not in names
    assert "1024x64nearw2" in names and "office1024x64nearw2" in names

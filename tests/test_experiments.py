"""`sweepteam experiment paper|sweep` and `sweepteam bench --quick`: the files are there and the
figures in them are sane (not how fast anything is)."""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from deploy.bench_sim import fit_exponent, make_pillar_floor
from deploy.cli import main
from deploy.experiment_sweep import SweepConfig, check_sweep, known_strategies, parse_list
from deploy.experiments import ExperimentError, balance_of
from sim_world.maps import is_connected
from sim_world.plots import LinePanel, LineSeries, render_grouped_bars, render_line_panels

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    assert path.read_bytes()[:8] == PNG_MAGIC, f"{path} is not a PNG"
    with Image.open(path) as im:
        return im.size


# --- experiment paper ---------------------------------------------------------------------------


def test_paper_writes_the_side_by_side_table_and_three_figures(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    assert main(["experiment", "paper", "--out", str(out), "--quiet"]) == 0

    md = (out / "paper.md").read_text()
    for number in ("383.91", "416.63", "192.59", "177.16", "194.12", "193.10"):
        assert number in md, f"the paper's {number} is missing from paper.md"
    for png in ("fig5.png", "fig6.png", "fig7.png"):
        assert f"]({png})" in md, f"paper.md does not embed {png}"
        width, height = _png_size(out / png)
        assert width > 400 and height > 250
    assert "Do the paper's claims hold" in md and "mu(s) > 1" in md

    doc = json.loads((out / "paper.json").read_text())
    assert doc["seed"] == 0 and doc["fig7_seeds"] == list(range(10))
    assert len(doc["fig7"]) == 11 and doc["fig7"][-1]["placement"] == "corners"
    assert [r["seed"] for r in doc["fig7"][:10]] == list(range(10))
    assert all(r["placement"] == "random" for r in doc["fig7"][:10])
    claims = doc["claims"]
    assert claims["complete"]["holds"] is True  # the algorithm is complete on these maps
    assert 1 <= claims["corners_minimum"]["rank"] <= 11
    assert claims["corners_minimum"]["holds"] == (claims["corners_minimum"]["rank"] == 1)
    assert doc["fig6_strict"]["corner_rule"] == "strict"
    assert doc["fig6_strict"]["coverage"] == 1.0
    for key in ("fig5", "fig6"):
        fig = doc[key]
        assert fig["total_path_length"] == pytest.approx(sum(fig["path_lengths"]), abs=1e-3)
        assert fig["overlap"] == pytest.approx(
            fig["total_path_length"] / fig["lower_bound"], abs=1e-3
        )
        assert fig["balance"] >= 1.0
    assert len(doc["fig5"]["path_lengths"]) == 2 and len(doc["fig6"]["path_lengths"]) == 4

    for run in ("fig5", "fig6", "fig6-strict", "fig7/seed0", "fig7/seed9"):
        result = json.loads((out / run / "result.json").read_text())
        assert "seed" in result and result["coverage"] == 1.0
    assert json.loads((out / "fig7/seed7/result.json").read_text())["seed"] == 7


# --- experiment sweep ---------------------------------------------------------------------------


def test_sweep_writes_one_row_per_run_and_the_plots(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    argv = [
        "experiment",
        "sweep",
        "--maps",
        "fig6",
        "--robots",
        "1,2",
        "--seeds",
        "2",
        "--strategies",
        "paper",
        "--out",
        str(out),
        "--quiet",
        "--workers",
        "1",
    ]  # in-process: four tiny runs; the paper test covers the pool
    assert main(argv) == 0

    with (out / "runs.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4
    assert [(r["robots"], r["seed"]) for r in rows] == [
        ("1", "0"),
        ("1", "1"),
        ("2", "0"),
        ("2", "1"),
    ]
    assert [r["placement"] for r in rows] == ["corners", "random"] * 2
    for r in rows:
        assert r["map"] == "fig6" and r["strategy"] == "paper"
        assert float(r["coverage"]) == 1.0 and int(r["collisions"]) == 0
        ideal = float(r["ideal_makespan"])
        assert float(r["makespan_ratio"]) == pytest.approx(int(r["makespan"]) / ideal, rel=1e-3)
        assert float(r["overlap"]) >= 1.0 and float(r["makespan_ratio"]) >= 1.0
        assert float(r["balance"]) >= 1.0 and int(r["fallbacks"]) >= 0
    assert float(rows[0]["ideal_makespan"]) == pytest.approx(
        2 * float(rows[2]["ideal_makespan"]), rel=0.01
    )
    width, _ = _png_size(out / "sweep_fig6.png")
    assert width > 600
    summary = (out / "summary.md").read_text()
    assert "](sweep_fig6.png)" in summary and "± " in summary
    assert json.loads((out / "sweep.json").read_text())["seeds"] == 2


def test_sweep_rejects_an_unknown_strategy_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        "experiment",
        "sweep",
        "--maps",
        "fig6",
        "--strategies",
        "paper,bogus",
        "--out",
        str(tmp_path / "x"),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "bogus" in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_sweep_strategies_default_to_the_planners() -> None:
    from agents import strategies

    assert known_strategies() == strategies.STRATEGIES
    assert [strategies.strategy_named(s).name for s in known_strategies()] == list(
        known_strategies()
    )
    check_sweep(SweepConfig(maps=("fig6",), robots=(1,), seeds=1, strategies=known_strategies()))
    with pytest.raises(ExperimentError, match="--seeds"):
        check_sweep(SweepConfig(maps=("fig6",), robots=(1,), seeds=0, strategies=("paper",)))
    with pytest.raises(ExperimentError, match="no such"):
        check_sweep(SweepConfig(maps=("nowhere",), robots=(1,), seeds=1, strategies=("paper",)))
    with pytest.raises(ExperimentError, match="integer"):
        parse_list("1,two", "--robots", int)


def test_balance_is_max_over_min() -> None:
    assert balance_of([383.91, 416.63]) == pytest.approx(1.0852, abs=1e-4)
    assert balance_of([5.0, 5.0]) == 1.0
    assert math.isinf(balance_of([0.0, 3.0]))


# --- plots --------------------------------------------------------------------------------------


def test_plots_draw_bars_and_line_panels(tmp_path: Path) -> None:
    render_grouped_bars(
        tmp_path / "bars.png",
        ["1", "2", "corners"],
        [[1, 2], [2, 3], [3, 1]],
        bar_labels=["R1", "R2"],
        colors=[(0.1, 0.2, 0.7), (0.9, 0.5, 0.1)],
        title="t",
        reference=1.5,
        reference_label="bound",
        highlight=[2],
        group_notes=["3", "5", "4"],
    )
    series = [
        LineSeries(
            label="a", x=[1, 2, 4], y=[1.1, 1.2, 1.3], lo=[1.0, 1.1, 1.2], hi=[1.2, 1.3, 1.4]
        )
    ]
    render_line_panels(
        tmp_path / "lines.png",
        [
            LinePanel(
                title="p",
                xlabel="n",
                ylabel="y",
                series=series,
                reference=1.0,
                reference_label="bound",
                log2_x=True,
            )
        ]
        * 2,
        title="two panels",
        note="a note",
    )
    assert _png_size(tmp_path / "bars.png")[0] > 300
    assert _png_size(tmp_path / "lines.png")[0] > 600
    with pytest.raises(ValueError):
        render_grouped_bars(
            tmp_path / "bad.png", ["1"], [[1, 2, 3]], bar_labels=["R1"], colors=[(0, 0, 0)]
        )


# --- bench --------------------------------------------------------------------------------------


def test_pillar_floors_are_connected_and_seeded() -> None:
    a, b = make_pillar_floor(64, 3), make_pillar_floor(64, 3)
    assert np.array_equal(a, b) and not np.array_equal(a, make_pillar_floor(64, 4))
    assert is_connected(a) and 0.9 < a[1:-1, 1:-1].mean() < 1.0


def test_fit_exponent_recovers_a_power_law() -> None:
    xs = [10.0, 100.0, 1000.0]
    assert fit_exponent(xs, [3 * x**1.5 for x in xs]) == pytest.approx(1.5, abs=1e-3)
    assert fit_exponent([10.0], [1.0]) is None


@pytest.mark.integration
def test_bench_quick_writes_every_section(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", "--quick", "--out", str(tmp_path), "--quiet"]) == 0
    table = capsys.readouterr().out
    for heading in ("== planner ==", "== simulation scale", "== bus", "== exchange =="):
        assert heading in table

    doc = json.loads((tmp_path / "bench.json").read_text())
    assert doc["quick"] is True and doc["sections"] == ["planner", "sim", "bus", "exchange"]
    (row,) = doc["exchange"]["rows"]  # fig6 x4, all-to-all and near
    for exchange in ("all", "near"):
        assert row[exchange]["coverage"] == 1.0 and row[exchange]["collisions"] == 0
    assert row["overlap_ratio"] == pytest.approx(
        row["near"]["overlap"] / row["all"]["overlap"], 1e-3
    )

    entries = doc["planner"]["entries"]
    assert entries and all("speedup_vs_single_goal" in e for e in entries)
    ran = [e for e in entries if e["speedup_vs_naive"] is not None]
    assert ran, "the naive baseline ran on no case"
    assert all(e["speedup_vs_naive"] > 1 for e in ran)
    assert all(e["naive_same_result"] for e in ran)

    sim = doc["sim"]
    assert len(sim["cases"]) >= 3
    for case in sim["cases"]:
        assert case["coverage"] == 1.0 and case["collisions"] == 0
        assert case["wall_s"] > 0 and case["cpu_s"] >= 0 and case["peak_rss_mb"] > 10
    assert isinstance(sim["growth_exponent"]["wall_vs_cells"], float)
    assert isinstance(sim["growth_exponent"]["wall_vs_cells_top"], float)
    assert any(c.get("speedup_vs_1_robot") for c in sim["cases"])
    assert sim["skipped"]

    (bus,) = doc["bus"]["cases"]
    assert bus["robots"] == 2 and bus["map"] == "fig6"
    assert bus["ticks"] > 0 and bus["ticks_per_s"] > 0 and bus["sim_ticks_per_s"] > 0
    assert bus["bus_vs_sim_ticks_per_s"] > 0 and bus["messages_per_s"] > 0
    assert bus["messages_per_tick_per_robot"] > 0
    sense = bus["sense"]
    assert sense["answered"] > 0 and 0 < sense["p50_ms"] <= sense["p99_ms"]
    wire = sense["wire"]  # lockstep: per tick, each robot publishes a reserve and a pose
    assert wire["sent_per_tick_per_robot"]["reserve"] >= 0.9, wire
    for kind in ("reserve", "pose"):
        assert 0.9 <= wire["sent_per_tick_per_robot"][kind] <= 1.2, wire
    assert 1.9 <= wire["received_per_tick_per_robot"] <= 2.4, wire  # the tick, 1 peer's reserve
    assert bus["robot_rss_mb"] > 10 and bus["team_rss_mb"] >= bus["robot_rss_mb"]
    cpu = bus["cpu"]  # a short quick run may leave too few samples on a slow machine
    if cpu is not None:
        assert 0 < cpu["cores_busy"] <= os.cpu_count()
        assert set(cpu["ms_per_tick_by_role"]) == {"robots", "router", "world", "monitor"}
        assert cpu["ms_per_tick"] == pytest.approx(sum(cpu["ms_per_tick_by_role"].values()), 0.01)

"""The ahead-of-time kernels are the just-in-time ones: same answers, and no numba in a robot."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from agents.core import _grid_kernels, _theta_kernels, kernels
from agents.core.grid import CoverageModel
from deploy.kernels_build import build, ensure_bytecode


@pytest.fixture(scope="module")
def compiled():
    module = kernels._load_compiled()
    if module is None:  # the session fixture builds it; a machine without a compiler fails here
        pytest.fail(f"no compiled kernels in {kernels.kernel_dir()}")
    return module


def _random_grid(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    return rng.random((rows, cols)) > rng.uniform(0.1, 0.4)


def test_theta_star_search_gives_the_same_plan(compiled) -> None:
    rng = np.random.default_rng(7)
    for _ in range(60):
        rows, cols = int(rng.integers(3, 40)), int(rng.integers(3, 40))
        grid = _random_grid(rng, rows, cols)
        free = np.flatnonzero(grid)
        if free.size < 2:
            continue
        start = int(rng.choice(free))
        goals = rng.choice(free, size=min(free.size, int(rng.integers(1, 12))), replace=False)
        n = rows * cols
        answers = []
        for search in (compiled.theta_star_search, _theta_kernels.theta_star_search):
            scratch = [np.zeros(n, np.int32), np.zeros(n, np.int32)]
            floats = [np.zeros(n, np.float64), np.zeros(n, np.float64)]
            ints = [np.zeros(n, np.int64), np.zeros(n, np.int64)]
            found, expanded, path, cost = search(
                grid.reshape(-1),
                rows,
                cols,
                start,
                goals.astype(np.int64),
                *scratch,
                1,
                *floats,
                *ints,
                int(rng.integers(0, 3)) * n,
            )
            answers.append((int(found), int(expanded), path.tolist(), float(cost)))
        assert answers[0] == answers[1]


def test_grid_kernels_give_the_same_answers(compiled) -> None:
    rng = np.random.default_rng(11)
    for _ in range(40):
        rows, cols = int(rng.integers(2, 30)), int(rng.integers(2, 30))
        grid = _random_grid(rng, rows, cols)
        flat = grid.reshape(-1)
        for _ in range(20):
            r0, r1 = rng.integers(0, rows, 2)
            c0, c1 = rng.integers(0, cols, 2)
            args = (flat, cols, int(r0), int(c0), int(r1), int(c1))
            assert compiled.has_line_of_sight_flat(*args) == _grid_kernels.has_line_of_sight_flat(
                *args
            )
        state = rng.integers(0, 3, (rows, cols)).astype(np.uint8)
        for _ in range(10):
            r, c = int(rng.integers(0, rows)), int(rng.integers(0, cols))
            args = (state, r, c, 1, int(rng.integers(2, 50)))
            assert compiled.cut_kernel(*args) == _grid_kernels.cut_kernel(*args)
        labels = [np.full(grid.size, -1, np.int64) for _ in range(2)]
        stacks = [np.empty(grid.size, np.int64) for _ in range(2)]
        counts = [
            compiled.label_kernel(grid, labels[0], stacks[0]),
            _grid_kernels.label_kernel(grid, labels[1], stacks[1]),
        ]
        assert counts[0] == counts[1]
        assert labels[0].tolist() == labels[1].tolist()
        cells = rng.integers(-1, max(rows, cols) + 1, 2 * int(rng.integers(0, 40)))
        obstacles = rng.integers(-1, max(rows, cols) + 1, 2 * int(rng.integers(0, 20)))
        owner = rng.integers(0, max(len(cells) // 2, 1), len(obstacles) // 2)
        skip = np.unique(rng.integers(0, max(len(cells) // 2, 1), int(rng.integers(0, 4))))
        outcomes = []
        for kernel in (compiled.mark_many_kernel, _grid_kernels.mark_many_kernel):
            model = CoverageModel((rows, cols))
            joined = np.zeros(len(cells) // 2, np.int64)
            changed = np.zeros((len(cells) + len(obstacles)) // 2, np.int64)
            counts_ = kernel(
                *model._flat, model._front_view, rows, cols, cells, obstacles, owner, skip,
                joined, changed,
            )  # fmt: skip
            outcomes.append((counts_, model.padded.tolist(), model._front_view.tolist(),
                             joined.tolist(), changed.tolist()))  # fmt: skip
        assert outcomes[0] == outcomes[1]
        pad = np.pad(state, 1, constant_values=2).reshape(-1)
        some = np.unique(rng.integers(0, rows * cols, int(rng.integers(0, 30))))
        touched = rng.integers(0, rows * cols, int(rng.integers(0, 12)))
        member = rng.integers(0, 2, rows * cols).astype(np.uint8)
        for strict in (False, True):
            same = (
                (
                    k.corners_among_kernel(pad, cols, some, strict),
                    k.corners_update_kernel(pad, rows, cols, touched, some, strict),
                    k.frontier_update_kernel(member, some, touched, strict),
                    k.drop_kernel(some, touched),
                )
                for k in (compiled, _grid_kernels)
            )
            assert [a.tolist() for a in next(same)] == [a.tolist() for a in next(same)]


def _robot_imports(env_extra: dict[str, str]) -> str:
    code = (
        "import sys, agents.robot_node; from agents.core import kernels;"
        " print(kernels.BACKEND, 'numba' in sys.modules)"
    )
    env = {**os.environ, **env_extra}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_a_robot_process_never_imports_numba(compiled) -> None:
    assert _robot_imports({}) == "aot False"
    assert _robot_imports({"SWEEPTEAM_KERNELS": "jit"}) == "jit True"


def test_a_missing_module_falls_back_to_numba(tmp_path) -> None:
    assert _robot_imports({"SWEEPTEAM_KERNEL_DIR": str(tmp_path / "empty")}) == "jit True"


def test_build_is_idempotent_and_reports_the_module(compiled) -> None:
    assert build() == kernels.compiled_path()
    done = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "kernels"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"compiled ahead of time: {kernels.compiled_path()}"


@pytest.mark.parametrize("writes", [False, True])
def test_bytecode_is_compiled_once_where_python_writes_none(
    tmp_path, monkeypatch: pytest.MonkeyPatch, writes: bool
) -> None:
    """Under PYTHONDONTWRITEBYTECODE every process of a team would compile our modules again:
    the launcher compiles them once; where Python writes bytecode itself it leaves that to it."""
    package = tmp_path / "pkg" / "sub"
    package.mkdir(parents=True)
    (package / "mod.py").write_text("X = 1\n")
    monkeypatch.setattr(sys, "dont_write_bytecode", not writes)
    ensure_bytecode(tmp_path, ("pkg", "missing"))
    compiled = list(tmp_path.rglob("*.pyc"))
    assert [p.name.split(".")[0] for p in compiled] == ([] if writes else ["mod"])

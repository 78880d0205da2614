"""The pure layers stay pure (docs/design.md section 2).

Every module of `agents/core/` and the robot's protocol (`agents/protocol.py`, with its planner),
and everything of the project they import (transitively), must not import zenoh, asyncio,
msgpack, time, random, socket or tqdm (the terminal's progress bar): the robot's core takes time
and randomness as parameters and never does I/O. numpy and numba are allowed.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = frozenset({"zenoh", "asyncio", "msgpack", "time", "random", "socket", "tqdm"})
PROJECT_PACKAGES = frozenset({"agents", "bus", "sim_world", "deploy"})
# What the pure modules may reach inside the project (docs/design.md section 2).
# bus.zones: the near exchange's zones and reach, pure geometry (stdlib only)
PURE_PROJECT_IMPORTS = ("agents", "bus.schemas", "bus.options", "bus.plausibility", "bus.zones")


def _module_file(root: Path, module: str) -> Path | None:
    base = root.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports_of(root: Path, path: Path) -> set[str]:
    """Absolute names of every module `path` imports, anywhere in the file (functions and
    TYPE_CHECKING blocks too), including `importlib.import_module("x")` / `__import__("x")`."""
    module = _module_name(root, path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".") if package else []
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.add(base)
            # `from agents.core import grid` imports the submodule agents.core.grid
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if _module_file(root, sub) is not None:
                    found.add(sub)
        elif isinstance(node, ast.Call):
            func = node.func
            name = (
                func.id
                if isinstance(func, ast.Name)
                else func.attr
                if isinstance(func, ast.Attribute)
                else ""
            )
            if name in ("import_module", "__import__") and node.args:
                arg = node.args[0]
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    found.add(arg.value)
    return {name for name in found if name}


def _parents(module: str) -> list[str]:
    """`a.b.c` -> [a, a.b, a.b.c]: importing a submodule runs every package __init__ too."""
    parts = module.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def walk_imports(root: Path, entry_modules: list[str]) -> dict[str, set[str]]:
    """module -> the modules it imports, for every project module reachable from the entries."""
    graph: dict[str, set[str]] = {}
    todo = [m for entry in entry_modules for m in _parents(entry)]
    while todo:
        module = todo.pop()
        if module in graph:
            continue
        path = _module_file(root, module)
        if path is None:
            graph[module] = set()
            continue
        graph[module] = _imports_of(root, path)
        for imported in graph[module]:
            if imported.split(".")[0] in PROJECT_PACKAGES:
                todo.extend(p for p in _parents(imported) if p not in graph)
    return graph


def forbidden_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{module} imports {imported}"
        for module, imports in graph.items()
        for imported in imports
        if imported.split(".")[0] in FORBIDDEN
    )


def pure_entry_modules() -> list[str]:
    core = sorted((ROOT / "agents" / "core").glob("*.py"))
    return [_module_name(ROOT, p) for p in core] + ["agents.protocol"]


def test_the_walk_sees_every_pure_module() -> None:
    graph = walk_imports(ROOT, pure_entry_modules())
    for name in ("agents.core.grid", "agents.core.theta_star", "agents.planner", "bus.schemas"):
        assert name in graph
    assert "agents.core.grid" in graph["agents.planner"]
    assert "numpy" in graph["agents.core.grid"]


def test_pure_modules_import_no_io_clock_or_randomness() -> None:
    graph = walk_imports(ROOT, pure_entry_modules())
    assert forbidden_imports(graph) == []


def test_pure_modules_reach_only_agents_and_bus_schemas_in_the_project() -> None:
    graph = walk_imports(ROOT, pure_entry_modules())
    outside = sorted(
        f"{module} imports {imported}"
        for module, imports in graph.items()
        for imported in imports
        if imported.split(".")[0] in PROJECT_PACKAGES
        and not any(imported == p or imported.startswith(p + ".") for p in PURE_PROJECT_IMPORTS)
        and imported != "bus"  # the package __init__ of bus.schemas
    )
    assert outside == []


def test_core_uses_only_stdlib_numpy_numba_and_itself() -> None:
    core = [m for m in pure_entry_modules() if m.startswith("agents.core")]
    graph = walk_imports(ROOT, core)
    allowed_third_party = {"numpy", "numba"}
    bad = sorted(
        f"{module} imports {imported}"
        for module, imports in graph.items()
        if module.startswith("agents.core")
        for imported in imports
        if not (
            imported.split(".")[0] in sys.stdlib_module_names
            or imported.split(".")[0] in allowed_third_party
            or imported == "agents"
            or imported.startswith("agents.core")
            or imported == "__future__"
        )
    )
    assert bad == []


WALKER_TREE = {
    "agents/__init__.py": "",
    "agents/core/__init__.py": "",
    "agents/core/pure.py": "from __future__ import annotations\n"
    "from . import helper\nimport numpy\n",
    "agents/core/helper.py": "def f():\n    from agents.core.deep import g\n    return g\n",
    "agents/core/deep.py": "import importlib\n"
    "clock = importlib.import_module('time')\nimport json\n",
    "agents/core/clean.py": "import math\n",
}


def test_the_walker_catches_a_transitive_import_inside_a_function(tmp_path: Path) -> None:
    for rel, text in WALKER_TREE.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(textwrap.dedent(text))
    graph = walk_imports(tmp_path, ["agents.core.pure"])
    assert forbidden_imports(graph) == ["agents.core.deep imports time"]
    assert forbidden_imports(walk_imports(tmp_path, ["agents.core.clean"])) == []


# The subprocess check sees what really gets loaded. numba itself imports `random` and `socket`
# (and the interpreter loads `time` at startup), so for those three only the AST walk above is
# decisive; here zenoh, asyncio and msgpack must not be loaded at all, and no forbidden module
# may appear that numpy + numba did not already load themselves.
_PROBE = textwrap.dedent(
    """
    import json, sys
    at_start = set(sys.modules)
    import numpy, numba
    baseline = set(sys.modules)
    import agents.protocol
    after = set(sys.modules)
    seen = {"start": at_start, "baseline": baseline, "after": after}
    print(json.dumps({k: sorted(v) for k, v in seen.items()}))
    """
)


@pytest.fixture(scope="module")
def loaded_modules() -> dict[str, set[str]]:
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return {k: set(v) for k, v in json.loads(proc.stdout.strip().splitlines()[-1]).items()}


def _top(names: set[str]) -> set[str]:
    return {n.split(".")[0] for n in names}


@pytest.mark.parametrize("name", ["zenoh", "asyncio", "msgpack", "tqdm"])
def test_importing_the_robot_protocol_loads_no_transport(
    loaded_modules: dict[str, set[str]], name: str
) -> None:
    assert name not in _top(loaded_modules["start"]), "loaded before the probe ran"
    assert name not in _top(loaded_modules["after"])


def test_importing_the_robot_protocol_loads_nothing_forbidden_beyond_numpy_and_numba(
    loaded_modules: dict[str, set[str]],
) -> None:
    new = _top(loaded_modules["after"] - loaded_modules["baseline"])
    assert "agents" in new  # the probe did import the protocol
    assert new & FORBIDDEN == set()


# -- layers and where I/O may live (docs/design.md, "Layers") --------------------------------

# bus <- agents <- sim_world <- deploy: a layer imports only the layers before it.
LAYER_MAY_NOT_IMPORT = {
    "bus": {"agents", "sim_world", "deploy"},
    "agents": {"sim_world", "deploy"},
    "sim_world": {"deploy"},
}
IO_MODULES = frozenset({"asyncio", "zenoh", "time", "random", "tqdm"})
# The process shells (sockets, timers, signals, the terminal) and the transport; `deploy` too.
IO_ALLOWED = frozenset(
    {
        "agents.robot_node",
        "sim_world.world_node",
        "sim_world.monitor_node",
        "sim_world.progress",  # the terminal progress line the shells and commands draw
        "bus.process",
        "bus.router",
        "bus.transport",
        "bus.zenoh_transport",
        "bus.inproc",
        "bus.chaos",
    }
)


def _project_modules() -> list[tuple[str, Path]]:
    out = []
    for package in ("agents", "bus", "sim_world", "deploy"):
        for path in sorted((ROOT / package).rglob("*.py")):
            out.append((_module_name(ROOT, path), path))
    return out


def test_every_layer_imports_only_the_layers_below_it() -> None:
    bad = sorted(
        f"{module} imports {imported}"
        for module, path in _project_modules()
        for imported in _imports_of(ROOT, path)
        if imported.split(".")[0] in LAYER_MAY_NOT_IMPORT.get(module.split(".")[0], set())
    )
    assert bad == []


def test_asyncio_zenoh_time_random_and_tqdm_only_in_shells_transport_and_deploy() -> None:
    bad = sorted(
        f"{module} imports {imported}"
        for module, path in _project_modules()
        if not module.startswith("deploy") and module not in IO_ALLOWED
        for imported in _imports_of(ROOT, path)
        if imported.split(".")[0] in IO_MODULES
    )
    assert bad == []

"""The compiled kernels of the planner and the brain, ahead-of-time compiled when available.

The kernels are written once, for numba (_theta_kernels.py, _grid_kernels.py). `sweepteam
kernels --build` compiles them ahead of time into one extension module that needs only numpy,
so a process that plans (a robot) never imports numba and its LLVM (docs/performance.md, "A
robot's memory"). Without that module the same functions are compiled just in time, as before:
both are the same code through the same compiler, so results do not depend on which one runs.

Loading compiled code is this module's only I/O, like an import; `SWEEPTEAM_KERNELS=jit` forces
the just-in-time kernels and `SWEEPTEAM_KERNEL_DIR` says where the compiled module lives.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.metadata
import importlib.util
import os
import platform
import sys
from pathlib import Path

# Exported name -> (source module, function, numba signature). The signatures fix the dtypes
# and layouts the callers pass (flat C-order arrays, int64 scalars).
SIGNATURES: dict[str, tuple[str, str, str]] = {
    "theta_star_search": (
        "_theta_kernels",
        "theta_star_search",
        "Tuple((i8, i8, i8[::1], f8))(b1[::1], i8, i8, i8, i8[::1], i4[::1], i4[::1], i8,"
        " f8[::1], f8[::1], i8[::1], i8[::1], i8)",
    ),
    "goal_distance_transform": (
        "_theta_kernels",
        "goal_distance_transform",
        "void(i8, i8, i8[::1], i8[::1], i8[::1])",
    ),
    "has_line_of_sight_flat": (
        "_grid_kernels",
        "has_line_of_sight_flat",
        "b1(b1[::1], i8, i8, i8, i8, i8)",
    ),
    "cut_kernel": ("_grid_kernels", "cut_kernel", "b1(u1[:, ::1], i8, i8, i8, i8)"),
    "label_kernel": ("_grid_kernels", "label_kernel", "i8(b1[:, ::1], i8[::1], i8[::1])"),
    "mark_many_kernel": (
        "_grid_kernels",
        "mark_many_kernel",
        "Tuple((i8, i8, i8, b1))(u1[::1], u1[::1], u1[::1], u1[::1], i8, i8, i8[::1], i8[::1],"
        " i8[::1], i8[::1], i8[::1], i8[::1])",
    ),
    "corners_among_kernel": (
        "_grid_kernels",
        "corners_among_kernel",
        "i8[::1](u1[::1], i8, i8[::1], b1)",
    ),
    "corners_update_kernel": (
        "_grid_kernels",
        "corners_update_kernel",
        "i8[::1](u1[::1], i8, i8, i8[::1], i8[::1], b1)",
    ),
    "frontier_update_kernel": (
        "_grid_kernels",
        "frontier_update_kernel",
        "i8[::1](u1[::1], i8[::1], i8[::1], b1)",
    ),
    "drop_kernel": ("_grid_kernels", "drop_kernel", "i8[::1](i8[::1], i8[::1])"),
}
_SOURCES = ("_theta_kernels.py", "_grid_kernels.py")


def kernel_key() -> str:
    """What the compiled module depends on: the kernels' source, their signatures, numba's and
    numpy's versions and the interpreter; a change in any gives another module."""
    digest = hashlib.sha256()
    here = Path(__file__).parent
    for name in _SOURCES:
        digest.update((here / name).read_bytes())
    digest.update(repr(sorted(SIGNATURES.items())).encode())
    for dist in ("numba", "numpy"):
        digest.update(importlib.metadata.version(dist).encode())
    digest.update(f"{sys.implementation.cache_tag} {platform.machine()}".encode())
    return digest.hexdigest()[:16]


def module_name() -> str:
    return f"_sweepteam_kernels_{kernel_key()}"


def kernel_dir() -> Path:
    """Where the compiled module is looked for and built."""
    configured = os.environ.get("SWEEPTEAM_KERNEL_DIR")
    if configured:
        return Path(configured)
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "sweepteam" / "kernels"


def compiled_path() -> Path | None:
    """The compiled module for this source and environment, if it has been built."""
    name = module_name()
    folder = kernel_dir()
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = folder / f"{name}{suffix}"
        if candidate.is_file():
            return candidate
    return None


def _load_compiled():
    path = compiled_path()
    if path is None:
        return None
    spec = importlib.util.spec_from_file_location(module_name(), path)
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ImportError:  # built for another numpy ABI or truncated: compile just in time
        return None
    return module


def _bind() -> str:
    module = None if os.environ.get("SWEEPTEAM_KERNELS") == "jit" else _load_compiled()
    if module is not None:
        for name in SIGNATURES:
            globals()[name] = getattr(module, name)
        return "aot"
    from agents.core import _grid_kernels, _theta_kernels  # imports numba

    sources = {"_theta_kernels": _theta_kernels, "_grid_kernels": _grid_kernels}
    for name, (source, function, _signature) in SIGNATURES.items():
        globals()[name] = getattr(sources[source], function)
    return "jit"


BACKEND = _bind()  # "aot": the compiled module; "jit": numba at run time

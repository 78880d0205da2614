"""`sweepteam kernels`: compile the planner's kernels ahead of time (agents/core/kernels.py).

Also the project's bytecode (`ensure_bytecode`), for processes that may not write it.

numba's ahead-of-time compiler turns the same numba functions into one extension module that
imports only numpy; robot processes then load it instead of numba and LLVM. The module is
written to a temporary name and renamed into place, so concurrent builds never leave a torn file.
"""

from __future__ import annotations

import compileall
import functools
import importlib
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

from agents.core import kernels


def build(folder: Path | None = None) -> Path:
    """Compile every kernel of kernels.SIGNATURES into `folder` (default kernels.kernel_dir());
    returns the module's path. Does nothing when it is already there."""
    folder = folder or kernels.kernel_dir()
    existing = kernels.compiled_path() if folder == kernels.kernel_dir() else None
    if existing is not None:
        return existing
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's deprecation notice: it is still the AOT path
        from numba.pycc import CC

    name = kernels.module_name()
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as scratch:
        cc = CC(name)
        cc.output_dir = scratch
        cc.verbose = False
        for exported, (source, function, signature) in kernels.SIGNATURES.items():
            module = importlib.import_module(f"agents.core.{source}")
            cc.export(exported, signature)(getattr(module, function).py_func)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        built = next(Path(scratch).glob(f"{name}*"))
        target = folder / built.name
        shutil.move(str(built), str(target))  # same file system: an atomic rename
    return target


def ensure_built(say=print) -> Path | None:
    """Build the compiled kernels once if they are missing; None (just-in-time kernels stay in
    use) when this machine cannot compile them, with the reason said in one line."""
    existing = kernels.compiled_path()
    if existing is not None:
        return existing
    say(f"compiling the planner's kernels once (about a minute) into {kernels.kernel_dir()}")
    started = time.monotonic()
    try:
        path = build()
    except Exception as exc:  # no C compiler, read-only cache: robots compile just in time
        say(
            f"could not compile the kernels ahead of time ({type(exc).__name__}: {exc});"
            " robots will compile them at run time"
        )
        return None
    say(f"kernels compiled in {time.monotonic() - started:.0f} s: {path}")
    return path


PACKAGES = ("agents", "bus", "sim_world", "deploy")


@functools.cache  # once per process: every team a process starts would check again
def ensure_bytecode(root: Path | None = None, packages: tuple[str, ...] = PACKAGES) -> None:
    """Where Python writes no bytecode (PYTHONDONTWRITEBYTECODE, as in some CI images) and the
    install is editable, every process of a team compiled our modules again at start: about
    0.2 s of CPU each. Compile them once here; up-to-date files are only checked (a stat each),
    and a folder we may not write is left as it is."""
    if not sys.dont_write_bytecode:
        return
    root = root or Path(kernels.__file__).resolve().parents[2]
    for package in packages:
        folder = root / package
        if folder.is_dir():
            compileall.compile_dir(folder, quiet=2, workers=1)

"""The `sweepteam` pytest plugin where users put it: a fresh directory with nothing of ours.

The README's "Testing your own team" file, copied from README.md itself (so the two cannot
drift), passes in an empty directory with no conftest, pyproject or pytest.ini; and an async
test of the plugin's fixtures runs exactly once whether pytest-asyncio runs it (auto mode, or a
marker in strict mode) or the plugin does (no configuration at all).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
# pytest-asyncio's own complaint in any project that does not set it; not the plugin's doing
LOOP_SCOPE_UNSET = 'The configuration option "asyncio_default_fixture_loop_scope" is unset.'


def readme_test_file() -> str:
    """The python block under the README's "Testing your own team", exactly."""
    text = README.read_text()
    start = text.index("\n## Testing your own team\n")
    end = text.find("\n## ", start + 1)
    blocks = re.findall(r"```python\n(.*?)```", text[start : end if end >= 0 else None], re.S)
    assert len(blocks) == 1, "one python block under Testing your own team"
    return blocks[0]


def run_pytest(project: Path, *args: str, timeout_s: float = 140) -> tuple[int, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args],
        cwd=project,
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    return done.returncode, done.stdout + done.stderr


def warnings_of_ours(report: str) -> list[str]:
    """Lines that speak of a warning, but pytest-asyncio's about its unset loop scope."""
    lines = report.splitlines()
    skip = set()
    for i, line in enumerate(lines):
        if LOOP_SCOPE_UNSET in line:  # its message and the lines pytest prints around it
            skip.update(range(max(i - 2, 0), min(i + 4, len(lines))))
    return [ln for i, ln in enumerate(lines) if "warning" in ln.lower() and i not in skip]


def _nothing_above_configures_pytest(project: Path) -> None:
    for folder in [project, *project.parents]:
        for name in ("pytest.ini", ".pytest.ini", "pyproject.toml", "tox.ini", "setup.cfg"):
            assert not (folder / name).exists(), folder / name
        assert not (folder / "conftest.py").exists(), folder / "conftest.py"


@pytest.mark.timeout(160)
def test_the_readmes_test_file_passes_in_an_empty_directory(tmp_path: Path) -> None:
    project = tmp_path / "user_project"
    project.mkdir()
    _nothing_above_configures_pytest(project)
    (project / "test_my_team.py").write_text(readme_test_file())
    assert [p.name for p in project.iterdir()] == ["test_my_team.py"]
    # pytest-timeout inside first, so a hung test still stops its team on the way out
    code, report = run_pytest(project, "-o", "timeout=110", "test_my_team.py")
    assert code == 0, report
    assert re.search(r"\b2 passed\b", report), report
    assert f"rootdir: {project}" in report and "configfile:" not in report, report
    assert warnings_of_ours(report) == [], report


TWO_TESTS = """
import asyncio
from pathlib import Path

{marker}
async def test_first(zenoh_router):
    await asyncio.sleep(0)
    with (Path(__file__).parent / "ran.txt").open("a") as fh:
        fh.write("first\\n")
    assert zenoh_router.endpoint.startswith("tcp/127.0.0.1:")

{marker}
async def test_second(zenoh_router):
    with (Path(__file__).parent / "ran.txt").open("a") as fh:
        fh.write("second\\n")
    assert zenoh_router.pid > 0
"""
ASYNCIO_SET = ("-o", "asyncio_default_fixture_loop_scope=function", "-W", "error")


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("marker", "args"),
    [
        pytest.param("", (), id="no configuration"),
        pytest.param("", ("-o", "asyncio_mode=auto", *ASYNCIO_SET), id="pytest-asyncio auto"),
        pytest.param(
            "@__import__('pytest').mark.asyncio",
            ("-o", "asyncio_mode=strict", *ASYNCIO_SET),
            id="pytest-asyncio strict, marked",
        ),
    ],
)
def test_an_async_test_of_the_fixtures_runs_exactly_once(
    tmp_path: Path, marker: str, args: tuple[str, ...]
) -> None:
    (tmp_path / "test_two.py").write_text(TWO_TESTS.format(marker=marker))
    code, report = run_pytest(tmp_path, "-q", *args, "test_two.py")
    assert code == 0, report
    assert re.search(r"\b2 passed\b", report), report
    assert (tmp_path / "ran.txt").read_text() == "first\nsecond\n"
    assert warnings_of_ours(report) == [], report

"""What every process shares (bus/process.py): its event loop and its --out check."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from bus.process import NodeError, check_out_dir, event_loop_factory


@pytest.mark.skipif(sys.platform == "win32", reason="uvloop is not installed on Windows")
def test_processes_run_on_uvloop_unless_asked_not_to(monkeypatch: pytest.MonkeyPatch) -> None:
    import uvloop

    monkeypatch.delenv("SWEEPTEAM_LOOP", raising=False)
    factory = event_loop_factory()
    assert factory is uvloop.new_event_loop
    with asyncio.Runner(loop_factory=factory) as runner:
        assert runner.run(asyncio.sleep(0, result="ran")) == "ran"
        assert isinstance(runner.get_loop(), uvloop.Loop)
    monkeypatch.setenv("SWEEPTEAM_LOOP", "asyncio")
    assert event_loop_factory() is None


def test_out_dir_check_names_what_is_in_the_way_and_creates_nothing(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(NodeError, match="a file is in the way"):
        check_out_dir(blocker)
    with pytest.raises(NodeError, match=r"file is a file"):
        check_out_dir(blocker / "a" / "b")
    check_out_dir(tmp_path / "new" / "deeper")
    assert not (tmp_path / "new").exists()

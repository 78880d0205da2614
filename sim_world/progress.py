"""The progress bar of long runs and commands (I/O shell: it writes to the terminal).

tqdm draws it: ``office x4:  62%|██████▏   | 4870/7854 cells [00:12<00:07, 401cells/s,
tick=512]``, with the elapsed time, the rate and the ETA. It is drawn only when the stream is a
terminal (or with ``enabled=True``), so pipes, logs and CI stay clean; forced on a stream that
is not a terminal, it writes a plain line every few seconds instead of redrawing one in place.
"""

from __future__ import annotations

import os
import sys
from types import TracebackType
from typing import Any, TextIO

from tqdm import tqdm

TERMINAL_REDRAW_S = 0.1  # at most ~10 redraws a second on a terminal
LOG_LINE_S = 5.0  # a line every 5 s at most when forced on a log or a pipe


class _Bar(tqdm):
    monitor_interval = 0  # no background thread: every redraw happens in `update`


class _LineStream:
    """A non-terminal stream for tqdm: each redraw becomes one line, without carriage returns
    or the padding that overwrites a longer line on a terminal."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self.encoding = getattr(stream, "encoding", None) or "utf-8"

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip(" ")
        if line.strip("\n"):
            self._stream.write(line.rstrip("\n") + "\n")

    def flush(self) -> None:
        self._stream.flush()


def _columns(stream: TextIO) -> int:
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return 0


class Progress:
    """A bar of `total` units on `stream` (stderr by default).

    >>> with Progress(1000, label="sim", unit="cells") as p:
    ...     for tick in range(1000):
    ...         p.update(tick + 1, tick=tick + 1)
    """

    def __init__(
        self,
        total: float,
        *,
        label: str,
        unit: str = "it",
        stream: TextIO | None = None,
        enabled: bool | None = None,
    ) -> None:
        if not total > 0:
            raise ValueError(f"progress total must be positive, got {total}")
        stream = sys.stderr if stream is None else stream
        isatty = getattr(stream, "isatty", None)
        terminal = bool(isatty()) if callable(isatty) else False
        self.enabled = terminal if enabled is None else enabled
        self.total = int(total) if float(total).is_integer() else float(total)
        sized = terminal and _columns(stream) > 0
        self._bar = _Bar(
            total=self.total,
            desc=label,
            unit=unit,
            file=stream if terminal else _LineStream(stream),
            disable=not self.enabled,
            mininterval=TERMINAL_REDRAW_S if terminal else LOG_LINE_S,
            dynamic_ncols=sized,
            ncols=None if sized or not terminal else 80,  # a terminal that tells no size
            nrows=None if sized or not terminal else 24,
            smoothing=0.1,
            leave=True,
        )
        self._closed = False

    @property
    def value(self) -> float:
        return self._bar.n

    def update(self, value: float, **extra: Any) -> None:
        """Progress is `value` of `total` (it never goes back); `extra` is shown after the rate."""
        if self._closed:
            return
        value = min(value, self.total)
        if extra:
            self._bar.set_postfix(extra, refresh=False)
        if value > self._bar.n:
            self._bar.update(value - self._bar.n)

    def finish(self, value: float, total: float | None = None) -> None:
        """The final count (and total, when the run found it otherwise); drawn at `close`."""
        if self._closed:
            return
        if total is not None and total > 0 and total != self.total:
            self.total = self._bar.total = total
        self._bar.n = min(value, self.total)

    def close(self) -> None:
        """Draw the final state and end the line. Idempotent."""
        if not self._closed:
            self._closed = True
            self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

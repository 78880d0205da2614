"""A one-line progress reporter for long runs (I/O shell: it writes and reads the clock).

Silent unless the stream is a terminal (or ``enabled=True``), so logs, pipes and CI stay clean.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, TextIO

BAR_WIDTH = 24
MIN_REDRAW_S = 0.1  # at most ~10 redraws a second


class Progress:
    """Redraws ``label [#####-----]  42.0%  tick=512 robots=4`` in place on `stream`.

    >>> with Progress(1000, label="sim") as p:
    ...     for tick in range(1000):
    ...         p.update(tick + 1, tick=tick + 1)
    """

    def __init__(
        self,
        total: float,
        *,
        label: str,
        stream: TextIO | None = None,
        enabled: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not total > 0:
            raise ValueError(f"progress total must be positive, got {total}")
        self.total = float(total)
        self.label = label
        self._stream = sys.stderr if stream is None else stream
        if enabled is None:
            isatty = getattr(self._stream, "isatty", None)
            enabled = bool(isatty()) if callable(isatty) else False
        self.enabled = enabled
        self._clock = clock
        self._value = 0.0
        self._extra: dict[str, Any] = {}
        self._last_draw_s: float | None = None
        self._drawn_width = 0
        self._dirty = False
        self._closed = False

    def update(self, value: float, **extra: Any) -> None:
        """Record progress `value` (of `total`) and extras; redraw if enough time has passed."""
        if self._closed:
            return
        self._value = float(value)
        self._extra.update(extra)
        self._dirty = True
        if not self.enabled:
            return
        now = self._clock()
        if self._last_draw_s is None or now - self._last_draw_s >= MIN_REDRAW_S:
            self._draw(now)

    def close(self) -> None:
        """Draw the final state and end the line. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled:
            return
        if self._dirty or self._last_draw_s is None:
            self._draw(self._clock())
        self._stream.write("\n")
        self._stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def format_line(self) -> str:
        """The line as it would be drawn now (without the carriage return)."""
        fraction = min(max(self._value / self.total, 0.0), 1.0)
        filled = int(round(fraction * BAR_WIDTH))
        bar = "#" * filled + "-" * (BAR_WIDTH - filled)
        parts = [f"{self.label} [{bar}] {fraction * 100:5.1f}%"]
        if self._extra:
            parts.append(" ".join(f"{k}={_format_value(v)}" for k, v in self._extra.items()))
        return "  ".join(parts)

    def _draw(self, now: float) -> None:
        line = self.format_line()
        # Pad with spaces so a shorter line fully overwrites a longer previous one.
        pad = max(self._drawn_width - len(line), 0)
        self._stream.write("\r" + line + " " * pad)
        self._stream.flush()
        self._drawn_width = len(line)
        self._last_draw_s = now
        self._dirty = False


def _format_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)

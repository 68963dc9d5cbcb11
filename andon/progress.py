"""A small progress bar with a time estimate, written to stderr only when it is a terminal
(or when forced), so that `--json` output and logs stay clean."""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO


class Progress:
    """`with Progress("render", total) as bar: bar.advance()`; `update(fraction)` for work
    measured in fractions."""

    def __init__(
        self,
        label: str,
        total: float = 1.0,
        stream: TextIO | None = None,
        enabled: bool | None = None,
    ) -> None:
        self.label = label
        self.total = max(float(total), 1e-12)
        self.done = 0.0
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self._start = time.monotonic()
        self._last = 0.0

    def __enter__(self) -> Progress:
        self._start = time.monotonic()
        self._draw(force=True)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.done = self.total
        self._draw(force=True)
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

    def advance(self, amount: float = 1.0) -> None:
        self.done = min(self.total, self.done + amount)
        self._draw()

    def update(self, fraction: float) -> None:
        self.done = min(self.total, max(0.0, fraction) * self.total)
        self._draw()

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.1:
            return
        self._last = now
        frac = self.done / self.total
        elapsed = now - self._start
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(30 * frac)
        eta_text = f"{eta:5.1f}s left" if frac < 1 and eta == eta else f"{elapsed:5.1f}s"
        self.stream.write(f"\r{self.label:<12} [{bar:<30}] {100 * frac:5.1f}% {eta_text}")
        self.stream.flush()

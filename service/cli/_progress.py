"""Progress bars on stderr for the commands that run long."""

from __future__ import annotations

import sys
import time

__all__ = ["Progress", "Progresses"]


class Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal, else every 10%)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self.last = -1

    def __call__(self, done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if not self.tty and pct // 10 == self.last // 10 and done != total:
            return
        if pct == self.last and done != total:
            return
        self.last = pct
        rate = done / max(time.perf_counter() - self.t0, 1e-9)
        bar = "#" * (pct // 4)
        end = "\n" if done == total or not self.tty else "\r"
        sys.stderr.write(f"{self.label} [{bar:<25}] {done}/{total} {rate:.1f}/s{end}")
        sys.stderr.flush()


class Progresses:
    """`Progress` bars by label, for library calls reporting ``(label, done, total)``."""

    def __init__(self) -> None:
        self.bars: dict[str, Progress] = {}

    def __call__(self, label: str, done: int, total: int) -> None:
        self.bars.setdefault(label, Progress(label))(done, total)

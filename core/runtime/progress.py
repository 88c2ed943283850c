"""Progress lines for long work (training steps, batch lines): the bar and the clock they all draw with."""
from __future__ import annotations

import time
from typing import Callable


def format_seconds(s: float) -> str:
    """h:mm:ss, or "?" for a time not known yet (inf or nan)."""
    if s != s or s == float("inf"):
        return "?"
    s = max(0, int(round(s)))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def bar(done: int, total: int, width: int = 20) -> str:
    """[####....] for `done` of `total`."""
    filled = int(width * done / max(total, 1))
    return f"[{'#' * filled}{'.' * (width - filled)}]"


class Progress:
    """A log-friendly progress line (training): one line every `every_s` seconds with rate and time left."""

    def __init__(self, name: str, total: int, done: int = 0, log: Callable[[str], None] = print,
                 every_s: float = 15.0):
        self.name, self.total, self.log, self.every_s = name, total, log, every_s
        self.start_done, self.t0 = done, time.monotonic()
        self.last = self.t0

    def update(self, done: int, values: dict[str, float] | None = None) -> None:
        now = time.monotonic()
        if now - self.last < self.every_s and done < self.total:
            return
        self.last = now
        rate = (done - self.start_done) / max(now - self.t0, 1e-9)
        left = (self.total - done) / rate if rate > 0 else float("inf")
        extra = " ".join(f"{k} {v:.4g}" for k, v in (values or {}).items())
        self.log(f"{self.name} {bar(done, self.total)} {done}/{self.total} {rate:.1f}/s "
                 f"left {format_seconds(left)} {extra}")

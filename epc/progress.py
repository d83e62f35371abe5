"""One progress bar for the tools (training, prediction): a line on stderr, redrawn at most twice
a second, with the count done of the total, the rate and the caller's note (e.g. the losses)."""
import sys
import time
from typing import Optional


class ProgressBar:
    """``bar = ProgressBar("1_depth_motion", 2200, "it")``; ``bar.update(step, "loss 0.31")``;
    ``bar.close()`` draws the last state and ends the line. total None: no bar, only the count."""

    WIDTH = 24

    def __init__(self, label: str, total: Optional[int], unit: str = "it", enabled: bool = True) -> None:
        self.label, self.total, self.unit, self.enabled = label, total, unit, enabled
        self.start = self.last = time.perf_counter()
        self.done, self.note, self.shown = 0, "", False

    def update(self, done: int, note: str = "", force: bool = False) -> None:
        self.done, self.note = done, note
        now = time.perf_counter()
        if not self.enabled or (now - self.last < 0.5 and not force):
            return
        self.last, self.shown = now, True
        rate = done / max(now - self.start, 1e-9)
        if self.total:
            filled = int(self.WIDTH * min(done / self.total, 1.0))
            count = f"[{'#' * filled}{'.' * (self.WIDTH - filled)}] {done}/{self.total}"
        else:
            count = f"{done}"
        sys.stderr.write(f"\r{self.label:<18} {count} {rate:5.2f} {self.unit}/s {note}   ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            self.update(self.done, self.note, force=True)
            sys.stderr.write("\n")
            sys.stderr.flush()

"""One progress bar for the tools (training, prediction), drawn by tqdm on stderr: the count done
of the total, the rate, the ETA and the caller's note (e.g. the losses).

On a terminal the bar is redrawn in place at most twice a second. Elsewhere (a log file, a pipe)
a redrawn line would pile up as carriage returns, so each state is a line of its own, written
when another tenth of the total is done (and LOG_MIN_GAP seconds have passed, so a short stage
logs its start and end only) or LOG_INTERVAL seconds have passed: a run of any length and step
count leaves at most 12 + duration / LOG_INTERVAL lines."""
import math
import sys
import time
from typing import Optional, TextIO

from tqdm import tqdm

LOG_INTERVAL = 30.0
LOG_FRACTION = 0.1
LOG_MIN_GAP = 5.0


class _Lines:
    """A file for tqdm that turns its in-place redraws ("\\r" + state + padding) into lines."""

    def __init__(self, file: TextIO) -> None:
        self.file = file

    def write(self, text: str) -> None:
        text = text.replace("\r", "").rstrip()
        if text:
            self.file.write(text + "\n")

    def flush(self) -> None:
        self.file.flush()


class ProgressBar:
    """``bar = ProgressBar("1_depth_motion", 2200, "it")``; ``bar.update(step, "loss 0.31")``;
    ``bar.close()`` draws the last state and ends the line. total None: no bar, only the count.
    initial: the count already done when the bar starts (a resumed stage), left out of the rate."""

    def __init__(self, label: str, total: Optional[int], unit: str = "it", enabled: bool = True,
                 initial: int = 0, file: Optional[TextIO] = None) -> None:
        self.enabled = enabled
        if not enabled:
            return
        file = file or sys.stderr
        self.terminal = bool(getattr(file, "isatty", lambda: False)())
        self.clock = time.monotonic
        self.last_time, self.last_done = self.clock(), initial
        # Not tqdm's disable=None (silent off a terminal): a log should still show how far a run got.
        unit = unit if len(unit) <= 2 else " " + unit   # "12 frames", "12it"
        self.bar = tqdm(total=total, desc=label, unit=unit, initial=initial, leave=True,
                        file=file if self.terminal else _Lines(file), dynamic_ncols=self.terminal,
                        ascii=not self.terminal, mininterval=0.5 if self.terminal else math.inf)

    def update(self, done: int, note: str = "") -> None:
        if not self.enabled:
            return
        self.bar.set_postfix_str(note, refresh=False)
        self.bar.update(done - self.bar.n)
        if self.terminal:
            return
        now, total = self.clock(), self.bar.total
        step = LOG_FRACTION * total if total else math.inf
        # The last state is close's to draw.
        gap = now - self.last_time
        if ((done - self.last_done >= step and gap >= LOG_MIN_GAP) or gap >= LOG_INTERVAL) and done != total:
            self.bar.refresh()
            self.last_time, self.last_done = now, done

    def close(self) -> None:
        if self.enabled:
            self.bar.close()

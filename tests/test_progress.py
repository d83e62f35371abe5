"""epc.progress: the tqdm bar of training and prediction. On a terminal it redraws one line; into a
file or pipe it writes whole lines, few of them however many steps (a tenth of the total or
LOG_INTERVAL seconds apart, a short stage its start and end only); disabled it writes nothing."""
import io

import pytest

from epc import progress
from epc.progress import ProgressBar
from epc.training import train
from test_train import tiny_config


class Terminal(io.StringIO):
    def isatty(self):
        return True


class Clock:
    def __init__(self, now):
        self.now = now

    def __call__(self):
        return self.now


def run_bar(file, total, steps, seconds_per_step, **kwargs):
    bar = ProgressBar("1_depth_motion", total, "it", file=file, **kwargs)
    if bar.enabled:   # a clock from 0: whole seconds add up exactly (from time.monotonic() they round)
        bar.clock = clock = Clock(0.0)
        bar.last_time = 0.0
    for done in range(kwargs.get("initial", 0) + 1, steps + 1):
        if bar.enabled:
            clock.now += seconds_per_step
        bar.update(done, f"loss {1 / done:.4f}")
    bar.close()
    return file.getvalue()


def test_a_log_file_gets_a_line_per_tenth_not_per_step():
    text = run_bar(io.StringIO(), 100_000, 100_000, 1e-3)
    lines = text.splitlines()
    assert "\r" not in text and text.endswith("\n")
    # 100 s: the start, 10 %, ..., 90 % (10 s apart), the end: 11 lines for 100,000 steps
    assert len(lines) == 11, lines
    assert all(line.startswith("1_depth_motion") for line in lines)
    assert "100000/100000" in lines[-1] and "loss 0.0000" in lines[-1] and "50%" in lines[5]


def test_a_long_run_into_a_log_writes_a_line_every_log_interval():
    # 600 steps of 1 s with no total (a video of unknown length): the start, one line per 30 s, the end.
    text = run_bar(io.StringIO(), None, 600, 1.0)
    lines = text.splitlines()
    assert len(lines) == 1 + 600 / progress.LOG_INTERVAL + 1, lines
    assert "600it" in lines[-1]
    # with a total: a tenth of the total or 30 s, whichever comes first, never more
    lines = run_bar(io.StringIO(), 1000, 1000, 1.0).splitlines()
    assert len(lines) <= 12 + 1000 / progress.LOG_INTERVAL and len(lines) > 1000 / progress.LOG_INTERVAL


def test_a_short_stage_logs_its_start_and_end():
    lines = run_bar(io.StringIO(), 70, 70, 0.05).splitlines()
    assert len(lines) == 2 and "0/70" in lines[0] and "70/70" in lines[1]


def test_a_resumed_bar_starts_at_its_step():
    lines = run_bar(io.StringIO(), 100, 100, 1.0, initial=60).splitlines()
    assert "60/100" in lines[0] and "100/100" in lines[-1] and len(lines) == 1 + 3 + 1   # 70, 80, 90 %


def test_a_terminal_gets_one_line_redrawn_with_an_eta():
    text = run_bar(Terminal(), 50, 50, 0.01)
    assert text.count("\n") == 1 and text.count("\r") >= 2 and "50/50" in text
    assert "<" in text   # elapsed<remaining


def test_disabled_writes_nothing():
    assert run_bar(io.StringIO(), 100, 100, 0.01, enabled=False) == ""


@pytest.mark.parametrize("shown", [False, True])
def test_training_bar_only_when_asked(shown, tmp_path, capsys):
    train(tiny_config(steps=2), str(tmp_path), progress=shown)
    err = capsys.readouterr().err
    bars = [line for line in err.splitlines() if "2/2" in line]
    if shown:   # one final line per stage, under its name, in a log (pytest's capture is not a terminal)
        assert any(line.startswith("1_depth_motion") for line in bars) and "\r" not in err
        assert len(err.splitlines()) == 6 * 2
    else:
        assert bars == [] and "it/s" not in err

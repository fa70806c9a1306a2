"""Training's callbacks that a short real run does not pin down: the progress lines written to a log."""

import io
import re

import pytest
from rich.console import Console

from pivotctl import callbacks
from pivotctl.callbacks import ProgressLines

LINE = re.compile(r"train: ([\d,]+)/10,000 steps \((\d+)%\), ([\d,.]+) steps/s, ETA (\d+):(\d\d):(\d\d), eval 84%")


@pytest.fixture
def clock(monkeypatch):
    """The progress's clock, set by hand: ``clock[0]`` seconds."""
    now = [0.0]
    monkeypatch.setattr(callbacks.time, "perf_counter", lambda: now[0])
    return now


def test_a_line_comes_after_a_tenth_of_the_work_or_a_minute_with_the_rate_and_the_time_left(clock):
    log = io.StringIO()
    lines = ProgressLines(Console(file=log, width=40), "train", 10_000, completed=2_000, unit="steps")
    for seconds, steps in ((5, 2_500), (10, 3_000), (20, 3_100), (80, 3_200), (85, 3_300)):
        clock[0] = seconds
        lines.update(steps, ", eval 84%")
    shown = log.getvalue().splitlines()  # at 3,000 (a tenth since 2,000) and at 3,200 (a minute since the last)
    assert [LINE.fullmatch(line).group(1) for line in shown] == ["3,000", "3,200"], shown
    for line, steps, seconds in zip(shown, (3_000, 3_200), (10, 80), strict=True):
        done, share, rate, hours, minutes, secs = LINE.fullmatch(line).groups()  # one line each, however narrow
        assert int(share) == steps // 100 and float(rate) == pytest.approx((steps - 2_000) / seconds, abs=0.05)
        left = int(hours) * 3600 + int(minutes) * 60 + int(secs)
        assert left == pytest.approx((10_000 - steps) / ((steps - 2_000) / seconds), abs=1)


def test_a_phase_advanced_one_at_a_time_shows_its_count_without_a_unit(clock):
    log = io.StringIO()
    lines = ProgressLines(Console(file=log), "demonstrations", 20)
    for episode in range(20):
        clock[0] = episode + 1.0
        lines.advance()
    shown = log.getvalue().splitlines()
    assert shown[0] == "demonstrations: 2/20 (10%), 1.0/s, ETA 0:00:18" and shown[-1].startswith("demonstrations: 20/20")
    assert len(shown) == 10

"""A call under a deadline: the result in time, or a miss after which nothing waits on the worker again."""

import subprocess
import sys
import threading
import time

import pytest

from pivotctl.deadline import DeadlineCall, DeadlineMissed


def test_results_and_exceptions_come_back_as_from_a_direct_call():
    def halve(x):
        if x < 0:
            raise ValueError("negative")
        return x / 2

    call = DeadlineCall(halve, 1.0)
    assert [call(x) for x in (2, 4, 6)] == [1, 2, 3]
    with pytest.raises(ValueError, match="negative"):
        call(-1)
    assert call(8) == 4 and not call.missed and not call.busy


def test_a_miss_is_refused_at_the_deadline_cancels_the_call_and_nothing_waits_again():
    release, cancelled = threading.Event(), []
    call = DeadlineCall(lambda x: release.wait() and x, 0.02, cancel=lambda: cancelled.append(True), what="action")
    begin = time.monotonic()
    with pytest.raises(DeadlineMissed, match="no action within 20 ms"):
        call(1)
    assert 0.02 <= time.monotonic() - begin < 0.5
    assert cancelled == [True] and call.busy
    begin = time.monotonic()
    with pytest.raises(DeadlineMissed, match="none is waited for again"):
        call(2)
    assert time.monotonic() - begin < 0.01  # refused at once, not after another deadline
    release.set()
    while call.busy:
        time.sleep(0.001)
    with pytest.raises(DeadlineMissed):
        call(3)  # the late result was dropped, and the call stays refused


def test_a_worker_that_hangs_does_not_keep_the_process_from_exiting():
    hung = ("import threading\nfrom pivotctl.deadline import DeadlineCall, DeadlineMissed\n"
            "call = DeadlineCall(lambda x: threading.Event().wait(), 0.01)\n"
            "try:\n    call(1)\nexcept DeadlineMissed:\n    print('missed', call.busy)\n")
    result = subprocess.run([sys.executable, "-c", hung], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0 and result.stdout == "missed True\n"


def test_closing_ends_the_worker_thread_once_its_call_returns():
    release = threading.Event()
    call = DeadlineCall(lambda x: release.wait() and x, 0.01, what="action")
    idle = DeadlineCall(lambda x: x, 1.0)
    assert idle(5) == 5
    before = threading.active_count()
    idle.close()
    with pytest.raises(DeadlineMissed):
        call(1)
    call.close()
    time.sleep(0.05)
    assert threading.active_count() == before - 1  # the idle one ended; the hung one still runs its call
    release.set()
    begin = time.monotonic()
    while threading.active_count() > before - 2 and time.monotonic() - begin < 5.0:
        time.sleep(0.001)
    assert threading.active_count() == before - 2
    with pytest.raises(RuntimeError, match="has been closed"):
        idle(6)

"""A call under a deadline: a function run in a worker thread that the caller waits on for a bounded time.

The deploy loop calls the policy once per control step inside the driver's cycle. Called in the loop's
own thread, a policy that hangs (an ONNX graph that loops, a model slow only in some states) would hold
the loop for good: no setpoint, no brake, and no Python signal handler, since those run between
bytecodes of the main thread only. :class:`DeadlineCall` runs the function in a daemon thread instead
and waits for its result at most ``deadline`` seconds. onnxruntime and torch release the GIL while they
compute, so the wait costs a thread hand-off, not the inference again.

A missed deadline ends the call's use: the caller gets :class:`DeadlineMissed`, the function's ``cancel``
hook (if it has one, such as onnxruntime's ``RunOptions.terminate``) is asked to stop the run, and every
later call is refused at once, so nothing waits on the worker again; a result that arrives late is
dropped. The thread is a daemon, so the process can exit while it still runs (:attr:`DeadlineCall.busy`
says whether it does).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

_CLOSE = object()
"""The request that ends the worker."""


class DeadlineMissed(RuntimeError):
    """The function gave no result within the deadline, or an earlier call had missed it."""


class DeadlineCall:
    """``function(argument)`` in a daemon thread of its own, each result waited for at most ``deadline`` seconds.

    :param function: what to call; its exceptions reach the caller as they are.
    :param deadline: the longest wait for one result when called, s (:meth:`submit` and :meth:`result` let
        the caller wait in pieces, doing other work in between).
    :param cancel: asks a run still in flight to stop (called from the caller's thread, on a miss);
        None when the function cannot be stopped.
    :param what: names the function in the messages and the thread.
    """

    def __init__(self, function: Callable[[Any], Any], deadline: float, cancel: Callable[[], None] | None = None,
                 what: str = "result") -> None:
        if not deadline > 0:
            raise ValueError(f"the deadline must be positive, got {deadline}")
        self.function, self.deadline, self.cancel, self.what = function, deadline, cancel, what
        self.missed = False
        """Whether a call missed the deadline: from then on every call is refused without waiting."""
        self._requests: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._results: queue.SimpleQueue[tuple[bool, Any]] = queue.SimpleQueue()
        self._closed = False
        self._idle = threading.Event()
        self._idle.set()
        self._thread = threading.Thread(target=self._serve, name=f"deadline: {what}", daemon=True)
        self._thread.start()

    @property
    def busy(self) -> bool:
        """Whether the worker is still inside the function (a missed call that has not returned yet)."""
        return not self._idle.is_set()

    def close(self) -> None:
        """End the worker once it is idle (at once if it is); a call after this is refused."""
        self._closed = True
        self._requests.put(_CLOSE)

    def settle(self, timeout: float) -> bool:
        """Wait at most ``timeout`` s for the worker to leave the function; whether it did."""
        return self._idle.wait(timeout)

    def __call__(self, argument: Any) -> Any:
        """The function's result for ``argument``, or :class:`DeadlineMissed` once ``deadline`` has passed."""
        self.submit(argument)
        ready, value = self.result(self.deadline)
        if not ready:
            raise self.expire()
        return value

    def expire(self) -> DeadlineMissed:
        """Give up on the call in flight, its deadline passed (:meth:`abandon`); the error to raise for it."""
        self.abandon()
        return DeadlineMissed(f"no {self.what} within {self.deadline * 1e3:g} ms")

    def submit(self, argument: Any) -> None:
        """Start the function on ``argument`` in the worker; :meth:`result` gives what it returns."""
        if self._closed:
            raise RuntimeError(f"the worker for the {self.what} has been closed")
        if self.missed:
            raise DeadlineMissed(f"an earlier call gave no {self.what} within the deadline; none is waited for again")
        self._idle.clear()  # before the request: a miss before the worker starts on it still counts as in flight
        self._requests.put(argument)

    def result(self, timeout: float) -> tuple[bool, Any]:
        """Wait at most ``timeout`` s for the submitted call: (True, its result), or (False, None) while it runs;
        its exception is raised. A signal while waiting abandons the call."""
        try:
            ok, value = self._results.get(timeout=timeout)
        except queue.Empty:
            return False, None
        except BaseException:  # a signal while waiting: the call is in flight, and it is never waited for again
            self.abandon()
            raise
        if not ok:
            raise value
        return True, value

    def abandon(self) -> None:
        """Give up on the call in flight: cancel it where the function allows, and refuse every later call."""
        self.missed = True
        if self.cancel is not None and self.busy:
            self.cancel()

    def _serve(self) -> None:
        """The worker: call the function on each request and hand back its result or exception."""
        while (argument := self._requests.get()) is not _CLOSE:
            try:
                result = True, self.function(argument)
            except BaseException as exc:  # handed to the caller, who decides what it means
                result = False, exc
            self._idle.set()
            self._results.put(result)

"""The keep-alive of a remote robot: re-send a hold while the caller is idle.

A driver's watchdog stops the robot when commands cease (a dead process, a lost link),
but an active caller may be idle for a while between writes (it computes, saves a
file). While the link is active, every ``period / 2`` this thread checks the time of the
last command sent; once it is ``period`` old, ``hold()`` re-sends the last command. So
the watchdog fires only when this process or its link dies. Every remote backend (Zenoh,
CAN, ROS 2) shares this loop; each gives its own ``hold`` (which returns quietly when
there is nothing to hold against: the caller's next call raises).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class KeepAlive:
    """A daemon thread that calls ``hold()`` while ``active`` is set and the link idle.

    ``last_sent()`` is the monotonic time of the last command sent (by anyone);
    :meth:`stop` expects ``active`` cleared first (the robot's own flag: a write that
    finds the link lost clears it, which also ends this loop).
    """

    def __init__(
        self,
        *,
        active: threading.Event,
        period: float,
        last_sent: Callable[[], float],
        hold: Callable[[], None],
    ) -> None:
        self.active = active
        self.period = period
        self._last_sent = last_sent
        self._hold = hold
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True, name="keep-alive")
        self._thread.start()

    def stop(self, *, timeout: float = 1.0) -> None:
        """Wait for the loop to end (``active`` cleared by the caller)."""
        if self._thread is not None:
            self._thread.join(timeout=timeout)
            self._thread = None

    def _run(self) -> None:
        while self.active.is_set():
            time.sleep(self.period / 2)
            if not self.active.is_set():
                break
            if time.monotonic() - self._last_sent() >= self.period:
                self._hold()

"""What a subscriber keeps of one topic: sequence checks per publisher and a short history.

:class:`SequenceCheck` drops a sample whose attachment sequence number is not above the
last one accepted from the same publisher GID (a duplicate, a replay, out of order). A
number far *ahead* of the last one (more than ``max_jump``) while that publisher is
alive is refused too and does not become the new reference: one forged sample with a
huge number must not make every genuine sample after it look stale (issue #15, item 3).
After ``resync`` seconds of silence the next number is taken as it comes (a publisher
whose samples were all lost for a while).

:class:`TopicInbox` holds the typed samples accepted, numbered by this receiver (``seq``
1, 2, … in arrival order: ``read_since`` works across publisher restarts), their
monotonic receipt times (staleness is judged on this clock, never on the message's own
stamp), and lets a caller wait for a newer one or fail with ``LinkLostError``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

from kinlearn.errors import LinkLostError

S = TypeVar("S")


class SequenceCheck:
    def __init__(self, *, max_jump: int, resync: float, publishers: int = 16):
        self.max_jump = int(max_jump)
        self.resync = float(resync)
        self._last: dict[bytes, tuple[int, float]] = {}
        self._publishers = publishers

    def check(self, gid: bytes, seq: int, now: float) -> str | None:
        """``None`` to accept (and remember) ``seq`` from ``gid``, else why it is dropped."""
        last = self._last.get(gid)
        if last is not None and now - last[1] <= self.resync:
            if seq <= last[0]:
                return f"sequence number {seq} not above {last[0]} (stale or replayed)"
            if seq > last[0] + self.max_jump:
                return f"sequence number {seq} jumps more than {self.max_jump} past {last[0]}"
        if last is None and len(self._last) >= self._publishers:
            oldest = min(self._last, key=lambda g: self._last[g][1])
            del self._last[oldest]
        self._last[gid] = (seq, now)
        return None

    def last(self, gid: bytes) -> int | None:
        entry = self._last.get(gid)
        return None if entry is None else entry[0]


class TopicInbox(Generic[S]):
    """The newest samples of one topic (``S`` has ``seq``), with their receipt times."""

    def __init__(self, what: str, *, history: int):
        self.what = what
        self.cond = threading.Condition()
        self._history: deque[S] = deque(maxlen=max(1, history))
        self._latest: S | None = None
        self._received = 0.0
        self.seq = 0  # samples accepted
        self.source_seq = 0  # attachment sequence number of the newest
        self.source_stamp = 0  # attachment source timestamp (ns) of the newest

    def store(
        self, build: Callable[[int], S], *, received: float, source_seq: int, source_stamp: int
    ) -> S:
        """Keep the sample ``build(seq)`` numbered next and wake the waiters."""
        with self.cond:
            self.seq += 1
            sample = build(self.seq)
            self._latest = sample
            self._received = received
            self.source_seq = source_seq
            self.source_stamp = source_stamp
            self._history.append(sample)
            self.cond.notify_all()
        return sample

    def poke(self) -> None:
        """Wake the waiters (their condition changed without a new sample)."""
        with self.cond:
            self.cond.notify_all()

    def age(self) -> float:
        """Seconds since the newest sample arrived (inf if none)."""
        return time.monotonic() - self._received if self._latest is not None else float("inf")

    def _check_alive(self, timeout: float) -> None:
        if self._latest is None or time.monotonic() - self._received > timeout:
            raise LinkLostError(f"{self.what}: no message for {timeout:g} s (link lost)")

    def latest(self, *, timeout: float) -> S:
        with self.cond:
            self._check_alive(timeout)
            return self._latest

    def wait_for(self, predicate: Callable[[], bool], *, timeout: float) -> None:
        """Block until ``predicate()`` (checked under the lock); ``LinkLostError`` on timeout."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0 or not self.cond.wait(left):
                    if predicate():
                        return
                    raise LinkLostError(
                        f"{self.what}: no new message for {timeout:g} s (link lost)"
                    )

    def wait_newer(self, seq: int, *, timeout: float) -> S:
        self.wait_for(lambda: self.seq > seq, timeout=timeout)
        return self._latest

    def since(self, seq: int, *, timeout: float) -> list[S]:
        with self.cond:
            self._check_alive(timeout)
            return [s for s in self._history if s.seq > seq]

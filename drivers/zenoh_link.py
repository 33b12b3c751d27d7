"""A client's view of one cyclic key: the newest decoded message, with freshness checks.

Used by :class:`ZenohRobot` (state) and :class:`ZenohPoseSensor` (pose): decode, drop
stale or out-of-order ``seq``, count malformed, keep the newest, and let the caller
wait for one newer than a given ``seq`` or fail with ``LinkLostError`` after a timeout.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import zenoh

from kinlearn.drivers import codec
from kinlearn.drivers.codec import CodecError, Kind
from kinlearn.errors import LinkLostError

log = logging.getLogger(__name__)


class LatestMessage:
    def __init__(self, kind: Kind, *, dof: int | None, what: str, history: int = 0):
        self.kind = kind
        self.dof = dof
        self.what = what
        self.malformed = 0
        self.stale = 0
        self._cond = threading.Condition()
        self._latest: codec.Message | None = None
        self._received = 0.0
        self._history: deque[codec.Message] = deque(maxlen=history or 1)

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.on_payload(sample.payload.to_bytes())

    def on_payload(self, data: bytes) -> None:
        """Decode, check freshness and keep ``data`` (zenoh's receive thread; never raises)."""
        try:
            msg = codec.decode(data, dof=self.dof)
            if msg.kind is not self.kind:
                raise CodecError(f"unexpected {msg.kind.name.lower()} message")
        except CodecError as err:
            self.malformed += 1
            log.debug("%s: rejected payload: %s", self.what, err)
            return
        except Exception:  # a callback must never raise into zenoh
            log.exception("%s: decoding failed", self.what)
            return
        with self._cond:
            if self._latest is not None and msg.seq <= self._latest.seq:
                # A restarted driver starts again at 1: accept it after a silence.
                if time.monotonic() - self._received < 1.0:
                    self.stale += 1
                    return
            self._latest = msg
            self._received = time.monotonic()
            self._history.append(msg)
            self._cond.notify_all()

    def _alive(self, timeout: float) -> bool:
        return self._latest is not None and time.monotonic() - self._received <= timeout

    def _check_alive(self, timeout: float) -> None:
        if not self._alive(timeout):
            raise LinkLostError(f"{self.what}: no message for {timeout:g} s (link lost)")

    def latest(self, *, timeout: float) -> codec.Message:
        """The newest message; ``LinkLostError`` if none arrived within ``timeout`` s."""
        with self._cond:
            self._check_alive(timeout)
            return self._latest

    def newest_seq(self, *, timeout: float) -> int | None:
        """``seq`` of the newest message, None if none arrived within ``timeout`` s.

        Lock-free, for the receive thread itself: it is the only writer (``on_payload``),
        so it reads a consistent pair.
        """
        latest = self._latest
        return latest.seq if self._alive(timeout) else None

    def wait_newer(self, seq: int, *, timeout: float) -> codec.Message:
        """Block until a message with ``seq`` above the given one; ``LinkLostError`` on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.seq <= seq:
                left = deadline - time.monotonic()
                if left <= 0 or not self._cond.wait(left):
                    if self._latest is not None and self._latest.seq > seq:
                        break
                    raise LinkLostError(
                        f"{self.what}: no new message for {timeout:g} s (link lost)"
                    )
            return self._latest

    def since(self, seq: int, *, timeout: float) -> list[codec.Message]:
        """Kept messages with ``seq`` above the given one, oldest first; ``LinkLostError``
        if none arrived within ``timeout`` s."""
        with self._cond:
            self._check_alive(timeout)
            return [m for m in self._history if m.seq > seq]

    def find(self, seq: int, *, timeout: float = 0.0) -> codec.Message | None:
        """The kept message numbered ``seq``, waiting up to ``timeout`` s for it to arrive."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for msg in reversed(self._history):
                    if msg.seq == seq:
                        return msg
                newest = self._latest.seq if self._latest is not None else -1
                left = deadline - time.monotonic()
                if newest >= seq or left <= 0:
                    return None
                self._cond.wait(left)

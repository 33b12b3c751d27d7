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
        try:
            msg = codec.decode(sample.payload.to_bytes(), dof=self.dof)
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

    def latest(self, *, timeout: float) -> codec.Message:
        """The newest message; ``LinkLostError`` if none arrived within ``timeout`` s."""
        with self._cond:
            if self._latest is None or time.monotonic() - self._received > timeout:
                raise LinkLostError(f"{self.what}: no message for {timeout:g} s (link lost)")
            return self._latest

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

    def find(self, seq: int) -> codec.Message | None:
        with self._cond:
            for msg in reversed(self._history):
                if msg.seq == seq:
                    return msg
        return None

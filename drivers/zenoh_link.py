"""A client's view of one cyclic key: the newest decoded message, with freshness checks.

Used by :class:`ZenohRobot` (state) and :class:`ZenohPoseSensor` (pose): decode, count
malformed, keep the newest, and let the caller wait for one newer than a given ``seq``
or fail with ``LinkLostError`` after a timeout. Which messages count as newer:

- before :meth:`trust` (no session, or a reader that never activates): a
  :class:`SequenceWindow`, so one forged message with a huge ``seq`` cannot make the real
  stream look stale;
- after ``trust(tag, key)`` (the robot is activated): only messages signed for that
  session with its driver→client key, each with a ``seq`` above the last one that
  verified. Anything else, however it is numbered, is dropped and counted.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import zenoh

from kinlearn.drivers import codec
from kinlearn.drivers.codec import CodecError, Kind
from kinlearn.drivers.sequence_window import SequenceWindow, Verdict
from kinlearn.errors import LinkLostError

log = logging.getLogger(__name__)


class LatestMessage:
    def __init__(self, kind: Kind, *, dof: int | None, what: str, period: float, history: int = 0):
        self.kind = kind
        self.dof = dof
        self.what = what
        self.malformed = 0
        self.stale = 0
        self.implausible = 0  # seq jumps the window refused
        self.resyncs = 0
        self.unauthenticated = 0  # dropped while trusting a session: unsigned or bad MAC
        self.window = SequenceWindow(period=period)
        self._cond = threading.Condition()
        self._latest: codec.Message | None = None
        self._received = 0.0
        self._history: deque[codec.Message] = deque(maxlen=history or 1)
        self._trust: tuple[int, bytes] | None = None
        self._trusted_seq = -1

    # -- trust ------------------------------------------------------------------------
    def trust(self, tag: int, key: bytes, *, forget_latest: bool = True) -> None:
        """From now on accept only messages signed for session ``tag`` with ``key``.

        ``forget_latest``: the newest message (not checked) is forgotten, so that
        :meth:`wait_newer` returns the first one that verifies. The history stays.
        """
        with self._cond:
            self._trust = (tag, key)
            self._trusted_seq = -1
            if forget_latest:
                self._latest = None

    def distrust(self) -> None:
        with self._cond:
            self._trust = None

    @property
    def trusting(self) -> bool:
        return self._trust is not None

    # -- receive ----------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        self.on_payload(sample.payload.to_bytes())

    def on_payload(self, data: bytes, *, verified: bool = False) -> None:
        """Decode, check freshness and keep ``data`` (zenoh's receive thread; never raises).

        ``verified``: the caller already checked the MAC under the trusted key.
        """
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
        now = time.monotonic()
        with self._cond:
            trust = self._trust
            if trust is not None:
                tag, key = trust
                if msg.tag != tag or not (verified or codec.signed_by(data, key)):
                    self.unauthenticated += 1
                    return
                if msg.seq <= self._trusted_seq:
                    self.stale += 1
                    return
                self._trusted_seq = msg.seq
                self.window.force(msg.seq, now)
            else:
                verdict = self.window.offer(msg.seq, now)
                if verdict is Verdict.STALE:
                    self.stale += 1
                    return
                if verdict is Verdict.JUMP:
                    self.implausible += 1
                    log.debug("%s: seq %d jumps too far; dropped", self.what, msg.seq)
                    return
                if verdict is Verdict.RESYNC:
                    self.resyncs += 1
                    self._history.clear()
                    log.info("%s: the sequence moved to %d; following it", self.what, msg.seq)
            self._latest = msg
            self._received = now
            self._history.append(msg)
            self._cond.notify_all()

    def _alive(self, timeout: float) -> bool:
        return self._latest is not None and time.monotonic() - self._received <= timeout

    def _lost(self, timeout: float, what: str = "message") -> LinkLostError:
        if self._trust is not None:
            return LinkLostError(
                f"{self.what}: no {what} signed for this session for {timeout:g} s (link lost, "
                "or the driver serves another client now)"
            )
        return LinkLostError(f"{self.what}: no {what} for {timeout:g} s (link lost)")

    def _check_alive(self, timeout: float) -> None:
        if not self._alive(timeout):
            raise self._lost(timeout)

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
                    raise self._lost(timeout, "new message")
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

"""``SequenceWindow``: follow a sender's increasing sequence numbers on an unauthenticated link.

A reader that keeps "the highest seq so far" and drops everything at or below it can
be silenced by one forged message with a huge seq: every real message after it looks
stale and the link is declared lost. A driver's seq advances by one per control period,
so after ``Δt`` s without an accepted message the next real one is at most about
``Δt / period`` ahead. A seq is accepted when

    last < seq <= last + slack + 2 · Δt / period

A seq above that is an implausible jump (dropped, counted); one at or below ``last`` is
stale. A sender that really moved elsewhere (a restarted driver counts from 1 again, or
a forged number got through the window) is followed again after ``resync`` consecutive
numbers that the window refused: one forged message costs at most ``resync`` readings.
A sender that keeps forging cannot be told from the real one without authentication:
that is what the session MACs (``session_keys``) and Zenoh access control are for.
"""

from __future__ import annotations

import enum


class Verdict(enum.Enum):
    ACCEPT = "accept"
    RESYNC = "resync"  # accepted: the stream moved (the caller drops what it kept)
    STALE = "stale"
    JUMP = "jump"


class SequenceWindow:
    def __init__(self, *, period: float, slack: int = 8, resync: int = 3) -> None:
        if not period > 0:
            raise ValueError("period must be positive")
        self.period = float(period)
        self.slack = int(slack)
        self.resync = int(resync)
        self.last: int | None = None
        self._when = 0.0
        self._run_last: int | None = None
        self._run = 0

    def offer(self, seq: int, now: float) -> Verdict:
        """Whether to take ``seq`` received at ``now`` (s, monotonic); updates the window."""
        last = self.last
        if last is None:
            return self._take(seq, now, Verdict.ACCEPT)
        if last < seq <= last + self.slack + 2.0 * (now - self._when) / self.period:
            return self._take(seq, now, Verdict.ACCEPT)
        verdict = Verdict.STALE if seq <= last else Verdict.JUMP
        self._run = self._run + 1 if self._run_last is not None and seq == self._run_last + 1 else 1
        self._run_last = seq
        if self._run >= self.resync:
            return self._take(seq, now, Verdict.RESYNC)
        return verdict

    def force(self, seq: int, now: float) -> None:
        """Take ``seq`` without a check (it was authenticated by other means)."""
        self._take(seq, now, Verdict.ACCEPT)

    def _take(self, seq: int, now: float, verdict: Verdict) -> Verdict:
        self.last, self._when = seq, now
        self._run_last, self._run = None, 0
        return verdict

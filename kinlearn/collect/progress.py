"""What ``collect`` reports as it goes (the CLI draws its progress bar from it)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class CollectProgress:
    """What the progress callback gets: ``event`` is start, sample, done, skipped or
    set_aside (a damaged motion file moved to ``damaged/``; ``note`` says which and why)."""

    event: str
    motion: int
    motions_total: int
    samples_done: int
    samples_per_motion: int
    note: str = ""


ProgressCallback = Callable[[CollectProgress], None]

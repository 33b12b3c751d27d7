"""Progress for the CLI: a tqdm bar on a terminal, a line per stage anywhere else.

Off a terminal (a log file, a pipe, CI) a bar redraws itself into hundreds of lines; there
each stage (a motion, a quarter of a training) prints one plain line instead.
"""

from __future__ import annotations

import sys
from typing import TextIO


def is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # closed or not a file
        return False


class Progress:
    """``update(n)`` / ``stage(text)`` / ``close()``: a bar, or lines on ``stream``.

    ``enabled=False`` (``--no-progress``) prints nothing at all.
    """

    def __init__(
        self,
        *,
        total: int,
        desc: str,
        unit: str,
        stream: TextIO | None = None,
        enabled: bool = True,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.desc = desc
        self.enabled = enabled
        self.bar = None
        if enabled and is_terminal(self.stream):
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True)

    def update(self, n: int, *, postfix: str | None = None) -> None:
        """Advance the bar by ``n`` (nothing off a terminal: stages say it there)."""
        if self.bar is not None:
            self.bar.update(n)
            if postfix is not None:
                self.bar.set_postfix_str(postfix, refresh=False)

    def advance_to(self, n: int, *, postfix: str | None = None) -> None:
        """Set the bar to ``n`` done (for callbacks that report a position, not a step)."""
        if self.bar is not None:
            self.update(n - self.bar.n, postfix=postfix)

    def stage(self, text: str) -> None:
        """One finished stage: a line off a terminal (the bar shows it on one)."""
        if self.enabled and self.bar is None:
            print(f"{self.desc}: {text}", file=self.stream, flush=True)

    def note(self, text: str) -> None:
        """A line that must be seen either way (it does not break the bar)."""
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

"""Output folders of the CLI: checked before the work, rescued after it.

- :func:`writable_folder`: create the folder a command writes and prove it writable
  before anything moves or trains (a file in the way, ``FILE/sub``, ``/proc/x``, a
  read-only place are one-line errors, exit 2).
- :func:`save_with_rescue`: write the result; if that fails (disk full, the folder
  removed while the robot moved), write it to a rescue folder in the system's temporary
  folder instead, and say which.
- :class:`DeferSignals`: Ctrl-C and SIGTERM during a save wait until it is done.
"""

from __future__ import annotations

import os
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path

from kinlearn.errors import ConfigError, InputError, RuntimeFailure, Terminated


def writable_folder(
    out: Path, *, option: str, what: str, error: type[InputError] = ConfigError
) -> bool:
    """Create ``out`` (and its parents) and write a probe file in it; ``error`` (naming
    ``out`` and ``option``) if that fails. Returns whether the folder was created here."""
    if out.exists() and not out.is_dir():
        raise error("exists and is not a folder", file=out, field=option)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise error(f"cannot write {what}: {err.strerror or err}", file=out, field=option) from None
    return created


def remove_if_empty(out: Path) -> None:
    """Undo :func:`writable_folder` when nothing was written."""
    try:
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
    except OSError:
        pass


def _reason(err: OSError) -> str:
    return f"{err.strerror or err}" + (f" ({err.filename})" if err.filename else "")


def save_with_rescue(
    out: Path, write: Callable[[Path], object], *, option: str = "--output"
) -> tuple[Path, str | None]:
    """``write(out)``; if it raises ``OSError``, ``write(rescue)`` into a new folder
    ``<tmp>/kinlearn-rescue-<name>-XXXX``.

    Returns the folder the result is in and why ``out`` failed (None: it did not).
    """
    try:
        write(out)
        return out, None
    except OSError as err:
        reason = _reason(err)
    rescue = Path(tempfile.mkdtemp(prefix=f"kinlearn-rescue-{out.name}-"))
    try:
        write(rescue)
    except OSError as err:
        remove_if_empty(rescue)
        # a failure while running (exit 1), not bad input: the result is lost, say why
        raise RuntimeFailure(
            f"{out}: {option}: cannot save ({reason}), nor in the rescue folder {rescue}: "
            f"{_reason(err)}"
        ) from None
    return rescue, reason


class DeferSignals:
    """Ctrl-C and SIGTERM inside the block take effect when it ends (main thread only)."""

    def __enter__(self) -> DeferSignals:
        self.caught: list[int] = []
        self.previous = {}
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, lambda s, f: self.caught.append(s))
        except ValueError:  # not the main thread: nothing to defer
            pass
        return self

    def __exit__(self, *exc) -> bool:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        if exc[0] is None and self.caught:
            raise Terminated if self.caught[0] == signal.SIGTERM else KeyboardInterrupt
        return False

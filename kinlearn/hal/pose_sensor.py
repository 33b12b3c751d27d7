"""The ``PoseSensor`` interface: a tip tracker, separate from the robot.

On real hardware the joints (over CAN, say) and the tip tracker (an optical or
electromagnetic tracker, over Zenoh, say) are different devices, so the HAL
keeps them apart. Lifecycle: ``configure()`` → ``read()`` … → ``close()``; a
sensor never moves anything, so it has no activation.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from kinlearn.errors import LifecycleError
from kinlearn.hal.samples import PoseSample


class PoseSensor(ABC):
    def __init__(self) -> None:
        self._configured = False
        self._closed = False

    def configure(self) -> None:
        if self._closed:
            raise LifecycleError("pose sensor is closed")
        if not self._configured:
            self._configure()
            self._configured = True

    def read(self) -> PoseSample:
        if not self._configured or self._closed:
            raise LifecycleError("pose sensor read() before configure() or after close()")
        return self._read()

    def read_since(self, seq: int) -> list[PoseSample]:
        """Every pose with a ``seq`` above ``seq`` still held, oldest first (see ``Robot``)."""
        if not self._configured or self._closed:
            raise LifecycleError("pose sensor read_since() before configure() or after close()")
        return self._read_since(seq)

    def close(self) -> None:
        if not self._closed:
            self._close()
            self._closed = True

    def __enter__(self) -> PoseSensor:
        self.configure()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _configure(self) -> None:
        """Open the transport (default: nothing to do)."""

    @abstractmethod
    def _read(self) -> PoseSample: ...

    def _read_since(self, seq: int) -> list[PoseSample]:
        """Default: no history, the newest pose."""
        return [self._read()]

    def _close(self) -> None:
        """Release the transport (default: nothing to do)."""

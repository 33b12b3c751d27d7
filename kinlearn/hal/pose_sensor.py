"""The ``PoseSensor`` interface: a tip tracker, separate from the robot.

On real hardware the joints (over CAN, say) and the tip tracker (an optical or
electromagnetic tracker, over Zenoh, say) are different devices, so the HAL
keeps them apart. Lifecycle: ``configure()`` → ``read()`` … → ``close()``; a
sensor never moves anything, so it has no activation.

Two kinds, told apart by :attr:`PoseSensor.own_clock`:

- ``own_clock = False``: the pose is read with the robot's state, stamped on the robot's
  clock at the reading's instant (the simulated ideal trackers, a driver's cycle pose);
- ``own_clock = True``: a motion-capture system with its own rate and clock; its samples
  carry their stamp on that clock (latency included) and their frame number as ``seq``,
  and :meth:`read_since` returns every frame since the last one seen. Its clock against
  the robot's is estimated from the data by ``kinlearn collect``.

:attr:`frame` is the id of the frame the poses are in (``"base"``: the robot base).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from kinlearn.errors import LifecycleError
from kinlearn.hal.samples import PoseSample


class PoseSensor(ABC):
    #: True for a tracker with its own clock and rate (see the module docstring).
    own_clock: bool = False

    @property
    def frame(self) -> str:
        """Id of the frame the poses are in (``"base"``: the robot's base frame)."""
        return "base"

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

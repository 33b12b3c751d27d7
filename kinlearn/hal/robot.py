"""The ``Robot`` interface: an explicit ros2_control-style lifecycle.

::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
         ACTIVE --deactivate()--> INACTIVE --close()--> FINALIZED

``read()`` works once configured; ``write()`` only while ACTIVE. ``activate()``
starts from the *measured* state: the hold target and the reference for the
first command's step check are the values just read, so the first command
cannot jump. ``write()`` never clips: a command outside the position limits,
or one that moves further in one control period than the velocity limit
allows, or one outside the description's feasible set (a tendon robot's pretension and
strain limits, :mod:`kinlearn.hal.feasible_set`), raises
:class:`~kinlearn.errors.LimitError` and nothing is sent.

Backends implement the ``_configure``/``_activate``/``_read``/``_write``/
``_deactivate``/``_close`` hooks; the checks live here, once.

Timing: a *lockstep* backend (``realtime = False``, the simulators) advances its
clock by one control period per ``write()``, as fast as the host can; a real-time
backend (drivers) runs on its own clock and ``write()`` must be called at the
control period.
"""

from __future__ import annotations

import enum
import logging
from abc import ABC, abstractmethod

import numpy as np

from kinlearn.errors import LifecycleError, LimitError
from kinlearn.hal.description import RobotDescription
from kinlearn.hal.samples import Command, JointSample

log = logging.getLogger(__name__)


class LifecycleState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


class Robot(ABC):
    """A robot that takes position commands and reports measured control values."""

    #: False for lockstep simulators: ``write()`` advances time by one control period.
    realtime: bool = True
    #: A command may move ``velocity * control_period * step_tolerance`` per write.
    step_tolerance: float = 1.05

    def __init__(self) -> None:
        self._state = LifecycleState.UNCONFIGURED
        self._description: RobotDescription | None = None
        self._last_command: np.ndarray | None = None

    # -- lifecycle --------------------------------------------------------------
    @property
    def state(self) -> LifecycleState:
        return self._state

    @property
    def description(self) -> RobotDescription:
        if self._description is None:
            raise LifecycleError("robot is not configured: call configure() first")
        return self._description

    @property
    def last_command(self) -> np.ndarray | None:
        return None if self._last_command is None else self._last_command.copy()

    def configure(self) -> RobotDescription:
        if self._state is not LifecycleState.UNCONFIGURED:
            raise LifecycleError(f"configure() in state {self._state.value}")
        self._description = self._configure()
        self._state = LifecycleState.INACTIVE
        log.debug("configured %s", self._description.name)
        return self._description

    def activate(self) -> JointSample:
        """Go ACTIVE, holding the measured state; returns that measurement."""
        if self._state is not LifecycleState.INACTIVE:
            raise LifecycleError(f"activate() in state {self._state.value}")
        measured = self._read()
        if not measured.valid or not np.all(np.isfinite(measured.theta)):
            # Try a few more reads: one dropped sample must not block activation.
            for _ in range(10):
                measured = self._read()
                if measured.valid and np.all(np.isfinite(measured.theta)):
                    break
            else:
                raise LifecycleError("cannot activate: no valid measured state")
        d = self.description
        hold = np.clip(measured.theta, d.lower, d.upper)
        if d.feasible is not None and not d.feasible.contains(hold):
            # a reading's noise may leave the set near its edge: hold the nearest inside
            hold = d.feasible.project(hold, lower=d.lower, upper=d.upper)
        self._activate(hold)
        self._last_command = hold.copy()
        self._state = LifecycleState.ACTIVE
        return measured

    def read(self) -> JointSample:
        if self._state not in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
            raise LifecycleError(f"read() in state {self._state.value}")
        return self._read()

    def read_since(self, seq: int) -> list[JointSample]:
        """Every reading with a ``seq`` above ``seq`` that the backend still holds, oldest first.

        A streaming backend (a driver) keeps a short history, so a caller that was
        descheduled for a few control periods still gets each cycle's reading; one
        without a history returns its newest reading (which may be one already seen:
        callers merge by time, see ``SampleMerger``).
        """
        if self._state not in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
            raise LifecycleError(f"read_since() in state {self._state.value}")
        return self._read_since(seq)

    def write(self, command: Command | np.ndarray) -> None:
        if self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(
                f"write() refused: robot is {self._state.value}, not active (call activate())"
            )
        theta = command.theta if isinstance(command, Command) else np.asarray(command, float)
        self.check_command(theta)
        self._write(theta)
        self._last_command = np.array(theta, dtype=np.float64)

    def deactivate(self) -> None:
        if self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(f"deactivate() in state {self._state.value}")
        self._deactivate()
        self._state = LifecycleState.INACTIVE

    def close(self) -> None:
        if self._state is LifecycleState.FINALIZED:
            return
        if self._state is LifecycleState.ACTIVE:
            try:
                self._deactivate()
            except Exception:  # closing must not mask the original error
                log.exception("deactivate during close failed")
        self._close()
        self._state = LifecycleState.FINALIZED

    def __enter__(self) -> Robot:
        if self._state is LifecycleState.UNCONFIGURED:
            self.configure()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- checks -----------------------------------------------------------------
    def check_command(self, theta: np.ndarray) -> None:
        """Raise ``LimitError`` unless ``theta`` is finite, in range and one step away."""
        d = self.description
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (d.dof,):
            raise LimitError(f"command has shape {theta.shape}, expected ({d.dof},)")
        lo, hi, max_step = self._bounds()
        feasible = d.feasible
        # Fast path (one cycle at 1 kHz must stay cheap): all checks in one pass;
        # NaN fails every comparison, so it lands in the slow path too.
        if self._last_command is None:
            if np.all((theta >= lo) & (theta <= hi)) and (
                feasible is None or feasible.contains(theta)
            ):
                return
        elif np.all(
            (theta >= lo) & (theta <= hi) & (np.abs(theta - self._last_command) <= max_step)
        ) and (feasible is None or feasible.contains(theta)):
            return
        if not np.all(np.isfinite(theta)):
            raise LimitError("command contains NaN or inf")
        bad = np.flatnonzero((theta < lo) | (theta > hi))
        if bad.size:
            i = int(bad[0])
            raise LimitError(
                f"command {d.control_names[i]}={theta[i]:.6g} outside "
                f"[{d.lower[i]:.6g}, {d.upper[i]:.6g}] {d.units[i]}"
            )
        if feasible is not None and not feasible.contains(theta):
            raise LimitError(f"command outside the feasible set: {feasible.first_violation(theta)}")
        step = np.abs(theta - self._last_command)
        i = int(np.flatnonzero(step > max_step)[0])
        raise LimitError(
            f"command {d.control_names[i]} jumps {step[i]:.6g} {d.units[i]} in one "
            f"control period; the velocity limit allows {max_step[i]:.6g}"
        )

    def _bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position bounds and the largest step per write, cached per description."""
        d = self.description
        cached = getattr(self, "_bounds_cache", None)
        if cached is None or cached[0] is not d:
            tol = 1e-9
            max_step = d.velocity * d.control_period * self.step_tolerance + tol
            cached = (d, d.lower - tol, d.upper + tol, max_step)
            self._bounds_cache = cached
        return cached[1], cached[2], cached[3]

    # -- backend hooks ----------------------------------------------------------
    @abstractmethod
    def _configure(self) -> RobotDescription: ...

    @abstractmethod
    def _activate(self, hold: np.ndarray) -> None: ...

    @abstractmethod
    def _read(self) -> JointSample: ...

    @abstractmethod
    def _write(self, theta: np.ndarray) -> None: ...

    def _read_since(self, seq: int) -> list[JointSample]:
        """Default: no history, the newest reading."""
        return [self._read()]

    def _deactivate(self) -> None:
        """Stop following commands and hold position (default: nothing to do)."""

    def _close(self) -> None:
        """Release the transport (default: nothing to do)."""

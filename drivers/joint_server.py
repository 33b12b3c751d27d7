"""The transport-independent heart of a driver: a simulated robot served in real time.

``JointServer`` owns one configured robot (a lockstep simulator or any ``Robot``) and
applies what transports hand it, with the safety rules on the driver side:

- every joint holds its position unless a client has *activated* it; a joint owned
  by one client refuses activation and commands from any other (counted);
- a command is accepted only if finite, inside the position limits and within
  ``max_step_periods`` control periods of travel (at the velocity limit) of the
  position last sent to the robot; otherwise it is rejected and counted;
- each cycle moves the robot towards the accepted target by at most
  ``velocity · period`` per joint (a rate limiter), so no command can make it jump;
- the watchdog: a joint whose owner sent nothing for ``watchdog`` seconds is halted
  (target := current position) and released; the trip is counted and reported.

The transport (Zenoh, CAN) calls :meth:`activate`, :meth:`deactivate` and
:meth:`submit` from its receive threads and :meth:`run` drives the cycle: step once
per control period on a sleep-until-deadline clock, holding the last command when
none arrived, then call the transport's publish function.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.robot import LifecycleState, Robot
from kinlearn.hal.samples import JointSample, PoseSample

log = logging.getLogger(__name__)

_PR_SET_TIMERSLACK = 29


def precise_timers(slack_ns: int = 1000) -> bool:
    """Set this thread's timer slack to ``slack_ns`` (Linux ``prctl``); False elsewhere.

    A normal thread's timed sleeps may end up to 50 µs late by design (the kernel
    groups wake-ups); 1 µs makes a cycle's sleep end at its deadline plus the
    scheduler's wake-up latency, without a busy-wait.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


@dataclass
class ServerStats:
    """Counters a driver reports (``/stats`` queryable, ``--stats`` file)."""

    cycles: int = 0
    late_cycles: int = 0
    max_lateness: float = 0.0
    accepted: int = 0
    superseded: int = 0  # accepted commands replaced before a cycle applied them
    command_gaps: int = 0  # commands missing in an owner's sequence
    stale: int = 0
    malformed: int = 0
    rejected: int = 0  # commands of a client that does not own the joint
    forged: int = 0  # messages naming the owner's session that fail its MAC
    conflicts: int = 0  # CAN: two senders under one master id (halted)
    impostors: int = 0  # CAN: frames on an id this driver transmits (halted)
    refused_activations: int = 0
    activations: int = 0
    watchdog_trips: int = 0
    faults: int = 0
    tx_errors: int = 0  # frames the transport could not send (a full CAN transmit queue)
    rtt: list[float] = field(default_factory=list)  # state publish -> answering command, s

    def as_dict(self) -> dict:
        rtt = np.asarray(self.rtt[-100_000:])
        out = {k: v for k, v in self.__dict__.items() if k != "rtt"}
        out["rtt_count"] = int(rtt.size)
        if rtt.size:
            out["rtt_median"] = float(np.median(rtt))
            out["rtt_p99"] = float(np.percentile(rtt, 99))
            out["rtt_max"] = float(rtt.max())
        return out


@dataclass(frozen=True)
class Cycle:
    """What one cycle produced, for the transport to publish."""

    joints: JointSample
    pose: PoseSample | None  # a robot-clock tracker's pose of this cycle
    owner: np.ndarray  # per joint, 0 = none
    watchdog: np.ndarray  # per joint, tripped since its last activation
    fault: bool
    ack: int  # transport-defined id of the last command applied
    #: an own-clock tracker's (motion capture) frames that arrived since the last cycle,
    #: with their own stamps and frame numbers
    frames: tuple[PoseSample, ...] = ()


class JointServer:
    def __init__(
        self,
        robot: Robot,
        sensor: PoseSensor | None = None,
        *,
        watchdog: float = 0.2,
        max_step_periods: float = 4.0,
        late_tolerance: float = 0.5,
    ) -> None:
        self.robot = robot
        self.sensor = sensor
        self._frame_seen = 0  # newest frame number forwarded (own-clock trackers)
        if robot.state is LifecycleState.UNCONFIGURED:
            robot.configure()
        if sensor is not None:
            sensor.configure()
        self.description = robot.description
        d = self.description
        self.period = d.control_period
        self.watchdog = float(watchdog)
        self.max_step = d.velocity * d.control_period * max_step_periods
        self.rate_step = d.velocity * d.control_period
        self.late_tolerance = late_tolerance * self.period
        self.stats = ServerStats()
        self._lock = threading.Lock()
        n = d.dof
        first = robot.activate()
        self._sent = np.clip(np.asarray(first.theta, float), d.lower, d.upper)
        self._target = self._sent.copy()
        self._owner = np.zeros(n, dtype=np.uint64)
        self._last_cmd = np.zeros(n)
        self._watchdog = np.zeros(n, dtype=bool)
        self._pending = np.zeros(n, dtype=bool)
        self._ack = 0
        self._fault = False
        self._stop = threading.Event()
        self._idle = threading.Event()  # set while no thread is inside run()
        self._idle.set()
        self._runner: int | None = None
        self.publish_times: dict[int, float] = {}  # transport cycle id -> publish time

    # -- ownership ----------------------------------------------------------------
    def _joints(self, joints) -> np.ndarray:
        return np.arange(self.description.dof) if joints is None else np.asarray(joints, int)

    def activate(self, client: int, joints=None) -> bool:
        """Give ``joints`` (default all) to ``client``; False if another client owns one."""
        j = self._joints(joints)
        with self._lock:
            owners = self._owner[j]
            if ((owners != 0) & (owners != client)).any():
                self.stats.refused_activations += 1
                log.warning("client %x refused: joints owned by another client", client)
                return False
            fresh = owners != client
            self._owner[j] = client
            self._target[j[fresh]] = self._sent[j[fresh]]
            self._watchdog[j[fresh]] = False
            self._last_cmd[j] = time.monotonic()
            if fresh.any():
                self.stats.activations += 1
                log.info("client %x activated joints %s", client, j[fresh].tolist())
            return True

    def deactivate(self, client: int, joints=None) -> bool:
        j = self._joints(joints)
        with self._lock:
            mine = j[self._owner[j] == client]
            if mine.size == 0:
                return False
            self._owner[mine] = 0
            self._target[mine] = self._sent[mine]  # hold where it is
            log.info("client %x deactivated joints %s", client, mine.tolist())
            return True

    def owner_of(self, joint: int) -> int:
        return int(self._owner[joint])

    # -- commands -----------------------------------------------------------------
    def submit(self, client: int, values, joints=None, *, ack: int = 0) -> str | None:
        """Accept target positions for ``joints`` from ``client``; returns a reason if refused.

        Called once a frame from the receive threads (7 times a cycle on CAN), so the
        checks use ndarray methods: ``np.any``/``np.all`` cost several µs each here.
        """
        j = self._joints(joints)
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        d = self.description
        with self._lock:
            if values.shape != j.shape:
                self.stats.malformed += 1
                return "wrong number of values"
            if (self._owner[j] != client).any():
                self.stats.rejected += 1
                return "not activated by this client"
            if not np.isfinite(values).all():
                self.stats.rejected += 1
                return "not finite"
            if (values < d.lower[j] - 1e-9).any() or (values > d.upper[j] + 1e-9).any():
                self.stats.rejected += 1
                return "outside the position limits"
            if (np.abs(values - self._sent[j]) > self.max_step[j] + 1e-12).any():
                self.stats.rejected += 1
                return "jumps further than the velocity limit allows"
            self.stats.superseded += int(self._pending[j].any())
            self._target[j] = values
            self._pending[j] = True
            self._last_cmd[j] = time.monotonic()
            self._ack = ack
            self.stats.accepted += 1
            return None

    def count(self, counter: str) -> None:
        """Add one to the ``ServerStats`` field ``counter``."""
        with self._lock:
            setattr(self.stats, counter, getattr(self.stats, counter) + 1)

    def halt(self, joints=None, *, why: str) -> list[int]:
        """Hold ``joints`` (default all) where they are and release their owners.

        The reaction to evidence that a joint's commands cannot be trusted (two senders
        under one id on a bus): stopping is safe, following either sender is not.
        Returns the joints that had an owner.
        """
        j = self._joints(joints)
        with self._lock:
            owned = j[self._owner[j] != 0]
            self._owner[j] = 0
            self._target[j] = self._sent[j]
            self._pending[j] = False
        if owned.size:
            log.warning("halting joints %s: %s", owned.tolist(), why)
        return owned.tolist()

    def record_rtt(self, cycle_id: int, now: float) -> None:
        sent = self.publish_times.get(cycle_id)
        if sent is not None:
            self.stats.rtt.append(now - sent)

    # -- the cycle ----------------------------------------------------------------
    def step(self) -> Cycle:
        now = time.monotonic()
        with self._lock:
            owned = self._owner != 0
            expired = owned & (now - self._last_cmd > self.watchdog)
            if expired.any():
                self.stats.watchdog_trips += 1
                log.warning("watchdog: no command for %.3f s; halting", self.watchdog)
                self._owner[expired] = 0
                self._watchdog[expired] = True
                self._target[expired] = self._sent[expired]
            step = np.clip(self._target - self._sent, -self.rate_step, self.rate_step)
            command = np.clip(self._sent + step, self.description.lower, self.description.upper)
            self._pending[:] = False
            ack = self._ack
        try:
            self.robot.write(command)
            self._sent = command
            joints = self.robot.read()
            pose, frames = None, ()
            if self.sensor is not None and self.sensor.own_clock:
                frames = tuple(self.sensor.read_since(self._frame_seen))
                if frames:
                    self._frame_seen = frames[-1].seq
            elif self.sensor is not None:
                pose = self.sensor.read()
            fault = False
        except Exception:  # the driver never dies of its robot: it holds and reports
            log.exception("robot step failed; holding")
            self.stats.faults += 1
            joints = JointSample(t=now, theta=self._sent, valid=False)
            pose, frames = None, ()
            fault = True
        self.stats.cycles += 1
        return Cycle(joints, pose, self._owner.copy(), self._watchdog.copy(), fault, ack, frames)

    def run(self, publish: Callable[[Cycle], None], *, duration: float | None = None) -> None:
        """Step once a control period on a real-time clock until :meth:`stop` or ``duration`` s.

        The thread sleeps until each deadline and never busy-waits: a spinning cycle
        thread takes the GIL from the receive threads (each spin hands it back and
        forth) and, under SCHED_FIFO, can starve the host. Lateness is what the sleep
        overshoots; :func:`precise_timers` keeps that near the scheduler's wake-up time.
        """
        self._runner = threading.get_ident()
        self._idle.clear()
        try:
            self._run(publish, duration)
        finally:
            self._runner = None
            self._idle.set()

    def _run(self, publish: Callable[[Cycle], None], duration: float | None) -> None:
        precise_timers()
        start = time.perf_counter()
        deadline = start
        end = None if duration is None else start + duration
        while not self._stop.is_set():
            lateness = time.perf_counter() - deadline
            if lateness > self.late_tolerance:
                self.stats.late_cycles += 1
            self.stats.max_lateness = max(self.stats.max_lateness, lateness)
            cycle = self.step()
            try:
                publish(cycle)
            except Exception:
                log.exception("publishing the state failed")
            deadline += self.period
            now = time.perf_counter()
            if now - deadline > self.period:  # fell behind by a whole cycle: do not burst
                deadline = now
            if end is not None and now >= end:
                break
            rest = deadline - now
            if rest > 0:
                self._stop.wait(rest)

    #: how long :meth:`stop` waits for the cycle in progress (a cycle takes one period)
    STOP_WAIT = 1.0

    def stop(self) -> None:
        """Stop :meth:`run`; from another thread, return once its cycle in progress has
        finished, so the caller may release what ``publish`` uses (zenoh handles refuse use
        from two threads at once)."""
        self._stop.set()
        if self._runner is not None and self._runner != threading.get_ident():
            if not self._idle.wait(self.STOP_WAIT):
                log.warning("the serving loop did not stop within %.1f s", self.STOP_WAIT)

    def close(self) -> None:
        self.stop()
        try:
            self.robot.close()
        finally:
            if self.sensor is not None:
                self.sensor.close()

"""Real-time scheduling of a driver or client process (``--rt-priority``).

Linux only: ``SCHED_FIFO`` via ``sched_setscheduler`` (needs ``CAP_SYS_NICE`` or root), with
``RLIMIT_RTTIME`` as the guard against a real-time thread that never blocks.
"""

from __future__ import annotations

import logging
import os
import signal
import sys

from kinlearn.errors import ConfigError

log = logging.getLogger(__name__)

RT_CPU_LIMIT = 0.2  # s a SCHED_FIFO thread may run without blocking before SIGXCPU


def set_realtime_priority(priority: int) -> None:
    """SCHED_FIFO for this thread and the threads it starts later (transport threads).

    Also shortens Python's thread switch interval (5 ms by default): the cycle thread
    must get the GIL back from the receive threads well within one control period.

    Under SCHED_FIFO a thread that never blocks starves every normal process on its
    core (seen here: the host stalled). Nothing in the drivers busy-waits any more,
    and as a guard ``RLIMIT_RTTIME`` caps the CPU time a real-time thread may take
    without blocking: past ``RT_CPU_LIMIT`` s the process gets SIGXCPU and drops all
    its threads to normal scheduling (logged); past 1 s the kernel kills it (the
    client then sees a silent driver and stops).
    """
    sys.setswitchinterval(0.0002)
    if priority <= 0:
        return
    try:
        import resource

        soft = int(RT_CPU_LIMIT * 1e6)
        resource.setrlimit(resource.RLIMIT_RTTIME, (soft, 1_000_000))
        signal.signal(signal.SIGXCPU, _drop_realtime)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError, ValueError) as err:
        raise ConfigError(
            f"cannot set SCHED_FIFO priority {priority}: {err}", field="--rt-priority"
        ) from None


def _drop_realtime(signum, frame) -> None:
    """SIGXCPU: a real-time thread ran too long without blocking; demote every thread."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    log.warning(
        "a SCHED_FIFO thread ran %g s without blocking; all threads now use normal scheduling",
        RT_CPU_LIMIT,
    )

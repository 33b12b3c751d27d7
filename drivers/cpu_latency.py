"""``CpuLatencyRequest``: hold a PM QoS CPU wake-up latency limit while a driver runs.

An idle CPU sleeps in an idle state; waking it (a timer for the next control period,
a packet for a receive thread) costs that state's exit latency. On a virtual machine
the idle state is a halt that exits to the hypervisor, and this machine measured the
cost: a bare zenoh ping-pong between two Python processes took a median 309 µs with
the CPUs free to halt and 157 µs with the limit at 0 µs (CPUs poll when idle).

Linux takes the limit from ``/dev/cpu_dma_latency``: write a 32-bit integer in µs
and keep the file open; the kernel drops the request when the file is closed (also
when the process dies). This is the standard real-time host setting (``cyclictest``
holds it by default). It is system-wide: on one host, the driver's request also
covers a client on the same machine; a client on another host holds its own
(``backend_options.cpu_latency`` of the ``zenoh`` and ``can`` backends, from
``configure()`` to ``close()``). It costs power: idle CPUs spin instead of sleeping,
so it is only held when asked.
"""

from __future__ import annotations

import logging
import os
import struct

from kinlearn.errors import ConfigError

log = logging.getLogger(__name__)

DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """Keep the CPUs' wake-up latency at most ``microseconds`` until :meth:`close`.

    Raises ``ConfigError`` (naming ``field``, and ``file`` if given) if the device cannot
    be opened, typically for lack of permission: it is root-only unless a udev rule
    opens it up.
    """

    def __init__(
        self,
        microseconds: int,
        *,
        device: str = DEVICE,
        field: str = "--cpu-latency",
        file: str | None = None,
    ):
        if microseconds < 0:
            raise ConfigError(f"{microseconds} µs: must be >= 0", field=field, file=file)
        self.microseconds = microseconds
        self.device = device
        self._fd: int | None = None
        try:
            self._fd = os.open(device, os.O_WRONLY)
            os.write(self._fd, struct.pack("=i", microseconds))
        except OSError as err:
            self.close()
            raise ConfigError(
                f"cannot hold a CPU latency limit: {device}: {err.strerror}",
                field=field,
                file=file,
            ) from None
        log.info("holding a CPU wake-up latency limit of %d µs (%s)", microseconds, device)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        """Drop the request (closing the file is what ends it)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @classmethod
    def for_backend(cls, microseconds: int | None, *, file) -> CpuLatencyRequest | None:
        """A client backend's ``backend_options.cpu_latency`` (None: not asked)."""
        if microseconds is None:
            return None
        return cls(microseconds, field="backend_options.cpu_latency", file=file)

    def __enter__(self) -> CpuLatencyRequest:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""python-can's ``serial`` framing, read in chunks: ``BufferedSerialBus`` and ``PtyBus``.

python-can's ``serial`` interface frames each CAN frame as
``0xAA | timestamp u32 LE (ms) | dlc u8 | arbitration id u32 LE (+ flag bits) | data | 0xBB``.
Its ``SerialBus`` reads a frame with six blocking ``read()`` calls (1, 4, 1, 4, dlc and
1 bytes), each a ``select`` + ``read`` that releases and re-takes the GIL: about 19 µs
of CPU a frame here, and under load every hand-over may wait for another thread's
GIL slice, so a cycle of 8 frames arrived hundreds of µs (p99: ms) after it was sent.
It also writes frame by frame, and with ``write_timeout=0`` (the driver's "never
block the cycle") pyserial silently truncates a partial write, cutting a frame in
half on the wire.

The buses here speak the same bytes (so either end may be python-can's own
``SerialBus``) but read whatever is waiting in one ``os.read`` and parse every
frame in it, write a batch of frames in one ``os.write``, and never cut a frame: a
frame a full pty could only take part of is finished first at the next send; frames
not started before the send timeout are dropped whole and reported, as a CAN
controller with a full transmit queue would.

- :class:`BufferedSerialBus`: python-can's ``SerialBus`` (port opened and configured
  by python-can and pyserial) with the chunked reader and batched writer;
- :class:`PtyBus`: the same on a raw file descriptor, for hosts without pyserial.

Classic frames only (``dlc <= 8``).
"""

from __future__ import annotations

import os
import select
import struct
import time
import tty
from itertools import accumulate

import can

_EFF_FLAG = 0x80000000
_RTR_FLAG = 0x40000000
_ERR_FLAG = 0x20000000
_HEAD = struct.Struct("<BIBI")  # 0xAA, timestamp, dlc, id
_READ_CHUNK = 65536


def encode_frame(msg: can.Message) -> bytes:
    """One frame in python-can's serial framing."""
    if msg.dlc > 8 or msg.is_fd:
        raise can.CanOperationError("the serial framing carries classic frames only")
    arb = msg.arbitration_id
    if msg.is_extended_id:
        arb = (arb & 0x1FFFFFFF) | _EFF_FLAG
    else:
        arb &= 0x7FF
    if msg.is_remote_frame:
        arb |= _RTR_FLAG
    if msg.is_error_frame:
        arb |= _ERR_FLAG
    stamp = int(msg.timestamp * 1000) & 0xFFFFFFFF
    return _HEAD.pack(0xAA, stamp, msg.dlc, arb) + bytes(msg.data) + b"\xbb"


def parse_frame(buf: bytearray) -> can.Message | None:
    """Take the first complete frame off ``buf``; None if none is complete yet.

    Garbage (stray bytes, a bad DLC or delimiter) is removed and raised as
    ``CanOperationError``, so the caller counts it and calls again to resynchronise.
    """
    start = buf.find(0xAA)
    if start < 0:
        n = len(buf)
        buf.clear()
        if n:
            raise can.CanOperationError(f"{n} stray bytes")
        return None
    if start:
        del buf[:start]
        raise can.CanOperationError(f"{start} stray bytes before a frame")
    if len(buf) < _HEAD.size:
        return None
    _, _stamp, dlc, arb = _HEAD.unpack_from(buf)
    if dlc > 8:
        del buf[:1]
        raise can.CanOperationError("received DLC exceeds 8 bytes")
    end = _HEAD.size + dlc
    if len(buf) < end + 1:
        return None
    if buf[end] != 0xBB:
        del buf[:1]
        raise can.CanOperationError("invalid delimiter byte")
    data = bytes(buf[_HEAD.size : end])
    del buf[: end + 1]
    extended = bool(arb & _EFF_FLAG)
    return can.Message(
        timestamp=time.time(),
        arbitration_id=arb & (0x1FFFFFFF if extended else 0x7FF),
        is_extended_id=extended,
        is_remote_frame=bool(arb & _RTR_FLAG),
        is_error_frame=bool(arb & _ERR_FLAG),
        dlc=dlc,
        data=data,
    )


class _ChunkedFraming:
    """Chunked receive and whole-frame batched send on a non-blocking fd (a mix-in)."""

    _rx_buf: bytearray
    _tx_rest: bytes  # the unsent tail of a frame already started on the wire
    _write_timeout: float
    dropped_frames: int

    def _framing_init(self, write_timeout: float) -> None:
        self._rx_buf = bytearray()
        self._tx_rest = b""
        self._write_timeout = float(write_timeout)
        self.dropped_frames = 0

    def _fd(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    # -- receive ------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None):
        msg = parse_frame(self._rx_buf)
        if msg is not None:
            return msg, False
        fd = self._fd()
        if select.select([fd], [], [], timeout)[0]:
            try:
                chunk = os.read(fd, _READ_CHUNK)
            except BlockingIOError:
                chunk = b""
            except OSError as err:
                raise can.CanOperationError(f"serial read failed: {err}") from None
            if not chunk:
                # Readable yet empty: the other end hung up. Raise (the caller backs
                # off) rather than return to a select that fires at once, forever.
                raise can.CanOperationError("serial port hung up (readable, no data)")
            self._rx_buf += chunk
            msg = parse_frame(self._rx_buf)
        return msg, False

    # -- send ---------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send_frames([encode_frame(msg)], timeout)

    def send_batch(self, msgs, timeout: float | None = None) -> None:
        """Several frames in one write (one syscall, one wake-up of the reader)."""
        self._send_frames([encode_frame(m) for m in msgs], timeout)

    def _send_frames(self, frames: list[bytes], timeout: float | None) -> None:
        parts = [self._tx_rest, *frames] if self._tx_rest else frames
        data = b"".join(parts)
        ends = list(accumulate(len(p) for p in parts))
        self._tx_rest = b""
        fd = self._fd()
        wait = self._write_timeout if timeout is None else timeout
        deadline = time.monotonic() + wait
        done = 0
        while done < len(data):
            try:
                done += os.write(fd, memoryview(data)[done:])
                continue
            except BlockingIOError:
                pass
            except OSError as err:
                raise can.CanOperationError(f"serial write failed: {err}") from None
            left = deadline - time.monotonic()
            if left <= 0:
                break
            select.select([], [fd], [], left)
        if done == len(data):
            return
        # Full (nobody reads?): finish the frame the wire has begun, drop the rest whole.
        first_open = next(i for i, end in enumerate(ends) if end > done)
        start = ends[first_open - 1] if first_open else 0
        begun = done > start or (first_open == 0 and parts is not frames)  # the old tail
        if begun:
            self._tx_rest = data[done : ends[first_open]]
            first_open += 1
        dropped = len(parts) - first_open
        if dropped:
            self.dropped_frames += dropped
            raise can.CanOperationError(
                f"serial write: transmit queue full, {dropped} frame(s) dropped"
            )


try:
    from can.interfaces.serial.serial_can import SerialBus
except ImportError:  # pragma: no cover - python-can always ships it
    SerialBus = None


if SerialBus is not None:

    class BufferedSerialBus(_ChunkedFraming, SerialBus):
        """python-can's ``SerialBus`` (pyserial port) with a chunked reader and batched writer."""

        def __init__(self, channel: str, *, write_timeout: float = 0.05, **kwargs) -> None:
            super().__init__(channel, **kwargs)
            self._framing_init(write_timeout)

        def _fd(self) -> int:
            return self._ser.fileno()

        def fileno(self) -> int:
            return self._ser.fileno()


class PtyBus(_ChunkedFraming, can.BusABC):
    """The serial framing on a raw fd (a pty, or a FIFO in a test), without pyserial."""

    def __init__(self, channel: str, *, write_timeout: float = 0.05, **kwargs) -> None:
        self._fdno = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self._fdno)
        except Exception:  # not a tty (a FIFO in a test, say): raw bytes anyway
            pass
        self._framing_init(write_timeout)
        self._channel = channel
        self.channel_info = f"pty {channel}"
        super().__init__(channel=channel, **kwargs)

    def _fd(self) -> int:
        return self._fdno

    def fileno(self) -> int:
        return self._fdno

    def shutdown(self) -> None:
        super().shutdown()
        try:
            os.close(self._fdno)
        except OSError:
            pass

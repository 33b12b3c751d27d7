"""``PtyBus``: python-can's ``serial`` framing on a pty, for hosts without pyserial.

python-can's ``serial`` interface frames each CAN frame as
``0xAA | timestamp u32 LE (ms) | dlc u8 | arbitration id u32 LE (+ flag bits) | data | 0xBB``
and needs the ``pyserial`` package. When that is not installed, :func:`open_bus` uses
this class for ``interface: serial``: the same bytes on the wire (so it talks to
python-can's own serial bus on the other end of a socat pty pair), written with
``os``/``termios``/``select`` only. Classic frames only (``dlc <= 8``).
"""

from __future__ import annotations

import os
import select
import struct
import time
import tty

import can

_EFF_FLAG = 0x80000000
_RTR_FLAG = 0x40000000
_ERR_FLAG = 0x20000000
_HEAD = struct.Struct("<BIBI")  # 0xAA, timestamp, dlc, id


class PtyBus(can.BusABC):
    def __init__(self, channel: str, *, write_timeout: float = 0.05, **kwargs) -> None:
        self._fd = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self._fd)
        except Exception:  # not a tty (a FIFO in a test, say): raw bytes anyway
            pass
        self._buf = bytearray()
        self._write_timeout = write_timeout
        self._channel = channel
        self.channel_info = f"pty {channel}"
        super().__init__(channel=channel, **kwargs)

    @staticmethod
    def _encode(msg: can.Message) -> bytes:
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

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._write(self._encode(msg), timeout)

    def send_batch(self, msgs, timeout: float | None = None) -> None:
        """Several frames in one write (one syscall, one wake-up of the reader)."""
        self._write(b"".join(self._encode(m) for m in msgs), timeout)

    def _write(self, data: bytes, timeout: float | None) -> None:
        deadline = time.monotonic() + (self._write_timeout if timeout is None else timeout)
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._fd, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            except OSError as err:
                raise can.CanOperationError(f"pty write failed: {err}") from None
            left = deadline - time.monotonic()
            if left <= 0:
                raise can.CanOperationError("pty write timed out (nobody reads the other end?)")
            select.select([], [self._fd], [], left)

    def _parse(self) -> can.Message | None:
        buf = self._buf
        start = buf.find(0xAA)
        if start < 0:
            buf.clear()
            return None
        if start:
            del buf[:start]
            raise can.CanOperationError(f"{start} stray bytes before a frame")
        if len(buf) < _HEAD.size:
            return None
        _, stamp, dlc, arb = _HEAD.unpack_from(buf)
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
            channel=self._channel,
        )

    def _recv_internal(self, timeout: float | None):
        msg = self._parse()
        if msg is not None:
            return msg, False
        ready, _, _ = select.select([self._fd], [], [], timeout)
        if ready:
            try:
                chunk = os.read(self._fd, 4096)
            except BlockingIOError:
                chunk = b""
            except OSError as err:
                raise can.CanOperationError(f"pty read failed: {err}") from None
            self._buf += chunk
            msg = self._parse()
        return msg, False

    def fileno(self) -> int:
        return self._fd

    def shutdown(self) -> None:
        super().shutdown()
        try:
            os.close(self._fd)
        except OSError:
            pass

"""The kinlearn CAN protocol: frames declared once in ``kinlearn.dbc``, read with cantools.

Why a DBC and not CANopen: the emulated motor controllers need five small frames
(enable, sync, command, status, heartbeat), not an object dictionary, SDO transfers
and PDO mapping; a DBC states every bit of them in one declarative file that cantools
(installed) reads and that CAN tools (candump decoders, SavvyCAN, …) display. From
CANopen we borrow the COB-ID convention (function code + node id, one node per joint),
the SYNC-then-status cycle and the heartbeat with an NMT state.

Frame ids: ``Enable`` 0x010 and ``Sync`` 0x080 are broadcast; ``Status`` 0x180 + node,
``Command`` 0x200 + node, ``Heartbeat`` 0x700 + node, for nodes 1..127. Every frame
that can move or describe a joint ends in a CRC-8 (SAE J1850) over its id and data,
so a frame on the wrong id or a corrupted one is rejected (AUTOSAR-E2E style).
Scales (1 µrad a count for positions, 10 µs for the sync time) come from the DBC.

Bus load (:func:`bus_load`): per control cycle 1 sync + ``dof`` commands + ``dof``
statuses of 8 bytes, plus ``dof`` heartbeats at 10 Hz. A classic frame of ``n`` bytes
with an 11-bit id takes ``47 + 8n`` bits plus at most ``⌊(34 + 8n − 1)/4⌋`` stuff bits
(135 bits for 8 bytes). For the iiwa14 (7 joints) at its 5 ms period this is
3,070 frames/s ≈ 41 % of classic CAN at 1 Mbit/s, the rate we choose; at 1 kHz it would be
15,070 frames/s ≈ 203 %: it does not fit classic CAN, and CAN FD at 1/5 Mbit/s would be
about 85 % (too tight to be safe), so 1 kHz would need packing several joints per FD frame.
"""

from __future__ import annotations

import enum
import importlib.util
import math
import struct
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import can
import cantools
import numpy as np

from kinlearn.drivers.codec import CodecError

ENABLE_ID = 0x010
SYNC_ID = 0x080
STATUS_BASE = 0x180
COMMAND_BASE = 0x200
HEARTBEAT_BASE = 0x700
MAX_NODE = 127
HEARTBEAT_PERIOD = 0.1

NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F


class StateBit(enum.IntFlag):
    ENABLED = 1
    WATCHDOG = 2
    FAULT = 4
    VALID = 8
    FORGERY = 16  # halted: forged frames seen (two senders under one master id, or on our ids)


def _crc8_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_CRC8 = _crc8_table()


def crc8(frame_id: int, data: bytes) -> int:
    """CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF) over the id (LE16) and ``data``."""
    crc = 0xFF
    for b in (frame_id & 0xFF, (frame_id >> 8) & 0xFF, *data):
        crc = _CRC8[crc ^ b]
    return crc ^ 0xFF


@lru_cache(maxsize=1)
def database() -> cantools.database.can.Database:
    path = resources.files("kinlearn.drivers").joinpath("kinlearn.dbc")
    return cantools.database.load_string(path.read_text(), database_format="dbc")


_INT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h"}
_INT_CODES |= {(32, False): "I", (32, True): "i"}


def int_range(bits: int, *, signed: bool) -> tuple[int, int]:
    """The values a ``bits``-bit two's-complement (or unsigned) integer holds."""
    return (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)


@dataclass(frozen=True)
class FrameLayout:
    """A DBC message compiled to a ``struct`` format: its signals in raw (unscaled) units.

    cantools reads the DBC, and this layout is derived from what it read, so the DBC
    stays the one declaration. cantools' own ``encode(strict=True)`` costs about 12 µs
    a frame in Python (15 frames a cycle at 1 kHz: 0.2 ms of GIL time per side);
    ``struct`` does the same in well under 1 µs. Only messages whose signals are whole
    little-endian bytes compile (all of ``kinlearn.dbc``); ``of`` returns None otherwise,
    and the caller falls back on cantools. Raw ranges are the DBC's minimum/maximum,
    checked as cantools' strict mode does.
    """

    names: tuple[str, ...]
    packer: struct.Struct
    low: tuple[int, ...]
    high: tuple[int, ...]

    @classmethod
    def of(cls, message) -> FrameLayout | None:
        fmt, names, low, high, pos = "<", [], [], [], 0
        for sig in sorted(message.signals, key=lambda s: s.start):
            code = _INT_CODES.get((sig.length, bool(sig.is_signed)))
            if (
                code is None
                or sig.byte_order != "little_endian"
                or sig.is_float
                or sig.is_multiplexer
                or sig.multiplexer_ids
                or sig.start % 8
                or sig.start < pos
            ):
                return None
            fmt += "x" * ((sig.start - pos) // 8) + code
            pos = sig.start + sig.length
            lo, hi = int_range(sig.length, signed=bool(sig.is_signed))
            scale, offset = sig.scale, sig.offset
            if sig.minimum is not None:
                lo = max(lo, math.ceil((sig.minimum - offset) / scale - 1e-6))
            if sig.maximum is not None:
                hi = min(hi, math.floor((sig.maximum - offset) / scale + 1e-6))
            names.append(sig.name)
            low.append(lo)
            high.append(hi)
        if pos > 8 * message.length:
            return None
        fmt += "x" * (message.length - pos // 8)
        return cls(tuple(names), struct.Struct(fmt), tuple(low), tuple(high))

    def encode(self, fields: dict) -> bytearray:
        values = [fields[name] for name in self.names]
        for name, v, lo, hi in zip(self.names, values, self.low, self.high, strict=True):
            if not lo <= v <= hi:
                raise ValueError(f"signal {name}: raw value {v} outside [{lo}, {hi}]")
        return bytearray(self.packer.pack(*values))

    def decode(self, data: bytes) -> dict:
        return dict(zip(self.names, self.packer.unpack(data), strict=True))


@dataclass(frozen=True, slots=True)
class Frame:
    """A decoded kinlearn frame: its DBC message name, node (0 for broadcasts), raw fields."""

    name: str
    node: int
    fields: dict


class CanProtocol:
    """Encode and decode the frames of ``kinlearn.dbc`` (scales taken from the DBC)."""

    def __init__(self) -> None:
        db = database()
        self.enable = db.get_message_by_name("Enable")
        self.sync = db.get_message_by_name("Sync")
        self.status = db.get_message_by_name("Status")
        self.command = db.get_message_by_name("Command")
        self.heartbeat = db.get_message_by_name("Heartbeat")
        self.position_scale = self.command.get_signal_by_name("Position").scale
        self.time_scale = self.sync.get_signal_by_name("Time").scale
        pos = self.command.get_signal_by_name("Position")
        self.position_limit = (pos.minimum, pos.maximum)
        self.layouts = {
            m.name: FrameLayout.of(m)
            for m in (self.enable, self.sync, self.status, self.command, self.heartbeat)
        }
        # Byte offsets of the fields a PreparedCommands patches.
        sig = self.command.get_signal_by_name
        self.command_offsets = tuple(sig(n).start // 8 for n in ("Counter", "Ref", "Crc"))

    # -- encode -------------------------------------------------------------------
    def _frame(self, message, frame_id: int, fields: dict, *, crc: bool) -> can.Message:
        if crc:
            fields["Crc"] = 0
        layout = self.layouts[message.name]
        if layout is not None:
            data = layout.encode(fields)
        else:
            data = bytearray(message.encode(fields, scaling=False, strict=True))
        if crc:
            data[-1] = crc8(frame_id, bytes(data[:-1]))
        return can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=False)

    def _counts(self, position: float) -> int:
        if not math.isfinite(position):
            raise ValueError("position is not finite")
        lo, hi = self.position_limit
        if not lo <= position <= hi:
            raise ValueError(f"position {position} outside the frame's range")
        return int(round(position / self.position_scale))

    def encode_enable(self, node: int, *, master: int, enable: bool) -> can.Message:
        fields = {"Command": 1 if enable else 2, "Node": node, "MasterId": master}
        return self._frame(self.enable, ENABLE_ID, fields, crc=True)

    def encode_sync(self, cycle: int, t: float) -> can.Message:
        ticks = int(round(t / self.time_scale)) & 0xFFFFFFFF
        fields = {"Cycle": cycle & 0xFFFFFFFF, "Time": ticks}
        return self._frame(self.sync, SYNC_ID, fields, crc=False)

    def encode_status(
        self, node: int, position: float, *, counter: int, state: int, ack: int
    ) -> can.Message:
        fields = {
            "Position": self._counts(position) if math.isfinite(position) else 0,
            "Counter": counter & 0xFF,
            "State": int(state) & 0x1F,
            "Ack": ack & 0xFF,
        }
        return self._frame(self.status, STATUS_BASE + node, fields, crc=True)

    def encode_command(
        self, node: int, position: float, *, counter: int, master: int, ref: int
    ) -> can.Message:
        fields = {
            "Position": self._counts(position),
            "Counter": counter & 0xFF,
            "MasterId": master,
            "Ref": ref & 0xFF,
        }
        return self._frame(self.command, COMMAND_BASE + node, fields, crc=True)

    def prepare_commands(self, node_ids, theta, *, master: int) -> PreparedCommands:
        """``Command`` frames for ``node_ids`` at ``theta``, but for Counter, Ref and CRC."""
        return PreparedCommands(self, node_ids, theta, master=master)

    def encode_heartbeat(
        self, node: int, *, nmt: int, owner: int, rejected: int, malformed: int
    ) -> can.Message:
        fields = {
            "NmtState": nmt,
            "Owner": owner & 0xFF,
            "Rejected": rejected & 0xFF,
            "Malformed": malformed & 0xFF,
        }
        return self._frame(self.heartbeat, HEARTBEAT_BASE + node, fields, crc=False)

    # -- decode -------------------------------------------------------------------
    def decode(self, msg: can.Message) -> Frame:
        """Decode one received frame or raise :class:`CodecError`."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            raise CodecError("error, remote or extended-id frame")
        fid = msg.arbitration_id
        data = bytes(msg.data)
        if fid == ENABLE_ID:
            message, node, crc = self.enable, 0, True
        elif fid == SYNC_ID:
            message, node, crc = self.sync, 0, False
        elif STATUS_BASE < fid <= STATUS_BASE + MAX_NODE:
            message, node, crc = self.status, fid - STATUS_BASE, True
        elif COMMAND_BASE < fid <= COMMAND_BASE + MAX_NODE:
            message, node, crc = self.command, fid - COMMAND_BASE, True
        elif HEARTBEAT_BASE < fid <= HEARTBEAT_BASE + MAX_NODE:
            message, node, crc = self.heartbeat, fid - HEARTBEAT_BASE, False
        else:
            raise CodecError(f"unknown frame id 0x{fid:03x}")
        if len(data) != message.length:
            raise CodecError(f"{message.name}: {len(data)} bytes, expected {message.length}")
        if crc and data[-1] != crc8(fid, data[:-1]):
            raise CodecError(f"{message.name}: CRC mismatch")
        layout = self.layouts[message.name]
        try:
            if layout is not None:
                fields = layout.decode(data)
            else:
                fields = message.decode(data, scaling=False, decode_choices=False)
        except Exception as err:  # cantools raises several types
            raise CodecError(f"{message.name}: {err}") from None
        if message is self.enable:
            if fields["Command"] not in (1, 2) or fields["Node"] > MAX_NODE:
                raise CodecError("Enable: bad command or node")
            if fields["MasterId"] == 0:
                raise CodecError("Enable: master id 0 is reserved")
            node = fields["Node"]
        if message is self.command and fields["MasterId"] == 0:
            raise CodecError("Command: master id 0 is reserved")
        return Frame(message.name, node, fields)

    def position(self, counts: int) -> float:
        return counts * self.position_scale

    def time(self, ticks: int) -> float:
        return ticks * self.time_scale


class PreparedCommands:
    """One cycle's ``Command`` frames, encoded (and range-checked) ahead of time.

    The client arms these before it waits for a cycle; its receive thread then only
    sets the Counter and Ref bytes and the CRC (offsets from the DBC) of each frame:
    :meth:`finish` gives byte for byte what ``encode_command`` would.
    """

    __slots__ = ("theta", "_frames", "_counter", "_ref", "_crc")

    def __init__(self, proto: CanProtocol, node_ids, theta, *, master: int):
        self.theta = np.array(theta, dtype=np.float64)
        self._counter, self._ref, self._crc = proto.command_offsets
        self._frames = [
            (COMMAND_BASE + node, bytearray(m.data))
            for node, value in zip(node_ids, self.theta, strict=True)
            for m in [proto.encode_command(node, float(value), counter=0, master=master, ref=0)]
        ]

    def finish(self, counter: int, ref: int) -> list[can.Message]:
        out = []
        for fid, data in self._frames:
            data[self._counter] = counter & 0xFF
            data[self._ref] = ref & 0xFF
            data[self._crc] = crc8(fid, data[: self._crc])
            out.append(can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False))
        return out


def newer(counter: int, last: int | None) -> bool:
    """Rolling 8-bit counter: ``counter`` is 1..127 ahead of ``last`` (None accepts)."""
    return last is None or 0 < (counter - last) % 256 < 128


# -- bus load ------------------------------------------------------------------------
def classic_frame_bits(n_bytes: int) -> int:
    """Worst-case bits of a classic frame, 11-bit id, ``n_bytes`` data, with interframe space."""
    return 47 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4


def fd_frame_time(n_bytes: int, *, bitrate: float, data_bitrate: float) -> float:
    """Approximate worst-case s of a CAN FD frame (11-bit id, bit-rate switch on)."""
    nominal = 17 + 4 + 13  # arbitration + its stuff bits, then CRC delimiter .. interframe
    crc = 17 if n_bytes <= 16 else 21
    data_phase = 1 + 4 + 8 * n_bytes + 4 + crc
    data_phase += math.ceil(crc / 4) + (5 + 8 * n_bytes) // 4  # fixed + dynamic stuff bits
    return nominal / bitrate + data_phase / data_bitrate


@dataclass(frozen=True)
class BusLoad:
    dof: int
    rate: float
    fd: bool
    bitrate: float
    data_bitrate: float
    frames_per_s: float
    load: float  # fraction of the bus time

    def summary(self) -> str:
        kind = (
            f"CAN FD {self.bitrate / 1e6:g}/{self.data_bitrate / 1e6:g} Mbit/s"
            if self.fd
            else f"classic CAN {self.bitrate / 1e6:g} Mbit/s"
        )
        verdict = (
            "fits" if self.load <= 0.7 else "too high (>70%)" if self.load <= 1 else "DOES NOT FIT"
        )
        return (
            f"bus load: {self.dof} joints x (command + status) + sync at {self.rate:g} Hz"
            f" + heartbeats = {self.frames_per_s:,.0f} frames/s = {100 * self.load:.0f}% of "
            f"{kind}: {verdict}"
        )


def bus_load(
    dof: int,
    rate: float,
    *,
    bitrate: float = 1e6,
    fd: bool = False,
    data_bitrate: float = 5e6,
    heartbeat_rate: float = 1 / HEARTBEAT_PERIOD,
) -> BusLoad:
    """Worst-case load of the kinlearn protocol for ``dof`` joints at ``rate`` cycles/s."""
    cyclic = (2 * dof + 1) * rate  # 8-byte frames
    beats = dof * heartbeat_rate  # 4-byte frames
    if fd:
        busy = cyclic * fd_frame_time(8, bitrate=bitrate, data_bitrate=data_bitrate)
        busy += beats * fd_frame_time(4, bitrate=bitrate, data_bitrate=data_bitrate)
    else:
        busy = (cyclic * classic_frame_bits(8) + beats * classic_frame_bits(4)) / bitrate
    return BusLoad(dof, rate, fd, bitrate, data_bitrate, cyclic + beats, busy)


# -- the bus -------------------------------------------------------------------------
def open_bus(
    interface: str,
    channel: str,
    *,
    bitrate: int = 1_000_000,
    fd: bool = False,
    data_bitrate: int = 5_000_000,
    receive_own_messages: bool = False,
    write_timeout: float = 0.05,
) -> can.BusABC:
    """A ``can.Bus``; ``LinkLostError`` if it cannot be opened.

    ``socketcan`` (real hardware: the bit rates are set with ``ip link``), ``serial``
    (python-can's serial framing, e.g. over a socat pty pair: classic frames only) and
    ``virtual`` (one process only) are the interfaces used here; any other python-can
    interface gets ``bitrate``/``fd``/``data_bitrate`` passed through. ``write_timeout``
    (serial): a driver passes 0, so a pty nobody reads drops whole frames instead of
    stalling its cycle, as a full transmit queue would on a real bus.
    """
    from kinlearn.errors import LinkLostError

    kwargs: dict = {"interface": interface, "channel": channel}
    if interface == "serial":
        if fd:
            raise ValueError("python-can's serial interface carries classic frames only")
        kwargs["timeout"] = 0.05
    elif interface == "virtual":
        kwargs["receive_own_messages"] = receive_own_messages
    elif interface == "socketcan":
        kwargs["fd"] = fd
        kwargs["receive_own_messages"] = receive_own_messages
    else:
        kwargs.update(bitrate=bitrate, fd=fd)
        if fd:
            kwargs["data_bitrate"] = data_bitrate
    try:
        if interface == "serial":
            # python-can's serial framing, read in chunks and written in batches (see
            # pty_bus); python-can's own SerialBus reads byte by byte.
            from kinlearn.drivers import pty_bus

            if importlib.util.find_spec("serial") is None:
                return pty_bus.PtyBus(channel, write_timeout=write_timeout)
            return pty_bus.BufferedSerialBus(
                channel, timeout=kwargs["timeout"], write_timeout=write_timeout
            )
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as err:
        raise LinkLostError(f"cannot open CAN bus {interface}:{channel}: {err}") from None


def send_all(bus: can.BusABC, msgs: list[can.Message]) -> None:
    """Send frames in order; in one write where the bus can (``PtyBus.send_batch``)."""
    batch = getattr(bus, "send_batch", None)
    if batch is not None:
        batch(msgs)
    else:
        for msg in msgs:
            bus.send(msg)

"""IMU samples over CAN, decoded through a DBC with cantools: assembler, raw-record framer, encoder.

References: cantools (database.load_file, Message.decode/encode), python-can (can.Message,
virtual bus, LogReader), the MCAP ``polar.raw.can`` record of ../shared/spec/interfaces.md, and
the protocol of the shipped DBCs in docs/can-imu-protocol.md (drivers/dbc/sins_classic.dbc:
four 8-byte frames sharing a counter; drivers/dbc/sins_fd.dbc: one 64-byte CAN FD frame).

A signal map (configuration) names the DBC signals: gyro x/y/z, accel x/y/z, their units (the
unit says increment or rate), the counter, and optionally status, temperature and device time.
The messages that carry any mapped signal make up one sample; a sample is assembled when every
one of them has arrived with the same counter. Sets still incomplete when ``max_pending`` newer
counters have started are dropped and counted (``incomplete_sets``).
"""
from __future__ import annotations

import math
import struct
from collections import OrderedDict, deque
from pathlib import Path

import cantools

from .framing import ByteFramer, NEED_MORE, REJECT, SequenceTracker
from .samples import ImuSample

G0 = 9.80665
DBC_DIR = Path(__file__).parent / "dbc"
DEFAULT_DBC = {"classic": DBC_DIR / "sins_classic.dbc", "fd": DBC_DIR / "sins_fd.dbc"}

_BASE_MAP = {
    "gyro": ["DeltaAngleX", "DeltaAngleY", "DeltaAngleZ"],
    "accel": ["DeltaVelX", "DeltaVelY", "DeltaVelZ"],
    "counter": "Counter",
    "status": "Status",
    "temperature": "Temperature",
}
DEFAULT_SIGNAL_MAPS = {
    "classic": dict(_BASE_MAP),
    "fd": dict(_BASE_MAP, time_us="TimeUs"),
}

# unit -> (factor to SI, is_rate); SI = rad or m/s (increments), rad/s or m/s^2 (rates)
GYRO_UNITS = {"rad": (1.0, False), "mrad": (1e-3, False), "urad": (1e-6, False),
              "deg": (math.pi / 180, False), "rad/s": (1.0, True),
              "deg/s": (math.pi / 180, True), "mrad/s": (1e-3, True)}
ACCEL_UNITS = {"m/s": (1.0, False), "mm/s": (1e-3, False), "m/s2": (1.0, True),
               "m/s^2": (1.0, True), "g": (G0, True), "mg": (G0 * 1e-3, True)}

# Status word of the shipped DBCs (docs/can-imu-protocol.md).
STATUS_BITS = {0: "gyro_x_fault", 1: "gyro_y_fault", 2: "gyro_z_fault", 3: "accel_x_fault",
               4: "accel_y_fault", 5: "accel_z_fault", 6: "startup", 7: "overrange",
               8: "temperature_warning", 15: "system_failure"}
STATUS_INVALID_MASK = 0x80FF

CAN_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_RAW_HEAD = struct.Struct("<IBB")


def encode_raw_record(arbitration_id: int, data: bytes, is_fd: bool = False,
                      is_extended_id: bool = False, bitrate_switch: bool = False,
                      is_remote: bool = False, is_error: bool = False) -> bytes:
    """One ``polar.raw.can`` record: id u32 LE | flags u8 | length u8 | data."""
    flags = (is_extended_id | is_remote << 1 | is_error << 2 | is_fd << 3 | bitrate_switch << 4)
    return _RAW_HEAD.pack(arbitration_id, flags, len(data)) + bytes(data)


def _as_tuple(msg):
    """(arbitration_id, data, is_fd, timestamp, is_error) from a can.Message or a tuple."""
    if isinstance(msg, tuple):
        arb, data, *rest = msg
        is_fd = bool(rest[0]) if rest else False
        timestamp = rest[1] if len(rest) > 1 else None
        return arb, bytes(data), is_fd, timestamp, False
    return (msg.arbitration_id, bytes(msg.data), bool(msg.is_fd), msg.timestamp,
            bool(msg.is_error_frame or msg.is_remote_frame))


class ImuCanParser(ByteFramer):
    """Assembles IMU samples from CAN frames decoded with a DBC."""

    sync_keep = 0

    def __init__(self, rate_hz: float = 200.0, dbc: str | Path | None = None,
                 variant: str = "classic", signal_map: dict | None = None,
                 max_pending: int = 8):
        super().__init__("messages", "unknown_ids", "error_frames", "incomplete_sets",
                         "duplicate_parts", "decode_errors")
        if variant not in DEFAULT_DBC:
            raise ValueError(f"variant must be 'classic' or 'fd', not {variant!r}")
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.db = cantools.database.load_file(str(dbc or DEFAULT_DBC[variant]))
        self.map = dict(DEFAULT_SIGNAL_MAPS[variant] if signal_map is None else signal_map)
        self.max_pending = max_pending
        self._resolve_map()
        self._pending: OrderedDict[int, dict[int, dict]] = OrderedDict()
        self._done: deque[int] = deque(maxlen=max_pending)   # recently completed counters
        self._seq = SequenceTracker(self.counter_modulus, self.counters)
        self._time = SequenceTracker(1 << 32, {"sequence_gaps": 0, "missing_frames": 0})

    def _resolve_map(self) -> None:
        m = self.map
        for key in ("gyro", "accel"):
            if len(m.get(key, ())) != 3:
                raise ValueError(f"signal_map.{key} must name 3 signals")
        if "counter" not in m:
            raise ValueError("signal_map.counter is required")
        wanted = set(m["gyro"]) | set(m["accel"])
        wanted |= {m[k] for k in ("status", "temperature", "time_us") if m.get(k)}
        self.parts: dict[int, cantools.database.Message] = {}
        self.signal_of: dict[str, object] = {}
        for msg in self.db.messages:
            names = {s.name for s in msg.signals}
            if names & wanted:
                if m["counter"] not in names:
                    raise ValueError(f"message {msg.name} has no counter signal {m['counter']}")
                self.parts[msg.frame_id] = msg
                for s in msg.signals:
                    self.signal_of.setdefault(s.name, s)
        missing = wanted - set(self.signal_of)
        if missing:
            raise ValueError(f"signals not in the DBC: {sorted(missing)}")
        self.gyro_scale, gyro_rate = self._unit("gyro", GYRO_UNITS)
        self.accel_scale, accel_rate = self._unit("accel", ACCEL_UNITS)
        self.gyro_is_rate, self.accel_is_rate = gyro_rate, accel_rate
        self.counter_modulus = 1 << self.signal_of[m["counter"]].length

    def _unit(self, key: str, table: dict) -> tuple[float, bool]:
        unit = self.map.get(f"{key}_unit") or self.signal_of[self.map[key][0]].unit
        if unit not in table:
            raise ValueError(f"signal_map.{key}_unit {unit!r} is not one of {sorted(table)}")
        return table[unit]

    # -- raw records (bytes interface) -------------------------------------------------------
    def _accept(self, n: int, frames: int = 1) -> None:
        # A record is not a frame yet: ``frames`` counts messages the DBC decoded (_message).
        self.counters["frame_bytes"] += n
        if self._lost:
            self.counters["resyncs"] += 1
            self._lost = False

    def _find_sync(self, buf: bytearray, start: int) -> int:
        return start   # records have no sync pattern: every byte may start one

    def _try_frame(self, buf: bytearray, pos: int, out: list):
        if len(buf) - pos < _RAW_HEAD.size:
            return NEED_MORE
        arb, flags, length = _RAW_HEAD.unpack_from(buf, pos)
        extended = flags & 1
        if (flags & 0xE0 or length not in CAN_FD_LENGTHS or (length > 8 and not flags & 8)
                or arb > (0x1FFFFFFF if extended else 0x7FF)):
            self.counters["framing_errors"] += 1
            return REJECT
        end = pos + _RAW_HEAD.size + length
        if len(buf) < end:
            return NEED_MORE
        data = bytes(buf[pos + _RAW_HEAD.size:end])
        if flags & 0b110:   # remote or error frame
            self.counters["messages"] += 1
            self.counters["error_frames"] += 1
        else:
            self._message(arb, data, bool(flags & 8), None, out)
        return end - pos

    # -- messages ----------------------------------------------------------------------------
    def feed_messages(self, messages) -> list[ImuSample]:
        """can.Message objects or (arbitration_id, data, is_fd, timestamp) tuples."""
        out: list[ImuSample] = []
        for msg in messages:
            arb, data, is_fd, timestamp, is_error = _as_tuple(msg)
            if is_error:
                self.counters["messages"] += 1
                self.counters["error_frames"] += 1
                continue
            self._message(arb, data, is_fd, timestamp, out)
        return out

    def feed_message(self, msg) -> list[ImuSample]:
        return self.feed_messages((msg,))

    def _message(self, arb: int, data: bytes, is_fd: bool, timestamp, out: list) -> None:
        c = self.counters
        c["messages"] += 1
        msg = self.parts.get(arb)
        if msg is None:
            c["unknown_ids"] += 1
            return
        if len(data) < msg.length:
            c["framing_errors"] += 1
            c["decode_errors"] += 1
            return
        try:
            values = msg.decode(data, decode_choices=False)
        except Exception:   # cantools raises several types on malformed payloads
            c["decode_errors"] += 1
            c["framing_errors"] += 1
            return
        c["frames"] += 1
        counter = int(values[self.map["counter"]])
        if counter in self._done:
            # A late copy of a part of a set already emitted: must not open a stray set.
            c["duplicate_parts"] += 1
            return
        parts = self._pending.get(counter)
        if parts is None:
            parts = self._pending[counter] = {}
            while len(self._pending) > self.max_pending:
                self._pending.popitem(last=False)
                c["incomplete_sets"] += 1
        if arb in parts:
            c["duplicate_parts"] += 1
        parts[arb] = values
        if len(parts) == len(self.parts):
            del self._pending[counter]
            self._done.append(counter)
            out.append(self._sample(counter, parts, timestamp))

    def flush(self) -> list:
        """End of stream: remaining records are parsed, sets still open count as incomplete."""
        out = super().flush()
        self.counters["incomplete_sets"] += len(self._pending)
        self._pending.clear()
        return out

    def _sample(self, counter: int, parts: dict, timestamp) -> ImuSample:
        values: dict = {}
        for v in parts.values():
            values.update(v)
        m = self.map
        gyro = [values[n] * self.gyro_scale for n in m["gyro"]]
        accel = [values[n] * self.accel_scale for n in m["accel"]]
        dt = self.dt
        dtheta = tuple(g * dt for g in gyro) if self.gyro_is_rate else tuple(gyro)
        dv = tuple(a * dt for a in accel) if self.accel_is_rate else tuple(accel)
        unwrapped = self._seq.update(counter)
        t_sensor = unwrapped * dt
        if m.get("time_us"):
            t_sensor = self._time.update(int(values[m["time_us"]])) * 1e-6
        flags = []
        status = None
        if m.get("status"):
            status = int(values[m["status"]])
            flags = [STATUS_BITS.get(b, f"status_bit_{b}") for b in range(16) if status >> b & 1]
        out_of_range = any(not self._in_range(n, values[n]) for n in (*m["gyro"], *m["accel"]))
        if out_of_range:
            flags.append("out_of_range")
            self.counters["out_of_range"] += 1
        valid = not out_of_range and not (status or 0) & STATUS_INVALID_MASK
        temp = values.get(m["temperature"]) if m.get("temperature") else None
        self.counters["samples"] += 1
        if not valid:
            self.counters["invalid"] += 1
        extra = {"status": status}
        if "SampleIntervalUs" in values:
            extra["sample_interval_s"] = values["SampleIntervalUs"] * 1e-6
        return ImuSample(t_sensor=t_sensor, dtheta_s=dtheta, dv_s=dv, dt=dt, counter=counter,
                         valid=valid, converted_from_rate=self.gyro_is_rate or self.accel_is_rate,
                         flags=tuple(flags), temperature_c=temp, extra=extra)

    def _in_range(self, name: str, value: float) -> bool:
        s = self.signal_of[name]
        lo = s.minimum if s.minimum is not None else -math.inf
        hi = s.maximum if s.maximum is not None else math.inf
        return lo <= value <= hi


class ImuCanEncoder:
    """Encodes increments into the CAN messages of a DBC (default: the shipped SINS DBCs)."""

    def __init__(self, rate_hz: float = 200.0, dbc: str | Path | None = None,
                 variant: str = "classic", signal_map: dict | None = None):
        # Reuse the parser's map resolution so both sides agree on messages and units.
        self._p = ImuCanParser(rate_hz, dbc, variant, signal_map)
        self.dt = self._p.dt

    def encode(self, dtheta_s, dv_s, counter: int, status: int = 0,
               temperature_c: float = 25.0, time_us: int | None = None) -> list[tuple]:
        """(arbitration_id, data, is_fd) for every message of one sample."""
        p, m = self._p, self._p.map
        gyro = [v / p.gyro_scale / (self.dt if p.gyro_is_rate else 1.0) for v in dtheta_s]
        accel = [v / p.accel_scale / (self.dt if p.accel_is_rate else 1.0) for v in dv_s]
        values = dict(zip(m["gyro"], gyro)) | dict(zip(m["accel"], accel))
        values[m["counter"]] = counter % p.counter_modulus
        if m.get("status"):
            values[m["status"]] = status
        if m.get("temperature"):
            values[m["temperature"]] = temperature_c
        if m.get("time_us"):
            t = int(round(counter * self.dt * 1e6)) if time_us is None else time_us
            values[m["time_us"]] = t % (1 << 32)
        values["SampleIntervalUs"] = int(round(self.dt * 1e6)) & 0xFFFF
        out = []
        for frame_id, msg in p.parts.items():
            mine = {s.name: values.get(s.name, 0) for s in msg.signals}
            out.append((frame_id, msg.encode(mine, strict=False), msg.is_fd))
        return out

    def encode_messages(self, dtheta_s, dv_s, counter: int, timestamp: float = 0.0, **kw):
        """Like ``encode`` but as python-can messages."""
        import can
        return [can.Message(arbitration_id=a, data=d, is_fd=fd, is_extended_id=a > 0x7FF,
                            timestamp=timestamp)
                for a, d, fd in self.encode(dtheta_s, dv_s, counter, **kw)]

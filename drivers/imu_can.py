"""IMU samples over CAN, decoded through a DBC with cantools: assembler, raw-record framer, encoder.

References: cantools (database.load_file, Message.decode/encode), python-can (can.Message,
virtual bus, LogReader), the MCAP ``polar.raw.can`` record of ../shared/spec/interfaces.md, and
the protocol of the shipped DBCs in docs/can-imu-protocol.md (drivers/dbc/sins_classic.dbc:
four 8-byte frames sharing a counter; drivers/dbc/sins_fd.dbc: one 64-byte CAN FD frame).

A signal map (configuration) names the DBC signals: gyro x/y/z, accel x/y/z, their units (the
unit says increment or rate), the counter, and optionally status, temperature and device time.
The messages that carry any mapped signal make up one sample; a sample is assembled when every
one of them has arrived with the same counter. Assembly (docs/can-imu-protocol.md, "Assembly
rules"), in serial-number arithmetic modulo the counter's modulus M (from its bit length in the
DBC): the newest counter seen is the head, kept unwrapped. A frame whose counter is the head or
less than ``max_pending`` behind it belongs to that recent sample; 1..M/2 ahead is newer (the
head moves to it); anything else is a late part of a set already gone (``late_parts``). A set
still incomplete once the head is ``max_pending`` or more ahead of it is dropped and counted
(``incomplete_sets``), so a frame can only join one of the last ``max_pending`` sets. A part
that differs from the copy already held for the same counter and ID is another sample (a whole
counter cycle later), never merged; with receive timestamps a silence longer than half a
counter cycle drops every open set; without them, after a run of late parts (two samples' worth
of frames, nothing else between) the next one restarts the window.

Samples come out in increasing (unwrapped) counter order, never in completion order: a completed
sample waits while any older counter of the window is still unresolved (an open set that may
still complete, or a counter skipped by the head whose frames may still come late) until that
completes or the ``max_pending`` rule drops it. Sample u is therefore emitted at the latest on
the first frame of counter u + max_pending - 1, i.e. (max_pending - 1) sample periods after
sample u (35 ms at the defaults 8 and 200 Hz), or at ``flush()``.
"""
from __future__ import annotations

import math
import struct
from pathlib import Path

import cantools

from .framing import ByteFramer, NEED_MORE, REJECT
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
                         "duplicate_parts", "late_parts", "decode_errors")
        if variant not in DEFAULT_DBC:
            raise ValueError(f"variant must be 'classic' or 'fd', not {variant!r}")
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.db = cantools.database.load_file(str(dbc or DEFAULT_DBC[variant]))
        self.map = dict(DEFAULT_SIGNAL_MAPS[variant] if signal_map is None else signal_map)
        self._resolve_map()
        if not 1 <= max_pending <= self.counter_modulus // 2:
            raise ValueError(f"max_pending must be 1..{self.counter_modulus // 2} (half the "
                             f"counter modulus {self.counter_modulus}), not {max_pending}")
        self.max_pending = max_pending
        self._n_parts = len(self.parts)
        # Every set is keyed by its unwrapped counter. _head: the newest unwrapped counter seen.
        self._head: int | None = None
        self._pending: dict[int, dict[int, dict]] = {}   # open sets: unwrapped -> {id: values}
        self._ready: dict[int, dict[int, dict]] = {}     # complete, held for an older counter
        self._done: dict[int, dict[int, dict]] = {}      # complete sets (held or emitted) in the window
        self._emitted: int | None = None                  # newest unwrapped counter emitted
        # The oldest counter not yet resolved: everything below it was emitted or dropped,
        # and samples come out from here in counter order (a set may only open at or above it).
        self._next: int | None = None
        self._last_t: float | None = None                 # receive time of the last frame
        self._stale_run = 0                               # consecutive late parts
        # A silence this long (receive timestamps) cannot be told apart from wraps by counter.
        self._silence_s = (self.counter_modulus // 2) * self.dt
        self._time_last: int | None = None                # device time: last raw value
        self._time_us = 0                                 # device time: unwrapped us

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
        u = self._place(int(values[self.map["counter"]]) % self.counter_modulus, timestamp, out)
        if u is None:
            return
        parts = self._pending.get(u)
        if parts is None:
            held = self._done.get(u)
            if held is not None:             # that set is complete: every ID is in it
                if held[arb] == values:      # a late copy of one of its parts
                    c["duplicate_parts"] += 1
                    return
                u = self._next_cycle(u, out)  # same counter, other data: another sample
            elif u < self._next:
                if self._emitted is not None:
                    # older than a sample already emitted (possible only after a restart of
                    # the window or a flush): it can never come out in order
                    c["late_parts"] += 1
                    return
                self._next = u               # nothing emitted yet: it may still come first
            parts = self._pending[u] = {}
        elif arb in parts:
            if parts[arb] == values:
                c["duplicate_parts"] += 1
                return
            u = self._next_cycle(u, out)     # never merged into the held set: it is dropped
            parts = self._pending[u] = {}
        parts[arb] = values
        if len(parts) == self._n_parts:
            del self._pending[u]
            self._done[u] = parts
            if u == self._next and not self._ready:   # in order, nothing held: out now
                self._next = u + 1
                out.append(self._sample(u, parts))
            else:
                self._ready[u] = parts
                self._release(out)

    def _place(self, counter: int, timestamp, out: list) -> int | None:
        """Unwrapped counter of the set a frame with this counter belongs to (None: a late
        part, dropped); moves the head."""
        head = self._head
        if timestamp is not None:
            last, self._last_t = self._last_t, timestamp
            if head is not None and last is not None and timestamp - last > self._silence_s:
                # Nothing for over half a counter cycle: every open set is stale. The wraps
                # lost meanwhile come from the elapsed time (t_sensor stays continuous).
                m = self.counter_modulus
                step = (counter - head) % m
                wraps = max(0, round(((timestamp - last) / self.dt - step) / m))
                self._stale_run = 0
                self._advance(head + (step + wraps * m or m), out, retire_all=True)
                return self._head
        if head is None:
            self._head = self._next = counter
            return counter
        m = self.counter_modulus
        ahead = (counter - head) % m
        if ahead == 0 or m - ahead < self.max_pending:   # the head or one of the recent sets
            self._stale_run = 0
            return head - (m - ahead) % m
        if ahead <= m // 2:                               # newer (serial-number arithmetic)
            self._stale_run = 0
            self._advance(head + ahead, out)
            return self._head
        # Older than the window: a late part of a set already dropped or emitted. A run of
        # them (two samples' worth, no other frame between) means the head is wrong: an outage
        # of over half a counter cycle without receive times. The frame then starts anew.
        self._stale_run += 1
        if self._stale_run <= 2 * self._n_parts:
            self.counters["late_parts"] += 1
            return None
        self._stale_run = 0
        self._advance(head + ahead, out, retire_all=True)
        return self._head

    def _next_cycle(self, u: int, out: list) -> int:
        """A part already held for counter ``u`` came again with other data: it starts the
        sample one counter cycle after ``u`` (the held set is dropped as incomplete)."""
        self._advance(u + self.counter_modulus, out)
        return self._head

    def _advance(self, head: int, out: list, retire_all: bool = False) -> None:
        """Move the head; sets ``max_pending`` or more behind it leave the window (every set
        with ``retire_all``: the window starts again at ``head``). Samples they held back are
        emitted, in counter order."""
        self._head = head
        limit = head - self.max_pending
        if retire_all:
            ready = self._ready
            for u in sorted(ready):          # complete: out first, older than anything new
                out.append(self._sample(u, ready[u]))
            ready.clear()
            self.counters["incomplete_sets"] += len(self._pending)
            self._pending.clear()
            self._done.clear()
            self._next = head
            return
        if self._pending:
            old = [u for u in self._pending if u <= limit]
            for u in old:
                del self._pending[u]
            self.counters["incomplete_sets"] += len(old)
        if self._done:
            for u in [u for u in self._done if u <= limit]:
                del self._done[u]
        self._release(out)

    def _release(self, out: list) -> None:
        """Emit the complete sets that no older unresolved counter holds back, in counter
        order. A counter is resolved once emitted or ``max_pending`` behind the head
        (dropped); an open set or a counter not seen yet inside the window holds back every
        newer sample."""
        limit = self._head - self.max_pending
        ready, nxt = self._ready, self._next
        while ready:
            if nxt in ready:
                out.append(self._sample(nxt, ready.pop(nxt)))
                nxt += 1
            elif nxt <= limit:               # dropped or never seen: skip to what is left
                nxt = min(min(ready), limit + 1)
            else:
                break                        # nxt may still complete or come late: wait
        self._next = max(nxt, limit + 1)

    def _count_gap(self, u: int) -> None:
        """sequence_gaps / missing_frames between consecutive emitted samples (in counter
        order, so a gap is final when counted)."""
        last = self._emitted
        if last is not None and u - last > 1:
            self.counters["sequence_gaps"] += 1
            self.counters["missing_frames"] += u - last - 1
        self._emitted = u

    def flush(self) -> list:
        """End of stream: remaining records are parsed, the complete sets still held are
        emitted in counter order, sets still open count as incomplete."""
        out = super().flush()
        ready = self._ready
        for u in sorted(ready):
            out.append(self._sample(u, ready[u]))
        ready.clear()
        self.counters["incomplete_sets"] += len(self._pending)
        self._pending.clear()
        if self._head is not None:
            self._next = self._head + 1      # everything seen is resolved
        return out

    def _sample(self, u: int, parts: dict) -> ImuSample:
        values: dict = {}
        for v in parts.values():
            values.update(v)
        m = self.map
        gyro = [values[n] * self.gyro_scale for n in m["gyro"]]
        accel = [values[n] * self.accel_scale for n in m["accel"]]
        dt = self.dt
        dtheta = tuple(g * dt for g in gyro) if self.gyro_is_rate else tuple(gyro)
        dv = tuple(a * dt for a in accel) if self.accel_is_rate else tuple(accel)
        self._count_gap(u)
        counter = u % self.counter_modulus
        t_sensor = u * dt
        if m.get("time_us"):
            raw = int(values[m["time_us"]]) & 0xFFFFFFFF
            if self._time_last is None:
                self._time_us = raw
            else:                       # signed step (samples come in counter order)
                step = (raw - self._time_last) & 0xFFFFFFFF
                self._time_us += step - (1 << 32) if step >= 1 << 31 else step
            self._time_last = raw
            t_sensor = self._time_us * 1e-6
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
        self._p = ImuCanParser(rate_hz, dbc, variant, signal_map, max_pending=1)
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

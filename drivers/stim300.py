"""STIM300 normal-mode datagrams: streaming and vectorised parser, and encoder.

References: Safran/Sensonor STIM300 datasheet TS1524 rev.31, Tables 5-20..5-23 (layout, IDs,
dummy bytes, status bits), section 5.5.7 (CRC), section 7.5.2.2 (scale factors); cross-checked with
vortexntnu/stim300-driver and rock-drivers/drivers-imu_stim300 (../shared/research/protocols.md
3.1). Counter rule from interfaces.md: +1 per datagram, wraps at 256; the latency field is the time
from sampling to the start of transmission, in microseconds.

Layout: ID | gyro xyz (3 x i24 BE) | status | [acc xyz | status] | [incl xyz | status] |
[temperatures (3 x i16 BE + status) per cluster present] | [PPS (3 B + status)] | counter u8 |
latency u16 BE | CRC-32/MPEG-2 BE over everything before it plus 0-3 zero dummy bytes.

The parser syncs on the configured datagram ID only; other IDs are garbage to it. A run of
aligned datagrams is validated and decoded with numpy (``feed_arrays``), which is what makes
>= 1 M datagrams/s possible; single datagrams take the same decode so both paths agree exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .framing import (ByteFramer, NEED_MORE, REJECT, crc32_mpeg2, crc32_mpeg2_rows)
from .samples import ImuSample

G0 = 9.80665
DEG = math.pi / 180.0

# ID index k (0..7) = the 8 cluster combinations; bit0 acc, bit1 incl, bit2 temperatures.
NORMAL_IDS = (0x90, 0x91, 0x92, 0x93, 0x94, 0xA5, 0xA6, 0xA7)
PPS_IDS = tuple(0xF0 + k for k in range(8))
DUMMY_BYTES = (2, 0, 0, 2, 3, 2, 2, 1)

GYRO_RATE_LSB = 2.0 ** -14        # deg/s
GYRO_INCR_LSB = 2.0 ** -21        # deg
ACC_G_LSB = {5: 2.0 ** -20, 10: 2.0 ** -19, 30: 2.0 ** -18, 80: 2.0 ** -16}   # g
ACC_INCR_LSB = {5: 2.0 ** -23, 10: 2.0 ** -22, 30: 2.0 ** -21, 80: 2.0 ** -19}  # m/s
INCL_G_LSB = 2.0 ** -22
INCL_INCR_LSB = 2.0 ** -25
TEMP_LSB = 2.0 ** -8              # degC
GYRO_RANGE_DPS = 400.0

STATUS_BITS = ("x_channel", "y_channel", "z_channel", "channel_error", "overload",
               "outside_operating_conditions", "startup", "system_integrity_error")


@dataclass(frozen=True)
class Layout:
    """Byte offsets of one datagram ID."""

    ident: int
    has_acc: bool
    has_incl: bool
    has_temp: bool
    has_pps: bool
    acc: int | None
    incl: int | None
    temps: tuple[tuple[str, int], ...]   # (cluster, offset of 3 x i16 + status)
    pps: int | None
    counter: int
    length: int                          # bytes on the wire, CRC included
    dummy: int


def layout_of(ident: int) -> Layout:
    """Layout of a normal-mode datagram ID (0x90-0xA7 combinations or 0xF0-0xF7)."""
    if ident in NORMAL_IDS:
        k, pps = NORMAL_IDS.index(ident), False
    elif ident in PPS_IDS:
        k, pps = ident - 0xF0, True
    else:
        raise ValueError(f"not a STIM300 normal-mode datagram id: 0x{ident:02X}")
    has_acc, has_incl, has_temp = bool(k & 1), bool(k & 2), bool(k & 4)
    off = 11
    acc = incl = None
    if has_acc:
        acc, off = off, off + 10
    if has_incl:
        incl, off = off, off + 10
    temps = []
    if has_temp:
        for cluster, present in (("gyro", True), ("acc", has_acc), ("incl", has_incl)):
            if present:
                temps.append((cluster, off))
                off += 7
    pps_off = None
    if pps:
        pps_off, off = off, off + 4
    return Layout(ident, has_acc, has_incl, has_temp, pps, acc, incl, tuple(temps), pps_off,
                  off, off + 3 + 4, DUMMY_BYTES[k])


def _i24(rows: np.ndarray, off: int) -> np.ndarray:
    """(N, 3) signed 24-bit big-endian values starting at column ``off``."""
    # Place each 3-byte value in the top of a big-endian int32; the arithmetic shift sign-extends.
    word = np.zeros((rows.shape[0], 3, 4), np.uint8)
    word[:, :, :3] = rows[:, off:off + 9].reshape(-1, 3, 3)
    return word.view(">i4").reshape(-1, 3) >> 8


def _i16(rows: np.ndarray, off: int) -> np.ndarray:
    """(N, 3) signed 16-bit big-endian values starting at column ``off``."""
    return np.ascontiguousarray(rows[:, off:off + 6]).view(">i2").astype(np.int32)


def _status_flags(prefix: str, status: int) -> list[str]:
    return [f"{prefix}_{name}" for bit, name in enumerate(STATUS_BITS) if status >> bit & 1]


class Stim300Parser(ByteFramer):
    """Streaming parser of one configured STIM300 datagram type."""

    bulk_min_rows = 8
    bulk_max_rows = 1 << 16

    def __init__(self, rate_hz: float = 2000.0, output: str = "increment",
                 accel_range_g: int = 10, datagram: int = 0x93, crlf: bool = False):
        super().__init__("crc_errors", "missing_crlf")
        if output not in ("increment", "rate"):
            raise ValueError(f"output must be 'increment' or 'rate', not {output!r}")
        if accel_range_g not in ACC_G_LSB:
            raise ValueError(f"accel_range_g must be one of 5, 10, 30, 80, not {accel_range_g!r}")
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.layout = layout_of(datagram)
        # "termination" configured: CR LF after the CRC (not covered by it)
        self.crlf = bool(crlf)
        self.frame_len = self.layout.length + (2 if self.crlf else 0)
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.output = output
        self.accel_range_g = accel_range_g
        self.sync_keep = 0
        self._last_counter: int | None = None
        self._unwrapped = 0
        self._run_starts: list[int] | None = None    # feed_located: where accepted runs start

    # -- framing -----------------------------------------------------------------------------
    def _find_sync(self, buf: bytearray, start: int) -> int:
        return buf.find(self.layout.ident, start)

    def _frame_ok(self, buf, pos: int) -> bool:
        lay = self.layout
        body_end = pos + lay.length - 4
        crc = crc32_mpeg2(memoryview(buf)[pos:body_end])
        crc = crc32_mpeg2(bytes(lay.dummy), crc)
        return crc == int.from_bytes(buf[body_end:body_end + 4], "big")

    def _try_frame(self, buf: bytearray, pos: int, out: list):
        length = self.frame_len
        if len(buf) - pos < length:
            return NEED_MORE
        if not self._frame_ok(buf, pos):
            self.counters["checksum_errors"] += 1
            self.counters["crc_errors"] += 1
            return REJECT
        if self.crlf and buf[pos + length - 2:pos + length] != b"\r\n":
            self.counters["framing_errors"] += 1
            self.counters["missing_crlf"] += 1
            return REJECT
        rows = min((len(buf) - pos) // length, self.bulk_max_rows)
        run = 1
        if rows >= self.bulk_min_rows:
            run = self._valid_run(buf, pos + length, rows - 1) + 1
        out.append(bytes(buf[pos:pos + run * length]))
        if self._run_starts is not None:
            self._run_starts.append(pos)
        return (run * length, run)

    def _valid_run(self, buf: bytearray, pos: int, rows: int) -> int:
        """How many aligned datagrams from ``pos`` pass the ID and CRC check, vectorised."""
        lay = self.layout
        block = np.frombuffer(buf, np.uint8, count=rows * self.frame_len, offset=pos)
        block = block.reshape(rows, self.frame_len)
        body = block[:, :lay.length - 4]
        if lay.dummy:
            body = np.hstack([body, np.zeros((rows, lay.dummy), np.uint8)])
        sent = block[:, lay.length - 4:lay.length].astype(np.uint32)
        sent = (sent[:, 0] << 24) | (sent[:, 1] << 16) | (sent[:, 2] << 8) | sent[:, 3]
        ok = (block[:, 0] == lay.ident) & (crc32_mpeg2_rows(body) == sent)
        if self.crlf:
            ok &= (block[:, lay.length] == 13) & (block[:, lay.length + 1] == 10)
        return rows if ok.all() else int(np.argmin(ok))

    # -- decoding ----------------------------------------------------------------------------
    def _frames(self, data: bytes) -> list[bytes]:
        """Append data to the buffer and take out every complete, validated run of datagrams."""
        self.counters["bytes"] += len(data)
        buf = self._buf
        buf += data
        chunks: list[bytes] = []
        pos = self._scan(buf, 0, chunks)
        del buf[:pos]
        return chunks

    def feed_arrays(self, data: bytes) -> dict[str, np.ndarray]:
        """Like ``feed`` but returns column arrays (the vectorised bulk path)."""
        return self._decode(self._frames(data))

    def feed_located(self, data: bytes) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """``feed_arrays``, plus where each datagram ends in the stream: the offset just past
        its last byte, counting every byte ever fed from 0, (n,) int64. Replay hands over the
        bytes of many reads at once and finds from this the read that completed each datagram
        (the one a live parser would have emitted it on)."""
        origin = self.counters["bytes"] - len(self._buf)    # stream offset of the buffer start
        self._run_starts = []
        try:
            chunks = self._frames(data)
            starts = self._run_starts
        finally:
            self._run_starts = None
        L = self.frame_len
        ends = [origin + pos + L * np.arange(1, len(c) // L + 1) for pos, c in zip(starts, chunks)]
        ends = np.concatenate(ends) if ends else np.zeros(0, np.int64)
        return self._decode(chunks), ends.astype(np.int64)

    def feed(self, data: bytes) -> list[ImuSample]:
        return self._finish(self._frames(data))

    def _finish(self, out: list) -> list[ImuSample]:
        # numpy costs ~100 us per call whatever the size: a few datagrams (the live case, one
        # read per datagram) take the pure-Python decode, which gives bit-identical values.
        if sum(map(len, out)) >= self.bulk_min_rows * self.frame_len:
            return self.to_samples(self._decode(out))
        return self._samples(self._decode_py(out))

    def _decode(self, chunks: list[bytes]) -> dict[str, np.ndarray]:
        lay = self.layout
        rows = np.frombuffer(b"".join(chunks), np.uint8).reshape(-1, self.frame_len)
        n = rows.shape[0]
        gyro = _i24(rows, 1).astype(np.float64)
        acc = _i24(rows, lay.acc).astype(np.float64) if lay.has_acc else None
        rng = self.accel_range_g
        if self.output == "increment":
            dtheta = gyro * (GYRO_INCR_LSB * DEG)
            dv = acc * ACC_INCR_LSB[rng] if acc is not None else None
        else:
            dtheta = gyro * (GYRO_RATE_LSB * DEG * self.dt)
            dv = acc * (ACC_G_LSB[rng] * G0 * self.dt) if acc is not None else None
        status = {"gyro": rows[:, 10]}
        if lay.has_acc:
            status["acc"] = rows[:, lay.acc + 9]
        result = {"dtheta_s": dtheta, "dv_s": dv, "status_gyro": status["gyro"]}
        if lay.has_acc:
            result["status_acc"] = status["acc"]
        if lay.has_incl:
            incl = _i24(rows, lay.incl).astype(np.float64)
            lsb = INCL_INCR_LSB if self.output == "increment" else INCL_G_LSB * G0 * self.dt
            result["dv_incl_s"] = incl * lsb
            result["status_incl"] = rows[:, lay.incl + 9]
        for cluster, off in lay.temps:
            result[f"temp_{cluster}_c"] = _i16(rows, off) * TEMP_LSB
            result[f"status_temp_{cluster}"] = rows[:, off + 6]
        if lay.has_pps:
            p = rows[:, lay.pps:lay.pps + 3].astype(np.int32)
            result["pps_raw"] = (p[:, 0] << 16) | (p[:, 1] << 8) | p[:, 2]
            result["status_pps"] = rows[:, lay.pps + 3]
        counter = rows[:, lay.counter].astype(np.int64)
        result["counter"] = counter
        lat = rows[:, lay.counter + 1:lay.counter + 3].astype(np.int64)
        result["latency_s"] = ((lat[:, 0] << 8) | lat[:, 1]) * 1e-6
        result["t_sensor"] = self._unwrap(counter) * self.dt
        result["out_of_range"] = self._out_of_range(dtheta, dv)
        bad = result["status_gyro"] != 0
        if lay.has_acc:
            bad |= result["status_acc"] != 0
        result["valid"] = ~(bad | result["out_of_range"])
        self.counters["samples"] += n
        self.counters["out_of_range"] += int(result["out_of_range"].sum())
        self.counters["invalid"] += int(n - result["valid"].sum())
        return result

    def _decode_py(self, chunks: list[bytes]) -> dict[str, list]:
        """The same columns as ``_decode`` (as lists), in pure Python, for a few datagrams."""
        lay = self.layout
        data = b"".join(chunks)
        L = self.frame_len
        rng = self.accel_range_g
        incr = self.output == "increment"
        g_lsb = GYRO_INCR_LSB * DEG if incr else GYRO_RATE_LSB * DEG * self.dt
        a_lsb = ACC_INCR_LSB[rng] if incr else ACC_G_LSB[rng] * G0 * self.dt
        i_lsb = INCL_INCR_LSB if incr else INCL_G_LSB * G0 * self.dt
        cols: dict[str, list] = {"dtheta_s": [], "dv_s": [] if lay.has_acc else None,
                                 "status_gyro": [], "counter": [], "latency_s": []}
        if lay.has_acc:
            cols["status_acc"] = []
        if lay.has_incl:
            cols["dv_incl_s"], cols["status_incl"] = [], []
        for cluster, _ in lay.temps:
            cols[f"temp_{cluster}_c"], cols[f"status_temp_{cluster}"] = [], []
        if lay.has_pps:
            cols["pps_raw"], cols["status_pps"] = [], []
        for base in range(0, len(data), L):
            row = data[base:base + L]
            cols["dtheta_s"].append([float(v) * g_lsb for v in _i24_py(row, 1)])
            cols["status_gyro"].append(row[10])
            if lay.has_acc:
                cols["dv_s"].append([float(v) * a_lsb for v in _i24_py(row, lay.acc)])
                cols["status_acc"].append(row[lay.acc + 9])
            if lay.has_incl:
                cols["dv_incl_s"].append([float(v) * i_lsb for v in _i24_py(row, lay.incl)])
                cols["status_incl"].append(row[lay.incl + 9])
            for cluster, off in lay.temps:
                temps = [int.from_bytes(row[off + 2 * k:off + 2 * k + 2], "big", signed=True)
                         * TEMP_LSB for k in range(3)]
                cols[f"temp_{cluster}_c"].append(temps)
                cols[f"status_temp_{cluster}"].append(row[off + 6])
            if lay.has_pps:
                cols["pps_raw"].append(int.from_bytes(row[lay.pps:lay.pps + 3], "big"))
                cols["status_pps"].append(row[lay.pps + 3])
            cols["counter"].append(row[lay.counter])
            cols["latency_s"].append(int.from_bytes(row[lay.counter + 1:lay.counter + 3], "big")
                                     * 1e-6)
        cols["t_sensor"] = [u * self.dt for u in self._unwrap_py(cols["counter"])]
        g_lim = 1.1 * GYRO_RANGE_DPS * DEG * self.dt
        a_lim = 1.1 * self.accel_range_g * G0 * self.dt
        oor, valid = [], []
        for i, dtheta in enumerate(cols["dtheta_s"]):
            bad = any(v > g_lim or v < -g_lim for v in dtheta)
            if lay.has_acc:
                bad |= any(v > a_lim or v < -a_lim for v in cols["dv_s"][i])
            oor.append(bad)
            flagged = cols["status_gyro"][i] != 0 or (lay.has_acc and cols["status_acc"][i] != 0)
            valid.append(not (flagged or bad))
        cols["out_of_range"], cols["valid"] = oor, valid
        n = len(valid)
        self.counters["samples"] += n
        self.counters["out_of_range"] += sum(oor)
        self.counters["invalid"] += n - sum(valid)
        return cols

    def _unwrap_py(self, counters: list[int]) -> list[int]:
        out = []
        for value in counters:
            if self._last_counter is None:
                unwrapped = value
            else:
                step = (value - self._last_counter) % 256 or 256
                if step != 1:
                    self.counters["sequence_gaps"] += 1
                    self.counters["missing_frames"] += step - 1
                unwrapped = self._unwrapped + step
            self._last_counter, self._unwrapped = value, unwrapped
            out.append(unwrapped)
        return out

    def _unwrap(self, counter: np.ndarray) -> np.ndarray:
        if counter.size == 0:
            return counter
        prev = np.empty_like(counter)
        prev[1:] = counter[:-1]
        prev[0] = counter[0] - 1 if self._last_counter is None else self._last_counter
        step = (counter - prev) % 256
        step[step == 0] = 256   # a repeat reads as a full wrap: keeps t_sensor monotonic
        if self._last_counter is None:
            base = counter[0] - 1
        else:
            base = self._unwrapped
        gaps = step != 1
        self.counters["sequence_gaps"] += int(gaps.sum())
        self.counters["missing_frames"] += int((step - 1).sum())
        unwrapped = base + np.cumsum(step)
        self._last_counter = int(counter[-1])
        self._unwrapped = int(unwrapped[-1])
        return unwrapped

    def _out_of_range(self, dtheta: np.ndarray, dv: np.ndarray | None) -> np.ndarray:
        # Decoded raw values always fit 24 bits; beyond the datasheet range they are not physical.
        limit = 1.1 * GYRO_RANGE_DPS * DEG * self.dt
        bad = ((dtheta > limit) | (dtheta < -limit)).any(axis=1)
        if dv is not None:
            limit = 1.1 * self.accel_range_g * G0 * self.dt
            bad |= ((dv > limit) | (dv < -limit)).any(axis=1)
        return bad

    def to_samples(self, arrays: dict[str, np.ndarray]) -> list[ImuSample]:
        """Column arrays (from ``feed_arrays``) to ImuSample objects."""
        return self._samples({k: v.tolist() for k, v in arrays.items() if v is not None})

    def _samples(self, cols: dict[str, list]) -> list[ImuSample]:
        n = len(cols["counter"])
        if n == 0:
            return []
        cols = {k: v for k, v in cols.items() if v is not None}
        dv = cols.get("dv_s")
        temp = cols.get("temp_gyro_c")
        status_keys = [k for k in cols if k.startswith("status_")]
        extra_keys = [k for k in ("dv_incl_s", "temp_acc_c", "temp_incl_c", "pps_raw") if k in cols]
        rate = self.output == "rate"
        samples = []
        for i in range(n):
            flags = []
            for key in status_keys:
                if cols[key][i]:
                    flags += _status_flags(key[7:], cols[key][i])
            if cols["out_of_range"][i]:
                flags.append("out_of_range")
            extra = {k: (tuple(cols[k][i]) if isinstance(cols[k][i], list) else cols[k][i])
                     for k in extra_keys}
            if temp is not None:
                extra["temp_gyro_xyz_c"] = tuple(temp[i])
            samples.append(ImuSample(
                t_sensor=cols["t_sensor"][i], dtheta_s=tuple(cols["dtheta_s"][i]),
                dv_s=tuple(dv[i]) if dv is not None else None, dt=self.dt,
                counter=cols["counter"][i], latency_s=cols["latency_s"][i],
                valid=cols["valid"][i], converted_from_rate=rate, flags=tuple(flags),
                temperature_c=sum(temp[i]) / 3.0 if temp is not None else None, extra=extra))
        return samples


class Stim300Encoder:
    """Encodes increments (rad, m/s per sample) into STIM300 datagrams of one ID."""

    def __init__(self, rate_hz: float = 2000.0, output: str = "increment",
                 accel_range_g: int = 10, datagram: int = 0x93, crlf: bool = False):
        self.layout = layout_of(datagram)
        self.tail = b"\r\n" if crlf else b""
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.output = output
        self.accel_range_g = accel_range_g

    def encode_batch(self, dtheta_s, dv_s=None, counter0: int = 0, latency_s: float = 0.0,
                     temperature_c: float = 25.0, status: int = 0, counters=None) -> bytes:
        """N datagrams from (N, 3) increments; counters default to counter0 + i (mod 256)."""
        lay = self.layout
        dtheta = np.atleast_2d(np.asarray(dtheta_s, np.float64))
        n = dtheta.shape[0]
        dv = np.zeros((n, 3)) if dv_s is None else np.atleast_2d(np.asarray(dv_s, np.float64))
        rng = self.accel_range_g
        if self.output == "increment":
            gyro_raw = dtheta / (GYRO_INCR_LSB * DEG)
            acc_raw = dv / ACC_INCR_LSB[rng]
        else:
            gyro_raw = dtheta / (GYRO_RATE_LSB * DEG * self.dt)
            acc_raw = dv / (ACC_G_LSB[rng] * G0 * self.dt)
        rows = np.zeros((n, lay.length - 4 + lay.dummy), np.uint8)
        rows[:, 0] = lay.ident
        _put_i24(rows, 1, gyro_raw)
        rows[:, 10] = status
        if lay.has_acc:
            _put_i24(rows, lay.acc, acc_raw)
            rows[:, lay.acc + 9] = status
        if lay.has_incl:
            _put_i24(rows, lay.incl, np.zeros((n, 3)))
        for _, off in lay.temps:
            t = np.full((n, 3), int(round(temperature_c / TEMP_LSB)), np.int64) & 0xFFFF
            rows[:, off:off + 6:2] = t >> 8
            rows[:, off + 1:off + 6:2] = t & 0xFF
        if counters is None:
            counters = (counter0 + np.arange(n)) % 256
        rows[:, lay.counter] = np.asarray(counters) % 256
        lat = int(round(latency_s * 1e6))
        rows[:, lay.counter + 1] = lat >> 8 & 0xFF
        rows[:, lay.counter + 2] = lat & 0xFF
        crc = crc32_mpeg2_rows(rows)
        out = np.empty((n, lay.length + len(self.tail)), np.uint8)
        out[:, :lay.length - 4] = rows[:, :lay.length - 4]
        for i, shift in enumerate((24, 16, 8, 0)):
            out[:, lay.length - 4 + i] = (crc >> np.uint32(shift)) & np.uint32(0xFF)
        if self.tail:
            out[:, lay.length:] = np.frombuffer(self.tail, np.uint8)
        return out.tobytes()

    def encode(self, dtheta_s, dv_s=None, counter: int = 0, latency_s: float = 0.0,
               temperature_c: float = 25.0, status: int = 0) -> bytes:
        """One datagram, in pure Python (an emulator encodes one per period; numpy per call
        would cost ~100 us). Same bytes as ``encode_batch`` (tested)."""
        lay = self.layout
        rng = self.accel_range_g
        if self.output == "increment":
            g_div, a_div = GYRO_INCR_LSB * DEG, ACC_INCR_LSB[rng]
        else:
            g_div, a_div = GYRO_RATE_LSB * DEG * self.dt, ACC_G_LSB[rng] * G0 * self.dt
        dv = (0.0, 0.0, 0.0) if dv_s is None else dv_s
        out = bytearray([lay.ident])
        out += _pack_i24([float(v) / g_div for v in dtheta_s]) + bytes([status & 0xFF])
        if lay.has_acc:
            out += _pack_i24([float(v) / a_div for v in dv]) + bytes([status & 0xFF])
        if lay.has_incl:
            out += bytes(10)
        temp = (int(round(temperature_c / TEMP_LSB)) & 0xFFFF).to_bytes(2, "big")
        for _ in lay.temps:
            out += temp * 3 + b"\0"
        if lay.has_pps:
            out += bytes(4)
        out += bytes([counter % 256]) + (int(round(latency_s * 1e6)) & 0xFFFF).to_bytes(2, "big")
        crc = crc32_mpeg2(bytes(lay.dummy), crc32_mpeg2(out))
        return bytes(out) + crc.to_bytes(4, "big") + self.tail


def _i24_py(row: bytes, off: int) -> list[int]:
    return [int.from_bytes(row[off + 3 * k:off + 3 * k + 3], "big", signed=True) for k in range(3)]


def _pack_i24(values) -> bytes:
    out = b""
    for v in values:
        raw = min(max(round(v), -(1 << 23)), (1 << 23) - 1)
        out += (raw & 0xFFFFFF).to_bytes(3, "big")
    return out


def _put_i24(rows: np.ndarray, off: int, values: np.ndarray) -> None:
    v = np.clip(np.rint(values), -(1 << 23), (1 << 23) - 1).astype(np.int64) & 0xFFFFFF
    rows[:, off:off + 9:3] = v >> 16
    rows[:, off + 1:off + 9:3] = (v >> 8) & 0xFF
    rows[:, off + 2:off + 9:3] = v & 0xFF

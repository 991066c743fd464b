"""KVH 1750 IMU 36-byte binary frames: streaming parser and encoder.

References: TRECVT/ros_kvh1750 (include/kvh1750/types.h, src/types.cpp, test/utest.cpp) and
Brazilian-Institute-of-Robotics/drivers-imu_kvh_1750 (src/Driver.cpp), as summarised in
../shared/research/protocols.md 3.2.

Frame: header FE 81 FF 55 | gyro xyz f32 BE (rad per sample in delta-angle mode, rad/s in rate
mode) | accel xyz f32 BE in g (both modes) | status u8 (bits 0-2 gyro xyz valid, 4-6 accel xyz
valid) | sequence u8 | temperature i16 BE (whole degC, or degF if so configured) | CRC-32/MPEG-2
BE over bytes 0-31.
"""
from __future__ import annotations

import math
import struct

from .framing import ByteFramer, NEED_MORE, REJECT, SequenceTracker, crc32_mpeg2
from .samples import ImuSample

HEADER = b"\xfe\x81\xff\x55"
FRAME_LEN = 36
G0 = 9.80665
GYRO_RANGE_RAD_S = math.radians(490.0)
ACCEL_RANGE_G = 10.0
_BODY = struct.Struct(">4x6fBBh")
_AXES = "xyz"


class Kvh1750Parser(ByteFramer):
    """Streaming parser of KVH 1750 frames."""

    sync_keep = len(HEADER) - 1

    def __init__(self, rate_hz: float = 1000.0, output: str = "increment",
                 temperature_unit: str = "C"):
        super().__init__("crc_errors", "dropped_non_finite")
        if output not in ("increment", "rate"):
            raise ValueError(f"output must be 'increment' or 'rate', not {output!r}")
        if temperature_unit not in ("C", "F"):
            raise ValueError("temperature_unit must be 'C' or 'F'")
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.output = output
        self.temperature_unit = temperature_unit
        self._seq = SequenceTracker(256, self.counters)

    def _find_sync(self, buf: bytearray, start: int) -> int:
        return buf.find(HEADER, start)

    def _try_frame(self, buf: bytearray, pos: int, out: list):
        if len(buf) - pos < FRAME_LEN:
            return NEED_MORE
        frame = bytes(buf[pos:pos + FRAME_LEN])
        if crc32_mpeg2(frame[:32]) != int.from_bytes(frame[32:], "big"):
            self.counters["checksum_errors"] += 1
            self.counters["crc_errors"] += 1
            return REJECT
        sample = self._decode(frame)
        if sample is not None:
            out.append(sample)
        return FRAME_LEN

    def _decode(self, frame: bytes) -> ImuSample | None:
        gx, gy, gz, ax, ay, az, status, seq, temp = _BODY.unpack(frame[:32])
        unwrapped = self._seq.update(seq)
        values = (gx, gy, gz, ax, ay, az)
        if not all(math.isfinite(v) for v in values):
            # A NaN/inf cannot be carried in a sample; the frame is counted, the sample dropped.
            self.counters["out_of_range"] += 1
            self.counters["dropped_non_finite"] += 1
            return None
        dt = self.dt
        if self.output == "rate":
            dtheta = (gx * dt, gy * dt, gz * dt)
            rate_max = max(abs(gx), abs(gy), abs(gz))
        else:
            dtheta = (gx, gy, gz)
            rate_max = max(abs(gx), abs(gy), abs(gz)) / dt
        dv = (ax * G0 * dt, ay * G0 * dt, az * G0 * dt)
        flags = [f"gyro_{a}_invalid" for i, a in enumerate(_AXES) if not status >> i & 1]
        flags += [f"accel_{a}_invalid" for i, a in enumerate(_AXES) if not status >> (4 + i) & 1]
        if rate_max > 1.1 * GYRO_RANGE_RAD_S or max(map(abs, (ax, ay, az))) > 1.1 * ACCEL_RANGE_G:
            flags.append("out_of_range")
            self.counters["out_of_range"] += 1
        valid = not flags
        temp_c = float(temp) if self.temperature_unit == "C" else (temp - 32.0) / 1.8
        self.counters["samples"] += 1
        if not valid:
            self.counters["invalid"] += 1
        return ImuSample(
            t_sensor=unwrapped * dt, dtheta_s=dtheta, dv_s=dv, dt=dt, counter=seq,
            valid=valid, converted_from_rate=self.output == "rate", flags=tuple(flags),
            temperature_c=temp_c,
            extra={"status": status, "gyro_raw": (gx, gy, gz), "accel_g": (ax, ay, az)})


class Kvh1750Encoder:
    """Encodes increments (rad, m/s per sample) into KVH 1750 frames."""

    def __init__(self, rate_hz: float = 1000.0, output: str = "increment"):
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.output = output

    def encode(self, dtheta_s, dv_s, sequence: int, temperature_c: float = 29.0,
               status: int = 0x77) -> bytes:
        """One 36-byte frame."""
        gyro = [v / self.dt for v in dtheta_s] if self.output == "rate" else list(dtheta_s)
        accel_g = [v / (G0 * self.dt) for v in dv_s]
        body = HEADER + struct.pack(">6fBBh", *gyro, *accel_g, status & 0xFF, sequence & 0xFF,
                                    int(round(temperature_c)))
        return body + crc32_mpeg2(body).to_bytes(4, "big")

    def encode_batch(self, dtheta_s, dv_s, sequence0: int = 0, **kw) -> bytes:
        """Frames for (N, 3) increments, sequence numbers sequence0 + i."""
        return b"".join(self.encode(a, b, sequence0 + i, **kw)
                        for i, (a, b) in enumerate(zip(dtheta_s, dv_s)))

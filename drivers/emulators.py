"""Emulated devices: encoded frames at the device rate on a pty or a python-can bus, with faults.

References: ../shared/research/dependencies.md (os.openpty + tty.setraw: pyserial and
serial_asyncio_fast open the slave path like a USB-serial port; python-can ``virtual`` buses in
one process). Frames come from the drivers' own encoders (``make_frame_encoder``); the truth
comes from plain arrays (``ImuArraySource``, ``AttitudeArraySource``) so that any simulator, such
as ``align.simulator``, can feed them without this module depending on it.

Faults (``FaultInjector``, deterministic for a seed): garbage bursts between frames, bit flips,
dropped and truncated frames; ``stall(seconds)`` freezes the output (the device keeps counting,
so the parser sees a sequence gap afterwards); ``disconnect()`` closes the pty master and opens a
new pty (a new ``port`` path), or shuts the CAN bus down and opens it again.
"""
from __future__ import annotations

import errno
import fcntl
import os
import threading
import time
import tty
from dataclasses import dataclass, field, fields
from typing import Callable, Iterator

import numpy as np

from .imu_can import ImuCanEncoder
from .kvh1750 import Kvh1750Encoder
from .octans_nmea import encode_cycle
from .octans_stdbin import encode_sample
from .registry import DRIVERS
from .samples import AttitudeSample
from .stim300 import Stim300Encoder

_ATTITUDE_FIELDS = {f.name for f in fields(AttitudeSample)} - {"extra", "flags", "valid"}


# -- truth sources --------------------------------------------------------------------------

@dataclass
class ImuArraySource:
    """IMU truth as arrays: sample end times t [s], dtheta_s (N, 3) [rad], dv_s (N, 3) [m/s]."""

    t: np.ndarray
    dtheta_s: np.ndarray
    dv_s: np.ndarray

    def __iter__(self) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        for i in range(len(self.t)):
            yield float(self.t[i]), self.dtheta_s[i], self.dv_s[i]

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def from_imu(cls, imu) -> "ImuArraySource":
        """From any object with t, dtheta_s, dv_s arrays (e.g. align.simulator.ImuData)."""
        return cls(np.asarray(imu.t), np.asarray(imu.dtheta_s), np.asarray(imu.dv_s))


@dataclass
class AttitudeArraySource:
    """Attitude truth as arrays named like AttitudeSample fields (our signs)."""

    t: np.ndarray
    columns: dict[str, np.ndarray] = field(default_factory=dict)

    def __iter__(self) -> Iterator[tuple[float, AttitudeSample]]:
        for i in range(len(self.t)):
            values = {k: float(v[i]) for k, v in self.columns.items()}
            yield float(self.t[i]), AttitudeSample(t_sensor=float(self.t[i]) % 86400.0, **values)

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def from_reference(cls, ref, time_field: str = "t_valid") -> "AttitudeArraySource":
        """From any object with arrays named like AttitudeSample fields (e.g.
        align.simulator.ReferenceData: t_valid, roll_deg, pitch_deg, heading_true_deg, ...)."""
        cols = {name: np.asarray(getattr(ref, name)) for name in _ATTITUDE_FIELDS - {"t_sensor"}
                if getattr(ref, name, None) is not None}
        return cls(np.asarray(getattr(ref, time_field)), cols)


# -- encoders -------------------------------------------------------------------------------

def make_frame_encoder(driver: str, config: dict | None = None) -> Callable:
    """``encode(index, item) -> bytes`` (CAN: a list of (id, data, is_fd)) for one driver.

    ``item`` is (t, dtheta_s, dv_s) for IMU drivers, (t, AttitudeSample) for attitude drivers.
    Config keys as for the parsers, plus ``protocol`` (octans-nmea, see encode_cycle),
    ``version`` (octans-stdbin), ``latency_s`` (stim300 latency field).
    """
    cfg = dict(config or {})
    if driver not in DRIVERS:
        raise KeyError(f"unknown driver {driver!r}")
    rate = float(cfg.get("rate_hz", 200.0))
    if driver == "stim300":
        dg = cfg.get("datagram", 0x93)
        enc = Stim300Encoder(rate, cfg.get("output", "increment"),
                             int(cfg.get("accel_range_g", 10)),
                             int(dg, 0) if isinstance(dg, str) else int(dg),
                             bool(cfg.get("crlf", False)))
        latency = float(cfg.get("latency_s", 0.0))
        return lambda i, item: enc.encode(item[1], item[2], counter=i, latency_s=latency)
    if driver == "kvh1750":
        kvh = Kvh1750Encoder(rate, cfg.get("output", "increment"))
        return lambda i, item: kvh.encode(item[1], item[2], i)
    if driver == "imu-can":
        can_enc = ImuCanEncoder(rate, cfg.get("dbc"), cfg.get("variant", "classic"),
                                cfg.get("signal_map"))
        return lambda i, item: can_enc.encode(item[1], item[2], i)
    if driver == "octans-nmea":
        protocol = cfg.get("protocol", "gyrocompas1")
        return lambda i, item: encode_cycle(item[1], protocol)
    version = int(cfg.get("version", 3))
    return lambda i, item: encode_sample(item[1], version=version, counter=i)


# -- faults ---------------------------------------------------------------------------------

class FaultInjector:
    """Corrupts frames at random, deterministically for a seed, and counts what it did."""

    def __init__(self, seed: int = 0, garbage_prob: float = 0.0, garbage_len: tuple = (1, 64),
                 bitflip_prob: float = 0.0, drop_prob: float = 0.0, truncate_prob: float = 0.0):
        self.rng = np.random.default_rng(seed)
        self.garbage_prob, self.garbage_len = garbage_prob, garbage_len
        self.bitflip_prob, self.drop_prob = bitflip_prob, drop_prob
        self.truncate_prob = truncate_prob
        self.counts = {"frames": 0, "dropped": 0, "truncated": 0, "flipped": 0,
                       "garbage_bursts": 0, "garbage_bytes": 0}

    def apply(self, frame: bytes) -> bytes:
        """The bytes to send for one frame (maybe nothing, maybe with garbage before it)."""
        rng, c = self.rng, self.counts
        c["frames"] += 1
        out = b""
        if rng.random() < self.garbage_prob:
            n = int(rng.integers(self.garbage_len[0], self.garbage_len[1] + 1))
            out += rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            c["garbage_bursts"] += 1
            c["garbage_bytes"] += n
        if rng.random() < self.drop_prob:
            c["dropped"] += 1
            return out
        data = bytearray(frame)
        if data and rng.random() < self.truncate_prob:
            del data[int(rng.integers(0, len(data))):]
            c["truncated"] += 1
        if data and rng.random() < self.bitflip_prob:
            bit = int(rng.integers(0, 8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
            c["flipped"] += 1
        return out + bytes(data)

    def apply_can(self, messages: list[tuple]) -> list[tuple]:
        """CAN: garbage = a frame with an unused ID (0x7F0) before a message; drop, shorten
        or bit-flip messages. Same probabilities and counts as ``apply``."""
        rng, c = self.rng, self.counts
        out = []
        for arb, data, is_fd in messages:
            c["frames"] += 1
            if rng.random() < self.garbage_prob:
                out.append((0x7F0, rng.integers(0, 256, 8, dtype=np.uint8).tobytes(), False))
                c["garbage_bursts"] += 1
                c["garbage_bytes"] += 8
            if rng.random() < self.drop_prob:
                c["dropped"] += 1
                continue
            data = bytearray(data)
            if rng.random() < self.truncate_prob:
                # keep a length CAN can carry: 0-7 bytes classic, a shorter FD length for FD
                keep = int(rng.integers(0, 8)) if len(data) <= 8 else 32
                del data[keep:]
                c["truncated"] += 1
            if data and rng.random() < self.bitflip_prob:
                bit = int(rng.integers(0, 8 * len(data)))
                data[bit // 8] ^= 1 << (bit % 8)
                c["flipped"] += 1
            out.append((arb, bytes(data), is_fd))
        return out


def render(encode: Callable, source, faults: FaultInjector | None = None) -> bytes:
    """All frames of ``source`` as one byte string, as fast as it can (captures, tests)."""
    parts = []
    for i, item in enumerate(source):
        frame = encode(i, item)
        parts.append(faults.apply(frame) if faults else frame)
    return b"".join(parts)


# -- paced emulators ------------------------------------------------------------------------

class _Paced:
    """A thread that emits one item of the source per 1/rate_hz (absolute schedule, no drift)."""

    def __init__(self, encode: Callable, source, rate_hz: float,
                 faults: FaultInjector | None = None, speed: float = 1.0, loop: bool = False):
        self.encode, self.source, self.rate_hz = encode, source, float(rate_hz)
        self.faults, self.speed, self.loop = faults, float(speed), loop
        self.sent_frames = 0
        self.stalled_frames = 0
        self._stall_until = 0.0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.done = threading.Event()

    def start(self):
        self._open()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=5.0)
        self._close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def stall(self, seconds: float) -> None:
        """Freeze the output for ``seconds``; the device keeps counting meanwhile."""
        self._stall_until = time.monotonic() + seconds

    def disconnect(self) -> None:
        """Close the link and open a new one (what a cable pull and re-plug looks like)."""
        with self._lock:
            self._close()
            self._open()

    def _due(self, item, index: int, pass_offset_s: float) -> float:
        """Device time (s since start) at which an item goes out: its own time stamp when the
        source gives one (a sample leaves at the end of its interval, an OCTANS cycle at its
        validity time), else its index at the nominal rate."""
        if isinstance(item, tuple) and item and isinstance(item[0], float):
            return pass_offset_s + item[0]
        return index / self.rate_hz

    def _run(self) -> None:
        t0 = time.monotonic()
        index = 0
        pass_offset_s = 0.0                  # loop mode: each pass continues the timeline
        while not self._stop.is_set():
            emitted = False
            last_due = pass_offset_s
            for item in self.source:
                if self._stop.is_set():
                    break
                last_due = self._due(item, index, pass_offset_s)
                delay = t0 + last_due / self.speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                frame = self.encode(index, item)
                index += 1
                emitted = True
                if time.monotonic() < self._stall_until:
                    self.stalled_frames += 1
                    continue
                with self._lock:
                    self._send(frame)
                self.sent_frames += 1
            if not self.loop or not emitted:
                break
            pass_offset_s = last_due + 1.0 / self.rate_hz
        self.done.set()


class PtyEmulator(_Paced):
    """A serial device on a real pseudo-terminal: the reader opens ``port`` (the slave path)."""

    def __init__(self, driver: str, source, rate_hz: float, config: dict | None = None,
                 faults: FaultInjector | None = None, speed: float = 1.0, loop: bool = False):
        super().__init__(make_frame_encoder(driver, dict(config or {}, rate_hz=rate_hz)), source,
                         rate_hz, faults, speed, loop)
        self.master: int | None = None
        self.slave: int | None = None
        self.port: str | None = None
        self.overflow_bytes = 0
        self.reconnects = -1

    def _open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)   # no echo, no line discipline: bytes arrive as written
        flags = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self.master, self.slave, self.port = master, slave, os.ttyname(slave)
        self.reconnects += 1

    def _close(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None

    def _send(self, frame: bytes) -> None:
        data = self.faults.apply(frame) if self.faults else frame
        if self.master is None:
            return
        try:
            written = os.write(self.master, data)
        except OSError as exc:
            # Nobody reading: a real device keeps sending and the bytes are lost.
            if exc.errno not in (errno.EAGAIN, errno.EIO):
                raise
            written = 0
        self.overflow_bytes += len(data) - written


class CanEmulator(_Paced):
    """An IMU on a python-can bus (default ``virtual``, in-process)."""

    def __init__(self, source, rate_hz: float, config: dict | None = None,
                 faults: FaultInjector | None = None, speed: float = 1.0, loop: bool = False,
                 channel: str = "imu0", interface: str = "virtual"):
        cfg = dict(config or {}, rate_hz=rate_hz)
        super().__init__(make_frame_encoder("imu-can", cfg), source, rate_hz, faults, speed, loop)
        self.channel, self.interface = channel, interface
        self.fd = cfg.get("variant", "classic") == "fd"
        self.bus = None
        self.reconnects = -1

    def _open(self) -> None:
        import can
        protocol = can.CanProtocol.CAN_FD if self.fd else can.CanProtocol.CAN_20
        self.bus = can.Bus(interface=self.interface, channel=self.channel, protocol=protocol)
        self.reconnects += 1

    def _close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    def _send(self, messages: list[tuple]) -> None:
        import can
        if self.faults:
            messages = self.faults.apply_can(messages)
        for arb, data, is_fd in messages:
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_fd=is_fd,
                                      is_extended_id=arb > 0x7FF, timestamp=time.time()))

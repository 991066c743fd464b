"""`polar-gateway simulate`: a synthetic capture from align.simulator, as fast as it computes.

The capture holds what a live `run` would record (interfaces.md "Capture file"): the IMU's and
the attitude reference's output as the devices would send it, each record with an arrival time
(the sample time plus transmission delay and a small seeded jitter), the configuration that
replays it, and the simulator's truth on the `truth` channel (1 Hz). Scenario options: site,
sea state (motion amplitude scale), sensor grade (gyro and accelerometer biases), link faults
on the IMU (lost datagrams or CAN frames, garbage bytes or unknown-ID CAN frames), and the
device formats:

- IMU: STIM300 0x93 datagrams (38 B, serial 921600 baud), KVH 1750 frames (36 B, serial
  921600 baud), or the SINS increments over CAN of drivers/dbc (classic: four 8-byte frames per
  sample on a 500 kbit/s bus; FD: one 64-byte frame, data phase at 2 Mbit/s), each through the
  driver's own encoder; `imu_rate_hz` (default 200) up to what the link carries.
- Reference: OCTANS NMEA (`octans_std1` cycles, serial 115200), iXblue StdBin V3 (serial
  115200; validity time = UTC time of day), or none (SINS-only alignment).
"""
from __future__ import annotations

import json
import random
import time

import numpy as np

T0_NS = 1_800_000_000_000_000_000     # 2027-01-15: any fixed CLOCK_REALTIME origin will do

IMU_FORMATS = ("stim300", "kvh1750", "imu-can")
REFERENCE_FORMATS = ("octans-nmea", "octans-stdbin", "none")
IMU_PORT, REF_PORT, CAN_PORT = "/dev/ttyUSB0", "/dev/ttyUSB1", "can0"
SERIAL_BAUD = {"stim300": 921600, "kvh1750": 921600, "octans-nmea": 115200, "octans-stdbin": 115200}
SERIAL_FRAME_BYTES = {"stim300": 38, "kvh1750": 36}   # STIM300 0x93 datagram, KVH 1750 frame
CAN_BITRATE = 500_000            # nominal (arbitration) bit rate, the config's can_bitrate
CAN_FD_DATA_BITRATE = 2_000_000  # FD data phase (bit rate switch)
STDBIN_VERSION = 3               # as the real captures (tests/data/ixblue-stdbin) and the driver default
CAN_GARBAGE_ID = 0x7F0           # drivers.emulators.FaultInjector.apply_can: an ID no DBC uses
IMU_JITTER_S, REF_JITTER_S = 150e-6, 300e-6   # mean host scheduling delay (exponential)


def serial_time_s(nbytes: int, baudrate: int) -> float:
    """Transmission time of nbytes at 8N1 (10 bits a byte), rounded to 10 us as a configured
    latency would be."""
    return round(nbytes * 10 / baudrate, 5)


# ---------------------------------------------------------------- CAN bus timing

def _bits(values: np.ndarray, width: int) -> np.ndarray:
    """(N,) unsigned ints -> (N, width) bits, most significant first."""
    shifts = np.arange(width - 1, -1, -1, dtype=np.int64)
    return ((values.astype(np.int64)[:, None] >> shifts) & 1).astype(np.uint8)


def _crc15(bits: np.ndarray) -> np.ndarray:
    """CAN CRC-15 (polynomial 0x4599) of each row of bits."""
    crc = np.zeros(bits.shape[0], np.int64)
    for j in range(bits.shape[1]):
        nxt = bits[:, j].astype(np.int64) ^ (crc >> 14)
        crc = ((crc << 1) & 0x7FFF) ^ (nxt * 0x4599)
    return crc


def _stuff_bits(bits: np.ndarray, split: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Stuff bits a CAN controller inserts into each row (a complementary bit after five equal
    bits, the stuff bit counting in the next run): (count before column `split`, count after)."""
    n, width = bits.shape
    split = width if split is None else split
    before, after = np.zeros(n, np.int64), np.zeros(n, np.int64)
    last = bits[:, 0].astype(np.int8)
    run = np.ones(n, np.int64)
    for j in range(1, width):
        b = bits[:, j].astype(np.int8)
        run = np.where(b == last, run + 1, 1)
        hit = run == 5
        (before if j < split else after)[:] += hit
        last = np.where(hit, 1 - b, b)
        run = np.where(hit, 1, run)
    return before, after


def can_frame_times(ids, datas: list[bytes], fd: bool) -> np.ndarray:
    """Seconds on the bus of each data frame (11-bit IDs, one length), bit stuffing exact.

    Classic: SOF, ID, RTR, IDE, r0, DLC, data, CRC-15 (stuffed), then CRC delimiter, ACK slot
    and delimiter, EOF (7) and intermission (3) at CAN_BITRATE. FD with BRS: SOF..BRS (17 bits)
    and the tail at CAN_BITRATE; ESI, DLC, data (stuffed), stuff count (4), CRC-21 and its 7
    fixed stuff bits at CAN_FD_DATA_BITRATE."""
    n_bytes = len(datas[0])
    ids = np.asarray(ids, np.int64)
    data = np.frombuffer(b"".join(datas), np.uint8).reshape(len(datas), n_bytes)
    data_bits = np.unpackbits(data, axis=1)
    n = len(datas)
    dlc = _bits(np.full(n, min(n_bytes, 8) if not fd else _fd_dlc(n_bytes)), 4)
    zero, one = np.zeros((n, 1), np.uint8), np.ones((n, 1), np.uint8)
    if not fd:
        head = np.hstack([zero, _bits(ids, 11), zero, zero, zero, dlc, data_bits])
        stuffed = np.hstack([head, _bits(_crc15(head), 15)])
        _, extra = _stuff_bits(stuffed, 0)
        return (stuffed.shape[1] + extra + 13) / CAN_BITRATE
    arbitration = np.hstack([zero, _bits(ids, 11), zero, zero, one, zero, one])   # ..FDF r BRS
    stuffed = np.hstack([arbitration, zero, dlc, data_bits])                      # ESI DLC data
    arb_stuff, data_stuff = _stuff_bits(stuffed, arbitration.shape[1])
    crc_len = 17 if n_bytes <= 16 else 21
    fixed = 1 + (4 + crc_len) // 4
    nominal = arbitration.shape[1] + arb_stuff + 13
    fast = (stuffed.shape[1] - arbitration.shape[1]) + data_stuff + 4 + crc_len + fixed
    return nominal / CAN_BITRATE + fast / CAN_FD_DATA_BITRATE


def _fd_dlc(n_bytes: int) -> int:
    from drivers.imu_can import CAN_FD_LENGTHS
    return CAN_FD_LENGTHS.index(n_bytes)


def can_bits_per_sample(can_fd: bool) -> float:
    """Bus bits (nominal-rate equivalent) one sample of the shipped DBCs takes, worst case
    stuffing: the capacity check of the IMU rate."""
    if can_fd:   # 64 data bytes: (17 + 13) nominal + data phase, stuffing <= 1 in 4
        fast = (1 + 4 + 512) * 5 / 4 + 4 + 21 + 7
        return 30 * 5 / 4 + fast * CAN_BITRATE / CAN_FD_DATA_BITRATE
    return 4 * ((19 + 64 + 15) * 5 / 4 + 13)


# ---------------------------------------------------------------- options and configuration

def option_error(imu: str = "stim300", reference: str = "octans-nmea", imu_rate_hz: float | None = None,
                 can_fd: bool = False) -> str | None:
    """The first problem with the device options, as one line naming the option; None if fine."""
    if imu not in IMU_FORMATS:
        return f"--imu: expected one of {', '.join(IMU_FORMATS)}, got {imu!r}"
    if reference not in REFERENCE_FORMATS:
        return f"--reference: expected one of {', '.join(REFERENCE_FORMATS)}, got {reference!r}"
    if can_fd and imu != "imu-can":
        return "--can-fd: only with --imu imu-can"
    rate = 200.0 if imu_rate_hz is None else imu_rate_hz
    if not rate >= 1.0:
        return f"--imu-rate-hz: expected a rate >= 1 Hz, got {rate:g}"
    if imu == "imu-can":
        need = can_bits_per_sample(can_fd) * rate
        if need > CAN_BITRATE:
            return (f"--imu-rate-hz: {rate:g} Hz of {'CAN FD' if can_fd else 'classic CAN'} frames "
                    f"need up to {need / 1e3:.0f} kbit/s, more than the {CAN_BITRATE // 1000} kbit/s bus")
    else:
        need = SERIAL_FRAME_BYTES[imu] * 10 * rate
        if need > SERIAL_BAUD[imu]:
            return (f"--imu-rate-hz: {rate:g} Hz of {imu} frames need {need:.0f} baud, more than "
                    f"the {SERIAL_BAUD[imu]} baud link")
    return None


def _imu_table(imu: str, rate_hz: float, latency_s: float, can_fd: bool) -> str:
    if imu == "stim300":
        return f"""[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "{IMU_PORT}"
baudrate = {SERIAL_BAUD[imu]}
rate_hz = {rate_hz:g}
datagram = 0x93
latency_s = {latency_s:g}          # a 38-byte datagram at 921600 baud
"""
    if imu == "kvh1750":
        return f"""[devices.imu]
role = "imu"
driver = "kvh1750"
transport = "serial"
port = "{IMU_PORT}"
baudrate = {SERIAL_BAUD[imu]}
rate_hz = {rate_hz:g}
latency_s = {latency_s:g}          # a 36-byte frame at 921600 baud

[devices.imu.driver_options]
output = "increment"
temperature_unit = "C"
"""
    what = ("one 64-byte CAN FD frame (data phase 2 Mbit/s)" if can_fd
            else "the last of four 8-byte frames")
    return f"""[devices.imu]
role = "imu"
driver = "imu-can"
transport = "can"
port = "{CAN_PORT}"
can_interface = "socketcan"
can_bitrate = {CAN_BITRATE}
rate_hz = {rate_hz:g}
latency_s = {latency_s:g}          # {what} on a 500 kbit/s bus

[devices.imu.driver_options]
variant = "{'fd' if can_fd else 'classic'}"
"""


def _reference_table(reference: str, latency_s: float) -> str:
    if reference == "none":
        return ""
    note = ("  # the OCTANS output latency + a 73-byte StdBin V3 frame at 115200 baud"
            if reference == "octans-stdbin" else "")
    return f"""
[devices.octans]
role = "attitude_reference"
driver = "{reference}"
transport = "serial"
port = "{REF_PORT}"
baudrate = {SERIAL_BAUD[reference]}
rate_hz = 10
latency_s = {latency_s}{note}
"""


def config_toml(lat_deg: float, lon_deg: float, coarse_s: float, fine_s: float, ref_latency_s: float,
                imu: str = "stim300", reference: str = "octans-nmea", imu_rate_hz: float = 200.0,
                imu_latency_s: float = 0.00041, can_fd: bool = False) -> str:
    """The configuration that replays the capture: the devices as a real configuration of
    them would be written (gateway/config.py checks it)."""
    return f"""# written by polar-gateway simulate
[site]
latitude_deg = {lat_deg}
longitude_deg = {lon_deg}

{_imu_table(imu, imu_rate_hz, imu_latency_s, can_fd)}{_reference_table(reference, ref_latency_s)}
[align]
coarse_s = {coarse_s}
fine_s = {fine_s}
"""


def scenario(lat_deg: float = 85.0, lon_deg: float = 10.0, sea_state: float = 1.0,
             gyro_bias_dph: float | None = None, accel_bias_ug: float | None = None,
             imu_rate_hz: float | None = None):
    """The align.simulator Scenario: `sea_state` scales every motion amplitude of the default
    rocking base (0: still, 1: the default, 2: twice the roll, pitch, yaw, heave, sway);
    the biases replace the default sensor grade's; `imu_rate_hz` the default 200 Hz."""
    from dataclasses import replace

    from align.simulator import Scenario
    sc = Scenario(lat_deg=lat_deg, lon_deg=lon_deg)
    sc = replace(sc, **{k: getattr(sc, k) * sea_state for k in (
        "roll_amp_deg", "pitch_amp_deg", "yaw_amp_deg", "heave_amp_m", "sway_amp_m", "surge_amp_m")})
    if gyro_bias_dph is not None:
        sc = replace(sc, gyro_bias_dph=gyro_bias_dph)
    if accel_bias_ug is not None:
        sc = replace(sc, accel_bias_ug=accel_bias_ug)
    if imu_rate_hz is not None:
        sc = replace(sc, imu_rate_hz=float(imu_rate_hz))
    return sc


# ---------------------------------------------------------------- IMU and reference writers

class _SerialImu:
    """STIM300 or KVH 1750: one datagram per sample, sent when its interval ends."""

    def __init__(self, imu: str, rate_hz: float, faults):
        from drivers.kvh1750 import Kvh1750Encoder
        from drivers.stim300 import Stim300Encoder
        self.driver, self.faults = imu, faults
        if imu == "stim300":
            self.enc = Stim300Encoder(rate_hz=rate_hz, output="increment", accel_range_g=10, datagram=0x93)
        else:
            self.enc = Kvh1750Encoder(rate_hz=rate_hz, output="increment")
        self.latency_s = serial_time_s(SERIAL_FRAME_BYTES[imu], SERIAL_BAUD[imu])
        self.counter = 0
        self.records = 0
        self.lost = 0

    def items(self, imu, rng: random.Random) -> list:
        n = len(imu.t)
        if n == 0:
            return []
        if self.driver == "stim300":
            data = self.enc.encode_batch(imu.dtheta_s, imu.dv_s, counter0=self.counter)
        else:
            data = self.enc.encode_batch(imu.dtheta_s, imu.dv_s, sequence0=self.counter)
        size = len(data) // n
        self.counter = (self.counter + n) % 256
        return [(t + self.latency_s + rng.expovariate(1 / IMU_JITTER_S), "imu",
                 data[i * size:(i + 1) * size]) for i, t in enumerate(imu.t)]

    def write(self, w, payload: bytes, t_ns: int) -> None:
        if self.faults is not None:
            before = self.faults.counts["dropped"]
            payload = self.faults.apply(payload)
            self.lost += self.faults.counts["dropped"] - before   # the datagram lost (garbage may remain)
            if not payload:
                return
        w.add_serial("imu", self.driver, payload, t_ns)
        self.records += 1


class _CanImu:
    """The SINS DBC over CAN: the frames of a sample back to back on the bus from the end of
    its interval, each recorded at the end of its transmission (+ jitter, in order)."""

    def __init__(self, rate_hz: float, can_fd: bool, faults):
        from drivers.imu_can import ImuCanEncoder
        self.enc = ImuCanEncoder(rate_hz, variant="fd" if can_fd else "classic")
        self.fd, self.faults = can_fd, faults
        self.counter = 0
        self.records = 0
        self.lost = 0          # samples with at least one frame lost
        self.bus_free = 0.0
        self.latency_s: float | None = None

    def measure_latency(self, imu) -> float:
        """The configured latency: mean time from a sample's end to the end of its last frame
        (no jitter, no faults), over the given samples (the first second)."""
        frames = [self.enc.encode(imu.dtheta_s[k], imu.dv_s[k], k) for k in range(len(imu.t))]
        per = len(frames[0])
        flat = [f for fs in frames for f in fs]
        dur = self._durations(flat).reshape(len(frames), per)
        self.latency_s = round(float(dur.sum(axis=1).mean()), 5)
        return self.latency_s

    def _durations(self, frames: list[tuple]) -> np.ndarray:
        out = np.empty(len(frames))
        groups: dict[tuple, list[int]] = {}
        for i, (_, data, fd) in enumerate(frames):
            groups.setdefault((bool(fd), len(data)), []).append(i)
        for (fd, _), idx in groups.items():
            out[idx] = can_frame_times([frames[i][0] for i in idx], [frames[i][1] for i in idx], fd)
        return out

    def items(self, imu, rng: random.Random) -> list:
        per_sample = []
        for k, t in enumerate(imu.t):
            frames = self.enc.encode(imu.dtheta_s[k], imu.dv_s[k], self.counter)
            self.counter += 1
            if self.faults is not None:
                before = self.faults.counts["dropped"]
                frames = self.faults.apply_can(frames)
                if self.faults.counts["dropped"] > before:
                    self.lost += 1
            per_sample.append((t, frames))
        flat = [f for _, fs in per_sample for f in fs]
        if not flat:
            return []
        dur = iter(self._durations(flat))
        items, last = [], -1.0
        for t, frames in per_sample:
            start = max(t, self.bus_free)
            for frame in frames:
                start += next(dur)
                last = max(last, start + rng.expovariate(1 / IMU_JITTER_S))   # read in bus order
                items.append((last, "imu", frame))
            self.bus_free = start
        return items

    def write(self, w, frame: tuple, t_ns: int) -> None:
        ident, data, fd = frame
        w.add_can("imu", "imu-can", ident, data, t_ns, extended=ident > 0x7FF, fd=fd, brs=fd)
        self.records += 1


def _reference_items(reference: str, ref, rng: random.Random, counter0: int, tx_s: float) -> list:
    from drivers.octans_nmea import encode_cycle
    from drivers.octans_stdbin import encode_sample
    from drivers.samples import AttitudeSample
    items = []
    day0 = (T0_NS // 10**9) % 86400           # StdBin validity time: UTC time of day
    for i, t in enumerate(ref.t_arrival):
        s = AttitudeSample(roll_deg=float(ref.roll_deg[i]), pitch_deg=float(ref.pitch_deg[i]),
                           heading_true_deg=float(ref.heading_true_deg[i]) % 360.0,
                           surge_speed_mps=float(ref.surge_speed_mps[i]),
                           sway_speed_mps=float(ref.sway_speed_mps[i]),
                           heave_speed_mps=float(ref.heave_speed_mps[i]))
        if reference == "octans-nmea":
            # the simulator's 10 ms reference latency is the whole cycle's, as before
            items.append((t + rng.expovariate(1 / REF_JITTER_S), "ref", encode_cycle(s, "octans_std1")))
        else:
            s.t_sensor = (day0 + float(ref.t_valid[i])) % 86400.0
            frame = encode_sample(s, version=STDBIN_VERSION, counter=counter0 + i)
            items.append((t + tx_s + rng.expovariate(1 / REF_JITTER_S), "ref", frame))
    return items


def simulate(out: str, lat_deg: float = 85.0, lon_deg: float = 10.0, duration_s: float = 300.0,
             seed: int = 1, coarse_s: float = 120.0, fine_s: float = 480.0, sea_state: float = 1.0,
             gyro_bias_dph: float | None = None, accel_bias_ug: float | None = None,
             drop_prob: float = 0.0, garbage_prob: float = 0.0, imu: str = "stim300",
             reference: str = "octans-nmea", imu_rate_hz: float | None = None,
             can_fd: bool = False) -> dict:
    """Write the capture; `drop_prob` / `garbage_prob`: link faults on the IMU
    (drivers.emulators.FaultInjector, seeded: serial, a datagram lost / random bytes before one;
    CAN, a frame lost / a frame with the unused ID 0x7F0 before one)."""
    from align.simulator import Simulator
    from drivers.emulators import FaultInjector
    from gateway.capture import CaptureWriter

    problem = option_error(imu, reference, imu_rate_hz, can_fd)
    if problem:
        raise ValueError(problem)
    sc = scenario(lat_deg, lon_deg, sea_state, gyro_bias_dph, accel_bias_ug, imu_rate_hz)
    sim = Simulator(sc, seed)
    faults = FaultInjector(seed, garbage_prob=garbage_prob, drop_prob=drop_prob) \
        if drop_prob or garbage_prob else None
    rng = random.Random(seed)
    if imu == "imu-can":
        dev = _CanImu(sc.imu_rate_hz, can_fd, faults)
        dev.measure_latency(sim.imu(0.0, 1.0))
    else:
        dev = _SerialImu(imu, sc.imu_rate_hz, faults)
    ref_tx_s = 0.0
    ref_latency_s = sc.ref_latency_s
    if reference == "octans-stdbin":
        from drivers.octans_stdbin import BLOCK_SIZES, HEADER_LEN
        frame_bytes = HEADER_LEN[STDBIN_VERSION] + 4 + sum(BLOCK_SIZES[b] for b in (
            "attitude_heading", "realtime_heave_surge_sway", "ins_user_status", "heave_surge_sway_speed"))
        ref_tx_s = serial_time_s(frame_bytes, SERIAL_BAUD[reference])
        ref_latency_s = round(sc.ref_latency_s + ref_tx_s, 5)
    text = config_toml(lat_deg, lon_deg, coarse_s, fine_s, ref_latency_s, imu, reference,
                       sc.imu_rate_hz, dev.latency_s, can_fd)
    n_samples, n_ref, last_imu_arrival = 0, 0, -1.0
    # chunks closed by size only (no wall-clock flush: the file is the same bytes for a seed)
    with CaptureWriter(out, text, flush_s=float("inf")) as w:
        for t0 in np.arange(0.0, duration_s, 1.0):
            while w.stats()["queued"] > 20_000:     # wait for the writer: it must drop nothing
                time.sleep(0.002)
            imu_data = sim.imu(t0, t0 + 1.0)
            n_samples += len(imu_data.t)
            items = dev.items(imu_data, rng)
            for j, (arrival, kind, payload) in enumerate(items):
                # bytes on one line arrive in order: a datagram is never read before the last
                arrival = max(arrival, last_imu_arrival)
                items[j] = (arrival, kind, payload)
                last_imu_arrival = arrival
            if reference != "none":
                ref = sim.reference(t0, t0 + 1.0)
                items += _reference_items(reference, ref, rng, n_ref, ref_tx_s)
            for arrival, kind, payload in sorted(items, key=lambda x: x[0]):
                t_ns = T0_NS + round(arrival * 1e9)
                if kind == "imu":
                    dev.write(w, payload, t_ns)
                elif reference == "octans-nmea":
                    w.add_serial("octans", "octans-nmea", payload, t_ns)
                    n_ref += 1
                else:
                    w.add_serial("octans", "octans-stdbin", payload, t_ns)
                    n_ref += 1
            truth = sim.truth(t0 + 1.0)
            w.add_truth(T0_NS + round((t0 + 1.0) * 1e9), truth["q_b_to_e"][0].tolist(), lat_deg, lon_deg)
    if w.stats()["dropped"] or w.failure is not None:
        raise RuntimeError(f"{out}: the capture writer lost records ({w.stats()}, {w.failure})")
    summary = {"out": out, "imu_datagrams": dev.records, "reference_cycles": n_ref,
               "duration_s": duration_s, "t0_ns": T0_NS,
               "faults": None if faults is None else dict(faults.counts),
               "imu": imu + ("-fd" if can_fd else ""), "reference": None if reference == "none" else reference,
               "imu_rate_hz": sc.imu_rate_hz, "imu_samples": n_samples,
               "imu_samples_lost": dev.lost, "imu_latency_s": dev.latency_s,
               "reference_latency_s": None if reference == "none" else ref_latency_s}
    return summary


def main(args) -> int:
    summary = simulate(args.out, args.latitude, args.longitude, args.duration, args.seed,
                       args.coarse_s, args.fine_s, sea_state=args.sea_state,
                       gyro_bias_dph=args.gyro_bias_dph, accel_bias_ug=args.accel_bias_ug,
                       drop_prob=args.drop_prob, garbage_prob=args.garbage_prob,
                       imu=args.imu, reference=args.reference, imu_rate_hz=args.imu_rate_hz,
                       can_fd=args.can_fd)
    print(json.dumps(summary))
    return 0

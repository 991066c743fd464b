"""`polar-gateway simulate`: a synthetic capture from align.simulator, as fast as it computes.

The capture holds what a live `run` would record (interfaces.md "Capture file"): the STIM300
datagrams and OCTANS NMEA cycles as the devices would send them, each with an arrival time
(the sample time plus transmission delay and a small seeded jitter), the configuration that
replays it, and the simulator's truth on the `truth` channel (1 Hz). Scenario options: site,
sea state (motion amplitude scale), sensor grade (gyro and accelerometer biases), link faults
on the IMU (lost datagrams, garbage bytes); the device formats are STIM300 0x93 and OCTANS NMEA.
"""
from __future__ import annotations

import json
import random

import numpy as np

T0_NS = 1_800_000_000_000_000_000     # 2027-01-15: any fixed CLOCK_REALTIME origin will do


def config_toml(lat_deg: float, lon_deg: float, coarse_s: float, fine_s: float, ref_latency_s: float) -> str:
    return f"""# written by polar-gateway simulate
[site]
latitude_deg = {lat_deg}
longitude_deg = {lon_deg}

[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "/dev/ttyUSB0"
baudrate = 921600
rate_hz = 200
datagram = 0x93
latency_s = 0.00041          # a 38-byte datagram at 921600 baud

[devices.octans]
role = "attitude_reference"
driver = "octans-nmea"
transport = "serial"
port = "/dev/ttyUSB1"
baudrate = 115200
rate_hz = 10
latency_s = {ref_latency_s}

[align]
coarse_s = {coarse_s}
fine_s = {fine_s}
"""


def scenario(lat_deg: float = 85.0, lon_deg: float = 10.0, sea_state: float = 1.0,
             gyro_bias_dph: float | None = None, accel_bias_ug: float | None = None):
    """The align.simulator Scenario: `sea_state` scales every motion amplitude of the default
    rocking base (0: still, 1: the default, 2: twice the roll, pitch, yaw, heave, sway);
    the biases replace the default sensor grade's."""
    from dataclasses import replace

    from align.simulator import Scenario
    sc = Scenario(lat_deg=lat_deg, lon_deg=lon_deg)
    sc = replace(sc, **{k: getattr(sc, k) * sea_state for k in (
        "roll_amp_deg", "pitch_amp_deg", "yaw_amp_deg", "heave_amp_m", "sway_amp_m", "surge_amp_m")})
    if gyro_bias_dph is not None:
        sc = replace(sc, gyro_bias_dph=gyro_bias_dph)
    if accel_bias_ug is not None:
        sc = replace(sc, accel_bias_ug=accel_bias_ug)
    return sc


def simulate(out: str, lat_deg: float = 85.0, lon_deg: float = 10.0, duration_s: float = 300.0,
             seed: int = 1, coarse_s: float = 120.0, fine_s: float = 480.0, sea_state: float = 1.0,
             gyro_bias_dph: float | None = None, accel_bias_ug: float | None = None,
             drop_prob: float = 0.0, garbage_prob: float = 0.0) -> dict:
    """Write the capture; `drop_prob` / `garbage_prob`: link faults on the IMU datagrams
    (drivers.emulators.FaultInjector, seeded: a datagram lost, random bytes before one)."""
    from align.simulator import Simulator
    from drivers.emulators import FaultInjector
    from drivers.octans_nmea import encode_cycle
    from drivers.samples import AttitudeSample
    from drivers.stim300 import Stim300Encoder
    from gateway.capture import CaptureWriter

    sc = scenario(lat_deg, lon_deg, sea_state, gyro_bias_dph, accel_bias_ug)
    sim = Simulator(sc, seed)
    faults = FaultInjector(seed, garbage_prob=garbage_prob, drop_prob=drop_prob) \
        if drop_prob or garbage_prob else None
    enc = Stim300Encoder(rate_hz=sc.imu_rate_hz, output="increment", accel_range_g=10, datagram=0x93)
    rng = random.Random(seed)
    text = config_toml(lat_deg, lon_deg, coarse_s, fine_s, sc.ref_latency_s)
    counter, n_imu, n_ref = 0, 0, 0
    with CaptureWriter(out, text) as w:
        for t0 in np.arange(0.0, duration_s, 1.0):
            imu = sim.imu(t0, t0 + 1.0)
            ref = sim.reference(t0, t0 + 1.0)
            data = enc.encode_batch(imu.dtheta_s, imu.dv_s, counter0=counter)
            size = len(data) // len(imu.t)
            counter = (counter + len(imu.t)) % 256
            items = []
            for i, t in enumerate(imu.t):   # 38 bytes at 921600 baud, plus scheduling jitter
                arrival = t + 0.00041 + rng.expovariate(1 / 150e-6)
                items.append((arrival, "imu", data[i * size:(i + 1) * size]))
            for i, t in enumerate(ref.t_arrival):
                s = AttitudeSample(roll_deg=float(ref.roll_deg[i]), pitch_deg=float(ref.pitch_deg[i]),
                                   heading_true_deg=float(ref.heading_true_deg[i]) % 360.0,
                                   surge_speed_mps=float(ref.surge_speed_mps[i]),
                                   sway_speed_mps=float(ref.sway_speed_mps[i]),
                                   heave_speed_mps=float(ref.heave_speed_mps[i]))
                items.append((t + rng.expovariate(1 / 300e-6), "ref", encode_cycle(s, "octans_std1")))
            for arrival, kind, payload in sorted(items, key=lambda x: x[0]):
                t_ns = T0_NS + round(arrival * 1e9)
                if kind == "imu" and faults is not None:
                    payload = faults.apply(payload)
                    if not payload:
                        continue                  # a datagram the link lost
                if kind == "imu":
                    w.add_serial("imu", "stim300", payload, t_ns)
                    n_imu += 1
                else:
                    w.add_serial("octans", "octans-nmea", payload, t_ns)
                    n_ref += 1
            truth = sim.truth(t0 + 1.0)
            w.add_truth(T0_NS + round((t0 + 1.0) * 1e9), truth["q_b_to_e"][0].tolist(), lat_deg, lon_deg)
    return {"out": out, "imu_datagrams": n_imu, "reference_cycles": n_ref, "duration_s": duration_s,
            "t0_ns": T0_NS, "faults": None if faults is None else dict(faults.counts)}


def main(args) -> int:
    summary = simulate(args.out, args.latitude, args.longitude, args.duration, args.seed,
                       args.coarse_s, args.fine_s, sea_state=args.sea_state,
                       gyro_bias_dph=args.gyro_bias_dph, accel_bias_ug=args.accel_bias_ug,
                       drop_prob=args.drop_prob, garbage_prob=args.garbage_prob)
    print(json.dumps(summary))
    return 0

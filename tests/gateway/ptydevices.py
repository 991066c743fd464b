"""Test devices on real pseudo-terminals: a STIM300 and an OCTANS fed by align.simulator.

A thread writes the encoded bytes to the pty masters at their simulated times (divided by
`speed`). The masters are non-blocking: bytes the gateway is not reading yet are dropped and
counted, as a real device would lose them. `unplug()` closes a master (the device disappears);
`replug()` opens a new pty behind the same symlink path.
"""
from __future__ import annotations

import os
import threading
import time
import tty


from align.simulator import Scenario, Simulator
from drivers.octans_nmea import encode_cycle
from drivers.samples import AttitudeSample
from drivers.stim300 import Stim300Encoder


class PtyPort:
    """A pty whose slave is reachable at a stable symlink path."""

    def __init__(self, link_path: str):
        self.path = link_path
        self.master = self.slave = None
        self.dropped = 0
        self.written = 0
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        tmp = self.path + ".new"
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.path)

    def unplug(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                os.close(fd)
        self.master = self.slave = None

    def write(self, data: bytes) -> None:
        if self.master is None:
            self.dropped += len(data)
            return
        try:
            n = os.write(self.master, data)
            self.written += n
            self.dropped += len(data) - n
        except (BlockingIOError, OSError):
            self.dropped += len(data)


class PtyDevices:
    """STIM300 (0x93, increments, 200 Hz) and OCTANS NMEA (10 Hz) from one simulator run."""

    def __init__(self, tmpdir, scenario: Scenario | None = None, seed: int = 1, speed: float = 1.0,
                 imu_latency_s: float = 0.0):
        self.sim = Simulator(scenario or Scenario(), seed)
        self.speed = speed
        self.imu = PtyPort(os.path.join(str(tmpdir), "stim300"))
        self.ref = PtyPort(os.path.join(str(tmpdir), "octans"))
        self.enc = Stim300Encoder(rate_hz=self.sim.sc.imu_rate_hz, output="increment",
                                  accel_range_g=10, datagram=0x93)
        self.imu_latency_s = imu_latency_s
        self.imu_paused = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ptydevices", daemon=True)
        self.t_sim = 0.0
        self.start_wall = None

    def start(self) -> "PtyDevices":
        self.start_realtime_ns = time.time_ns()
        self.start_wall = time.monotonic()
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        self.imu.unplug()
        self.ref.unplug()

    def truth(self, t_s: float):
        return self.sim.truth(t_s)

    def sim_time(self, wall_ns: int) -> float:
        """Simulated time of what was written at CLOCK_REALTIME wall_ns."""
        return (wall_ns - self.start_realtime_ns) / 1e9 * self.speed

    def _run(self) -> None:
        block = 1.0
        t0 = 0.0
        counter = 0
        while not self._stop.is_set():
            imu = self.sim.imu(t0, t0 + block)
            ref = self.sim.reference(t0, t0 + block)
            events = [(float(t), "imu", i) for i, t in enumerate(imu.t)]
            events += [(float(t), "ref", i) for i, t in enumerate(ref.t_arrival)]
            events.sort(key=lambda e: e[0])
            data = self.enc.encode_batch(imu.dtheta_s, imu.dv_s, counter0=counter,
                                         latency_s=self.imu_latency_s)
            size = len(data) // max(1, len(imu.t))
            counter = (counter + len(imu.t)) % 256
            self._play(events, data, size, ref)
            t0 += block

    def _play(self, events, data, size, ref) -> None:
        k = 0
        while k < len(events) and not self._stop.is_set():
            now_sim = (time.monotonic() - self.start_wall) * self.speed
            chunk = bytearray()
            while k < len(events) and events[k][0] <= now_sim:
                t, kind, i = events[k]
                if kind == "imu":
                    if not self.imu_paused:
                        chunk += data[i * size:(i + 1) * size]
                else:
                    self.ref.write(self._nmea(ref, i))
                self.t_sim = t
                k += 1
            if chunk:
                self.imu.write(bytes(chunk))
            time.sleep(0.002)

    @staticmethod
    def _nmea(ref, i) -> bytes:
        s = AttitudeSample(roll_deg=float(ref.roll_deg[i]), pitch_deg=float(ref.pitch_deg[i]),
                           heading_true_deg=float(ref.heading_true_deg[i]) % 360.0,
                           surge_speed_mps=float(ref.surge_speed_mps[i]),
                           sway_speed_mps=float(ref.sway_speed_mps[i]),
                           heave_speed_mps=float(ref.heave_speed_mps[i]))
        return encode_cycle(s, "octans_std1")


def config_text(devs: PtyDevices, port: int, prefix: str = "t/gw", coarse_s: float = 10.0,
                fine_s: float = 300.0, state_rate_hz: float = 10.0, extra: str = "") -> str:
    sc = devs.sim.sc
    return f"""
[site]
latitude_deg = {sc.lat_deg}
longitude_deg = {sc.lon_deg}

[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "{devs.imu.path}"
baudrate = 921600
rate_hz = 200
reconnect_min_s = 0.1
reconnect_max_s = 0.5

[devices.octans]
role = "attitude_reference"
driver = "octans-nmea"
transport = "serial"
port = "{devs.ref.path}"
baudrate = 115200
rate_hz = 10
latency_s = {sc.ref_latency_s}
reconnect_min_s = 0.1
reconnect_max_s = 0.5

[align]
coarse_s = {coarse_s}
fine_s = {fine_s}

[zenoh]
prefix = "{prefix}"
listen = ["tcp/127.0.0.1:{port}"]

[publish]
state_rate_hz = {state_rate_hz}
health_rate_hz = 5
{extra}
"""

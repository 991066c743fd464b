"""Gateway latency, CPU and memory: `polar-gateway run` in its own process against a STIM300
and an OCTANS on real ptys, a Zenoh subscriber in this process.

- latency: from the IMU datagram written on the pty to the align/state message that carries it
  (imu_time_ns = the newest sample's time), received here. imu_time_ns is that datagram's
  de-jittered arrival (the lower envelope of arrival times, docs/timesync.md), which on a pty is
  its write time plus some tens of microseconds; so latency = receive time - imu_time_ns.
- CPU: utime + stime of the gateway process over the measured window (/proc/PID/stat), in % of
  one core.
- RSS: VmRSS of the gateway process, sampled every --rss-every seconds.

The devices are written by a separate process (so their Python work shares no GIL with either
side). Examples:
    python3 benchmarks/latency.py --rate 200 --duration 30            # state at 200 Hz
    python3 benchmarks/latency.py --rate 2000 --state-rate 10 --duration 30
    python3 benchmarks/latency.py --rate 200 --state-rate 10 --duration 1800 --rss-every 60
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pty_at(link: str) -> tuple[int, int]:
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    os.symlink(os.ttyname(slave), link)
    return master, slave


def writer(imu_link: str, ref_link: str, rate: float, duration: float, ready, stop, written, start_ns) -> None:
    """Device process: STIM300 0x93 datagrams at `rate`, OCTANS cycles at 10 Hz, from the
    simulator, each written at its own time (absolute schedule); written[k] = CLOCK_REALTIME ns
    just before datagram k was written, start_ns = the schedule's origin."""
    from align.simulator import Scenario, Simulator
    from drivers.octans_nmea import encode_cycle
    from drivers.samples import AttitudeSample
    from drivers.stim300 import Stim300Encoder
    imu_m, _imu_s = pty_at(imu_link)
    ref_m, _ref_s = pty_at(ref_link)
    sim = Simulator(Scenario(imu_rate_hz=rate), 1)
    enc = Stim300Encoder(rate_hz=rate, datagram=0x93)
    ready.set()
    time.sleep(1.5)                     # let the gateway open the ports (earlier bytes are lost)
    start, counter, block = time.monotonic(), 0, 10.0
    start_ns.value = time.time_ns()
    for t0 in range(0, int(duration) + 1, int(block)):
        imu, ref = sim.imu(t0, t0 + block), sim.reference(t0, t0 + block)
        data = enc.encode_batch(imu.dtheta_s, imu.dv_s, counter0=counter)
        size = len(data) // len(imu.t)
        counter = (counter + len(imu.t)) % 256
        cycles = {round(float(t) * 10): encode_cycle(AttitudeSample(
            roll_deg=float(ref.roll_deg[i]), pitch_deg=float(ref.pitch_deg[i]),
            heading_true_deg=float(ref.heading_true_deg[i]) % 360.0), "octans_std1")
            for i, t in enumerate(ref.t_valid)}
        for i, t in enumerate(imu.t):
            if stop.is_set():
                return
            delay = start + float(t) - 1.0 / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            k = round(float(t) * rate) - 1          # sample k ends at (k + 1) / rate
            try:
                if 0 <= k < len(written):
                    written[k] = time.time_ns()
                os.write(imu_m, data[i * size:(i + 1) * size])
                tenth = round(float(t) * 10)
                if abs(float(t) * 10 - tenth) < 1e-6 and tenth in cycles:
                    os.write(ref_m, cycles[tenth])
            except BlockingIOError:
                pass                    # nobody reading: a real device loses the bytes too


def config(imu: str, ref: str, port: int, rate: float, state_rate: float, publish_every: int) -> str:
    return f"""
[site]
latitude_deg = 85.0
longitude_deg = 10.0
[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "{imu}"
baudrate = 921600
rate_hz = {rate}
publish_every = {publish_every}
[devices.octans]
role = "attitude_reference"
driver = "octans-nmea"
transport = "serial"
port = "{ref}"
baudrate = 115200
rate_hz = 10
[zenoh]
prefix = "bench/gw"
listen = ["tcp/127.0.0.1:{port}"]
[publish]
state_rate_hz = {state_rate}
"""


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds per thread name (zenoh's runtime threads, the engine, the loop...)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(q * len(v)))]


def run(rate: float, state_rate: float, duration: float, warmup: float, rss_every: float,
        publish_every: int, profile: str | None = None, dump: str | None = None) -> dict:
    import zenoh

    from gateway.zenoh_io import client_config
    tmp = tempfile.mkdtemp(prefix="gw-bench-")
    imu, ref, port = f"{tmp}/imu", f"{tmp}/octans", free_port()
    cfg = Path(tmp, "bench.toml")
    cfg.write_text(config(imu, ref, port, rate, state_rate, publish_every))
    ctx = multiprocessing.get_context("fork")
    ready, stop = ctx.Event(), ctx.Event()
    total = duration + warmup + 5
    written = ctx.Array("q", int(rate * (total + 11)), lock=False)
    start_ns = ctx.Value("q", 0, lock=False)
    dev = ctx.Process(target=writer, args=(imu, ref, rate, total, ready, stop, written, start_ns),
                      daemon=True)
    dev.start()
    ready.wait(10)
    prof = ["-m", "cProfile", "-o", profile] if profile else []
    gw = subprocess.Popen([sys.executable, *prof, "-m", "gateway", "run", "--config", str(cfg)], cwd=REPO,
                          stderr=subprocess.PIPE, text=True)
    got: list[tuple[int, int]] = []         # (receive ns, imu_time_ns)
    lock = threading.Lock()
    measuring = threading.Event()

    def on_state(sample):
        t_recv = time.time_ns()
        if not measuring.is_set():
            return
        t = json.loads(sample.payload.to_bytes()).get("imu_time_ns")
        if t:
            with lock:
                got.append((t_recv, t))

    rss = []
    try:
        with zenoh.open(client_config([f"tcp/127.0.0.1:{port}"])) as s:
            sub = s.declare_subscriber("bench/gw/align/state", on_state)
            time.sleep(warmup)
            measuring.set()
            cpu0, t0, threads0 = proc_cpu_s(gw.pid), time.monotonic(), thread_cpu_s(gw.pid)
            next_rss = t0
            while time.monotonic() - t0 < duration:
                if time.monotonic() >= next_rss:
                    rss.append((round(time.monotonic() - t0, 1), round(proc_rss_mb(gw.pid), 1)))
                    next_rss += rss_every
                time.sleep(0.2)
                if gw.poll() is not None:
                    raise RuntimeError(f"gateway exited: {gw.stderr.read()}")
            span = time.monotonic() - t0
            cpu = (proc_cpu_s(gw.pid) - cpu0) / span * 100
            threads = {k: round((v - threads0.get(k, 0.0)) / span * 100, 1)
                       for k, v in thread_cpu_s(gw.pid).items()}
            threads = {k: v for k, v in sorted(threads.items(), key=lambda kv: -kv[1]) if v > 0}
            measuring.clear()
            rss.append((round(time.monotonic() - t0, 1), round(proc_rss_mb(gw.pid), 1)))
            sub.undeclare()
    finally:
        stop.set()
        gw.send_signal(signal.SIGTERM)
        rc = gw.wait(10)
        dev.join(5)
    with lock:
        pairs = list(got)
    # imu_time_ns of datagram k is its de-jittered arrival, within tens of us of its write:
    # k is the scheduled slot nearest to it, the latency is measured from its actual write
    lat, rows = [], []
    for t_recv, t in pairs:
        k = round((t - start_ns.value) * rate / 1e9)       # slot k is written at start + k / rate
        if 0 <= k < len(written) and written[k]:
            lat.append((t_recv - written[k]) / 1e3)
            rows.append((k, written[k], t_recv))
    if dump:
        Path(dump).write_text("".join(f"{k} {w} {r}\n" for k, w, r in rows))
    return {"imu_rate_hz": rate, "state_rate_hz": state_rate, "sensor_publish_every": publish_every,
            "duration_s": duration, "states": len(lat),
            "latency_us": {"p50": pct(lat, 0.5), "p90": pct(lat, 0.9), "p99": pct(lat, 0.99),
                           "max": max(lat) if lat else None},
            "cpu_percent_of_one_core": round(cpu, 1), "cpu_percent_by_thread": threads,
            "rss_mb": rss, "gateway_exit": rc}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rate", type=float, default=200.0, help="IMU rate, Hz")
    p.add_argument("--state-rate", type=float, default=None, help="align/state rate (default: the IMU rate)")
    p.add_argument("--duration", type=float, default=30.0, help="measured seconds")
    p.add_argument("--warmup", type=float, default=5.0)
    p.add_argument("--rss-every", type=float, default=10.0)
    p.add_argument("--publish-every", type=int, default=1, help="sensors/imu decimation (0: off)")
    p.add_argument("--profile", metavar="FILE", help="run the gateway under cProfile (main thread)")
    p.add_argument("--dump", metavar="FILE", help="write 'k write_ns receive_ns' per state")
    a = p.parse_args()
    out = run(a.rate, a.state_rate or a.rate, a.duration, a.warmup, a.rss_every, a.publish_every,
              a.profile, a.dump)
    lat = out["latency_us"]
    if lat["p50"] is not None:
        out["latency_us"] = {k: round(v, 1) for k, v in lat.items()}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

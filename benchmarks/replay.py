"""Replay and recording costs: `replay --speed max` end to end, and `record` at 2 kHz.

1. replay: `polar-gateway simulate` writes a capture of --minutes (default 10) of a 200 Hz
   STIM300 and a 10 Hz OCTANS; `polar-gateway replay CAPTURE --speed max` runs in a subprocess,
   timed from start to exit (interpreter start-up, reading, drivers, timesync, engine,
   publications), without an output file (the summary line: the answer; the engine then runs
   in a process of its own, on the second core) and with `--output FILE` (every publication as
   JSONL). Prints the real-time factor (captured seconds / wall seconds) of each run, and the
   best and the median. The packages are byte-compiled first, as an installed package is. Then, in this process, the block replay by stage (CPU seconds of each
   gateway.replay_blocks step, the read of the capture separately) and the record-by-record
   replay it stands for (`replay(..., paced_only=True)`, what --speed 1|N runs), for comparison.
   --profile adds a cProfile of the block replay, by module.
2. record: a STIM300 emulator (drivers.emulators.PtyEmulator, align.simulator data) sends
   2000 datagrams/s on a real pty; `polar-gateway record` captures it for --record-s seconds.
   Prints the recorder's CPU (utime + stime from /proc, over the sending period, as % of one
   core), and the frames lost, counted: datagrams sent minus datagrams in the capture (its
   bytes parsed back by the stim300 driver, which also counts sequence gaps), and the writer's
   own dropped counter.

Run: `python3 benchmarks/replay.py` (about 1 minute); `--profile` for the profile.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def gateway(*args, **kw):
    return subprocess.run([sys.executable, "-m", "gateway", *args], cwd=REPO, capture_output=True,
                          text=True, check=True, **kw)


def bench_replay(tmp: Path, minutes: float, runs: int, profile: bool) -> None:
    # byte-compiled first, as an installed package is (pip compiles on install): with
    # PYTHONDONTWRITEBYTECODE set, every changed module would be compiled again at each start
    subprocess.run([sys.executable, "-m", "compileall", "-q", "align", "drivers", "gateway"],
                   cwd=REPO, check=True, capture_output=True)
    cap = tmp / "sim.mcap"
    t0 = time.perf_counter()
    gateway("simulate", "--out", str(cap), "--duration", str(minutes * 60), "--seed", "3")
    print(f"simulate: {minutes * 60:.0f} s of data in {time.perf_counter() - t0:.1f} s "
          f"({cap.stat().st_size / 1e6:.1f} MB)")
    for output in (False, True):
        walls = []
        for i in range(runs if not output else max(1, runs // 2)):
            out = tmp / f"replay{i}.jsonl"
            extra = ["--output", str(out)] if output else []
            t0 = time.perf_counter()
            r = gateway("replay", str(cap), "--speed", "max", *extra)
            wall = time.perf_counter() - t0
            walls.append(wall)
            s = json.loads(r.stdout.strip().splitlines()[-1])
            size = f"; {out.stat().st_size / 1e6:.0f} MB of JSONL" if output else ""
            print(f"replay --speed max{' --output' if output else ''} run {i + 1}: {s['records']} "
                  f"records in {wall:.2f} s = {s['records'] / wall:,.0f} records/s, "
                  f"{minutes * 60 / wall:.0f}x real time; phase {s['phase']}{size}")
        walls.sort()
        print(f"replay --speed max{' --output' if output else ''}: best {minutes * 60 / walls[0]:.0f}x, "
              f"median {minutes * 60 / walls[len(walls) // 2]:.0f}x real time over {len(walls)} runs")
    stages(cap)
    if profile:
        profile_blocks(cap)


def stages(cap: Path) -> None:
    """CPU seconds per step of the block replay (in this process, after the imports), and the
    record-by-record replay of the same capture."""
    from align.engine import AlignmentEngine
    from gateway import capture, replay_blocks
    from gateway.replay import replay
    spent: dict[str, float] = defaultdict(float)

    def timed(cls, name, label):
        fn = getattr(cls, name)

        def wrapper(*a, **k):
            t = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                spent[label] += time.process_time() - t
        setattr(cls, name, wrapper)
        return lambda: setattr(cls, name, fn)

    B = replay_blocks.BlockReplay
    B.engine_process = False        # the engine in this process, so that its time is seen here
    undo = [timed(capture.Capture, "record_arrays", "read the capture (record_arrays)")
            if hasattr(capture.Capture, "record_arrays") else lambda: None,
            timed(B, "_bulk_imu", "IMU: bulk decode + timesync"), timed(B, "_stamp", "  of which timesync"),
            timed(B, "_other_devices", "OCTANS: read by read through its runner"),
            timed(B, "_engine_input", "engine input"), timed(B, "_with_states", "state marks"),
            timed(AlignmentEngine, "add_block", "engine (add_block)"),
            timed(AlignmentEngine, "_resolve_marks", "  of which state attitudes"),
            timed(AlignmentEngine, "add_reference", "  of which add_reference"),
            timed(B, "_publish", "publication queue"), timed(B, "_health", "health")]
    t0 = time.process_time()
    replay(str(cap))
    total = time.process_time() - t0
    for u in undo:
        u()
    B.engine_process = True
    print(f"block replay in this process (the engine too), no output: {total:.3f} s CPU "
          f"(timing wrappers included)")
    for label, sec in spent.items():
        print(f"  {sec:6.3f} s  {label}")
    t0 = time.process_time()
    replay(str(cap), paced_only=True)
    print(f"record-by-record replay (paced_only, what --speed 1|N runs) in this process, no output: "
          f"{time.process_time() - t0:.2f} s CPU")


def profile_blocks(cap: Path) -> None:
    from gateway.replay import replay
    pr = cProfile.Profile()
    with open(os.devnull, "w") as devnull:
        pr.enable()
        replay(str(cap), out=devnull)
        pr.disable()
    st = pstats.Stats(pr)
    by_module: dict[str, float] = defaultdict(float)
    for (file, _line, _fn), (_cc, _nc, tt, _ct, _callers) in st.stats.items():
        key = file.replace(str(REPO) + "/", "") if str(REPO) in file else \
            "site-packages/" + file.split("site-packages/")[-1].split("/")[0] if "site-packages" in file \
            else "python stdlib / builtins"
        by_module[key] += tt
    total = sum(by_module.values())
    print(f"profile of the block replay with --output (cProfile, own time by file, {total:.1f} s under the profiler):")
    for key, tt in sorted(by_module.items(), key=lambda x: -x[1])[:15]:
        print(f"  {tt:6.2f} s {100 * tt / total:5.1f} %  {key}")
    s = io.StringIO()
    st.stream = s
    st.sort_stats("tottime").print_stats(12)
    print(s.getvalue().split("\n", 7)[-1][:3000])


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_record(tmp: Path, seconds: float, rate_hz: float = 2000.0) -> None:
    from align.simulator import Scenario, Simulator
    from drivers.emulators import ImuArraySource, PtyEmulator
    from drivers.stim300 import Stim300Parser
    from gateway.capture import read_capture
    sim = Simulator(Scenario(imu_rate_hz=rate_hz), 1)
    src = ImuArraySource.from_imu(sim.imu(0.0, seconds))
    emu = PtyEmulator("stim300", src, rate_hz, {"datagram": 0x93})
    emu._open()                      # the pty exists before the recorder opens it
    cfg = tmp / "rec.toml"
    cfg.write_text(f"""[site]
latitude_deg = 85.0
longitude_deg = 10.0

[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "{emu.port}"
baudrate = 921600
rate_hz = {rate_hz}
datagram = 0x93
stall_timeout_s = 10     # the emulator starts 0.5 s after the port opens: not a stall
""")
    out = tmp / "rec.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "gateway", "record", "--config", str(cfg),
                             "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    end = time.monotonic() + 20.0
    while emu.port not in {os.path.realpath(f"/proc/{proc.pid}/fd/{n}")
                           for n in os.listdir(f"/proc/{proc.pid}/fd")}:
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise SystemExit(f"record did not open {emu.port}: {proc.communicate()}")
        time.sleep(0.05)
    time.sleep(0.5)                  # start-up CPU (imports) is over
    import threading
    c0, w0 = cpu_s(proc.pid), time.monotonic()
    emu._thread = threading.Thread(target=emu._run, daemon=True)
    emu._thread.start()
    emu._thread.join()
    c1, w1 = cpu_s(proc.pid), time.monotonic()
    time.sleep(0.5)                  # the last reads reach the writer
    proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=30)
    emu.stop()
    summary = json.loads(stdout.strip().splitlines()[-1])
    print("recorder:", json.dumps(summary["devices"]))
    data = b"".join(r.payload for r in read_capture(out).records())
    parser = Stim300Parser(rate_hz=rate_hz, datagram=0x93)
    got = len(parser.feed(data))
    lost = emu.sent_frames - got
    reads = summary["devices"]["imu"]["reads"]
    print(f"record at {rate_hz:.0f} Hz for {w1 - w0:.1f} s: sent {emu.sent_frames} datagrams "
          f"({emu.overflow_bytes} bytes overflowed at the pty), captured {got} in {reads} reads "
          f"(records), lost {lost}; parser sequence gaps {parser.counters['sequence_gaps']}, "
          f"checksum errors {parser.counters['checksum_errors']}; writer dropped "
          f"{summary['writer']['dropped']}; recorder CPU {100 * (c1 - c0) / (w1 - w0):.1f} % of a core; "
          f"{out.stat().st_size / max(1, got):.1f} B per datagram on disk")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--record-s", type=float, default=20.0)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--skip-replay", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        if not args.skip_replay:
            bench_replay(Path(d), args.minutes, args.runs, args.profile)
        bench_record(Path(d), args.record_s)


if __name__ == "__main__":
    main()

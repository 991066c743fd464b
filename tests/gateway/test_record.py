"""Recording against emulated devices on real ptys, then replaying the capture.

`polar-gateway record` (capture only) and `polar-gateway run` with `[record] path` run in
subprocesses; drivers.emulators.PtyEmulator devices fed by align.simulator write to real ptys
in this process. Every byte the emulators sent must be in the capture, the file must be complete
after SIGTERM, and `replay` of it must reproduce the alignment.
"""
import bisect
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from align.simulator import Scenario, Simulator
from drivers.emulators import AttitudeArraySource, ImuArraySource, PtyEmulator
from gateway.capture import read_capture, rotated_paths

REPO = Path(__file__).resolve().parents[2]
STIM300_BYTES = 38          # datagram 0x93 with CRC and CR LF off


def config(imu_port, ref_port, port, coarse_s=10.0, extra=""):
    sc = Scenario()
    return f"""
[site]
latitude_deg = {sc.lat_deg}
longitude_deg = {sc.lon_deg}

[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "{imu_port}"
baudrate = 921600
rate_hz = 200
datagram = 0x93

[devices.octans]
role = "attitude_reference"
driver = "octans-nmea"
transport = "serial"
port = "{ref_port}"
baudrate = 115200
rate_hz = 10
latency_s = {sc.ref_latency_s}

[align]
coarse_s = {coarse_s}
fine_s = 300

[zenoh]
prefix = "rec/gw"
listen = ["tcp/127.0.0.1:{port}"]
{extra}
"""


class Devices:
    """A STIM300 and an OCTANS (NMEA) emulator on ptys, one simulator run, 1x time."""

    def __init__(self, seed=5, duration_s=60.0):
        self.sim = Simulator(Scenario(), seed)
        imu = ImuArraySource.from_imu(self.sim.imu(0.0, duration_s))
        ref = AttitudeArraySource.from_reference(self.sim.reference(0.0, duration_s), "t_valid")
        self.imu = PtyEmulator("stim300", imu, 200.0, {"datagram": 0x93})
        self.ref = PtyEmulator("octans-nmea", ref, 10.0, {"protocol": "octans_std1"})
        self.imu._open()             # the ports exist before the gateway opens them
        self.ref._open()
        self.imu.start, self.ref.start = self._started(self.imu), self._started(self.ref)
        self.t0_ns = None

    @staticmethod
    def _started(emu):
        import threading

        def start():
            emu._thread = threading.Thread(target=emu._run, daemon=True)
            emu._thread.start()
        return start

    def go(self):
        self.t0_ns = time.time_ns()        # simulated t = 0 at this CLOCK_REALTIME instant
        self.imu.start()
        self.ref.start()

    def halt(self):
        """Stop sending but keep the ptys open: closing a master discards bytes still in the
        slave's buffer, which would look like a recording loss."""
        for emu in (self.imu, self.ref):
            emu._stop.set()
            emu._thread.join(5.0)

    def stop(self):
        self.imu.stop()
        self.ref.stop()


@pytest.fixture
def devices():
    d = Devices()
    yield d
    d.stop()


def start(args):
    return subprocess.Popen([sys.executable, "-m", "gateway", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def stop(proc, sig=signal.SIGTERM):
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=15)
    return proc.returncode, out, err


def replay(path, *extra):
    r = subprocess.run([sys.executable, "-m", "gateway", "replay", str(path), *extra], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def wait_open(proc, emus, timeout=10.0):
    """Until the gateway holds both ptys open (the emulators' writes then reach it)."""
    import os
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        fds = {os.path.realpath(f"/proc/{proc.pid}/fd/{n}") for n in os.listdir(f"/proc/{proc.pid}/fd")}
        if all(e.port in fds for e in emus):
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("the gateway never opened the ptys")


def test_record_captures_every_byte_stops_cleanly_and_replays_aligned(devices, tmp_path):
    port = 7447   # not opened: record has no Zenoh
    cfg = tmp_path / "rec.toml"
    cfg.write_text(config(devices.imu.port, devices.ref.port, port))
    out = tmp_path / "field.mcap"
    proc = start(["record", "--config", str(cfg), "--out", str(out)])
    wait_open(proc, [devices.imu, devices.ref])
    devices.go()
    time.sleep(12.0)
    devices.halt()                   # every byte sent, then stop the recorder
    time.sleep(0.3)
    code, stdout, stderr = stop(proc, signal.SIGINT)
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["writer"]["dropped"] == 0 and summary["writer"]["errors"] == 0

    cap = read_capture(out)
    assert not cap.truncated                          # closed with summary and footer
    assert cap.config_toml == cfg.read_text()
    assert {d.driver for d in cap.devices.values()} == {"stim300", "octans-nmea"}
    got = {"imu": b"", "octans": b""}
    for rec in cap.records():
        got[rec.device] += rec.payload
    sent_imu = devices.imu.sent_frames
    assert sent_imu > 2000 and devices.imu.overflow_bytes == 0
    assert len(got["imu"]) == sent_imu * STIM300_BYTES   # nothing lost between pty and disk
    assert got["octans"].count(b"$PHTRO") == devices.ref.sent_frames

    jsonl = tmp_path / "replay.jsonl"
    r = replay(out, "--output", str(jsonl))
    assert r["records"] == sum(1 for _ in cap.records()) and not r["truncated"]
    st = [json.loads(x)["payload"] for x in jsonl.read_text().splitlines()
          if json.loads(x)["key"] == "rec/gw/align/state"][-1]
    assert st["phase"] in ("fine", "aligned")          # coarse_s = 10 s is over after 12 s
    t_sim = (st["imu_time_ns"] - devices.t0_ns) / 1e9
    truth = devices.sim.truth(t_sim)
    # the arrival-based timeline sits within a few ms of the simulated time; the rocking
    # moves roll/pitch by < 0.05 deg in 5 ms, and the fine filter is far better than 0.2 deg
    for name in ("roll", "pitch"):
        err = st[f"{name}_deg"] - float(truth[f"{name}_deg"][0])
        assert abs(err) < 0.2, (name, err, st["sigma_deg"])


def test_run_with_record_and_replay_publish_the_same_alignment(devices, tmp_path, port):
    cfg = tmp_path / "run.toml"
    out = tmp_path / "run.mcap"
    cfg.write_text(config(devices.imu.port, devices.ref.port, port,
                          extra=f'[record]\npath = "{out}"\nrotate_s = 600\n'))
    proc = start(["run", "--config", str(cfg)])
    wait_open(proc, [devices.imu, devices.ref])
    devices.go()
    time.sleep(15.0)
    devices.halt()
    time.sleep(0.3)
    code, _, stderr = stop(proc)
    assert code == 0, stderr
    paths = rotated_paths(out)
    assert [p.name for p in paths] == ["run.0000.mcap"]      # rotate_s set: rotated names
    cap = read_capture(paths[0])
    assert not cap.truncated
    live = [m.payload for m in cap.json_messages("out/rec/gw/align/state")
            if m.payload["imu_time_ns"] is not None]
    assert len(live) > 100

    jsonl = tmp_path / "replay.jsonl"
    replay(paths[0], "--output", str(jsonl))
    replayed = [json.loads(x)["payload"] for x in jsonl.read_text().splitlines()
                if json.loads(x)["key"] == "rec/gw/align/state"]
    replayed = [s for s in replayed if s["imu_time_ns"] is not None]
    assert replayed[-1]["phase"] == live[-1]["phase"] == "fine"
    # live and replay emit their 10 Hz states one IMU sample apart at times (live batches the
    # engine queue), but the engine's results depend only on the data: the replay states,
    # interpolated linearly to a live state's IMU time, must match it. Linear interpolation
    # over 0.1 s of the rocking motion errs by < 3e-4 deg (measured 2e-4); 2e-3 deg allows
    # for that and is still 100x below what a single lost or re-stamped sample would change.
    times = [s["imu_time_ns"] for s in replayed]
    compared = 0
    for a in live:
        i = bisect.bisect_left(times, a["imu_time_ns"])
        if i == 0 or i == len(times):
            continue
        b0, b1 = replayed[i - 1], replayed[i]
        assert a["phase"] in (b0["phase"], b1["phase"])
        if not (a["phase"] == b0["phase"] == b1["phase"] == "fine"):
            continue
        if b0["sigma_deg"] != b1["sigma_deg"]:
            # A filter step (every 2 s of data; its sigma changes only there) falls between the
            # two replay states: the estimate jumps there, and a linear interpolation across
            # the jump says nothing about the live state.
            continue
        w = (a["imu_time_ns"] - times[i - 1]) / (times[i] - times[i - 1])
        for k in ("roll_deg", "pitch_deg", "heading_true_deg"):
            step = (b1[k] - b0[k] + 180) % 360 - 180
            err = (b0[k] + w * step - a[k] + 180) % 360 - 180
            assert abs(err) < 2e-3, (k, err, a["elapsed_s"])
        for k in ("roll", "pitch", "heading"):
            assert a["sigma_deg"][k] == pytest.approx(b0["sigma_deg"][k], rel=0.02)
        compared += 1
    assert compared >= 10


def test_record_rotates_by_time_and_the_pieces_replay_as_one(devices, tmp_path):
    cfg = tmp_path / "rot.toml"
    cfg.write_text(config(devices.imu.port, devices.ref.port, 7447,
                          extra="[record]\nrotate_s = 1.0\nrotate_mb = 50\n"))
    out = tmp_path / "rot.mcap"
    proc = start(["record", "--config", str(cfg), "--out", str(out), "--duration", "3.6"])
    wait_open(proc, [devices.imu, devices.ref])
    devices.go()
    stdout, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 0, stderr
    sent = devices.imu.sent_frames
    pieces = rotated_paths(out)
    assert not out.exists() and len(pieces) in (3, 4), pieces     # a new file every second
    assert json.loads(stdout.strip().splitlines()[-1])["files"] == [str(p) for p in pieces]
    imu_bytes, last_t = 0, 0
    for i, piece in enumerate(pieces):
        cap = read_capture(piece)
        assert not cap.truncated and cap.metadata["file_index"] == str(i)
        assert cap.config_toml == cfg.read_text()         # each piece replays on its own
        for rec in cap.records():
            assert rec.log_time_ns >= last_t              # the pieces continue each other
            last_t = rec.log_time_ns
            imu_bytes += len(rec.payload) if rec.device == "imu" else 0
    # the emulator may still have been sending when --duration ended: what was read is whole
    assert sent > 500 and imu_bytes % STIM300_BYTES == 0 and sent - 40 <= imu_bytes // STIM300_BYTES <= sent
    r = replay(out)                                       # the base name: all pieces in order
    assert r["records"] == sum(sum(1 for _ in read_capture(p).records()) for p in pieces)
    assert r["engine"]["imu_samples"] == imu_bytes // STIM300_BYTES and not r["truncated"]


def test_record_configuration_errors_exit_2(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(config("/dev/null", "/dev/null", 7447, extra="[record]\nrotate_s = -1\n"))
    r = subprocess.run([sys.executable, "-m", "gateway", "record", "--config", str(cfg), "--out",
                        str(tmp_path / "x.mcap")], cwd=REPO, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and r.stderr.startswith("polar-gateway: record.rotate_s:"), r.stderr
    cfg.write_text(config("/dev/null", "/dev/null", 7447))
    r = subprocess.run([sys.executable, "-m", "gateway", "record", "--config", str(cfg)], cwd=REPO,
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "--out" in r.stderr and r.stderr.count("\n") == 1


def test_record_device_configuration_error_exits_2_and_leaves_no_file(tmp_path):
    """A CAN FD device on slcan fails when its link is built (gateway.transports): that check
    runs before the capture writer opens the output, so exit 2 leaves no file behind, also
    with [record] path and rotated names."""
    can_imu = f"""
[site]
latitude_deg = 43.1
longitude_deg = 5.9

[devices.imu]
role = "imu"
driver = "imu-can"
transport = "can"
port = "{tmp_path / 'ttyACM-none'}"
can_interface = "slcan"
rate_hz = 200
driver_options = {{ variant = "fd" }}

[zenoh]
prefix = "rec/gw"
"""
    cfg = tmp_path / "fd-slcan.toml"
    for extra, args in (("", ["--out", str(tmp_path / "x.mcap")]),
                        (f'[record]\npath = "{tmp_path / "y.mcap"}"\nrotate_s = 600\n', [])):
        cfg.write_text(can_imu + extra)
        r = subprocess.run([sys.executable, "-m", "gateway", "record", "--config", str(cfg), *args],
                           cwd=REPO, capture_output=True, text=True, timeout=20)
        assert r.returncode == 2, r.stderr
        assert r.stderr.startswith('polar-gateway: devices.imu.can_interface: "slcan" cannot open '
                                   'CAN FD'), r.stderr
        assert r.stderr.count("\n") == 1 and r.stdout == ""
        assert sorted(p.name for p in tmp_path.iterdir()) == ["fd-slcan.toml"]   # no capture
    # run: checked before its recorder or its Zenoh session opens
    cfg.write_text(can_imu + f'[record]\npath = "{tmp_path / "z.mcap"}"\n')
    r = subprocess.run([sys.executable, "-m", "gateway", "run", "--config", str(cfg)],
                       cwd=REPO, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "cannot open CAN FD" in r.stderr and r.stderr.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fd-slcan.toml"]

"""simulate -> capture -> replay: the same drivers, timesync and engine as live, deterministic."""
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from align.simulator import Scenario, Simulator
from gateway.simulate import T0_NS, simulate

REPO = Path(__file__).resolve().parents[2]


def cli(*args):
    return subprocess.run([sys.executable, "-m", "gateway", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="module")
def capture_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "sim.mcap"
    summary = simulate(str(path), duration_s=70.0, seed=4, coarse_s=20.0, fine_s=200.0)
    assert summary["imu_datagrams"] == 14000 and summary["reference_cycles"] == 700
    return path


def test_replay_aligns_against_the_simulators_truth_and_is_deterministic(capture_file, tmp_path):
    outs = []
    for i in range(2):
        out = tmp_path / f"out{i}.jsonl"
        r = cli("replay", str(capture_file), "--output", str(out))
        assert r.returncode == 0, r.stderr
        outs.append(out.read_bytes())
    lines = [json.loads(x) for x in outs[0].splitlines()]
    # same capture, byte-identical output: every time in every payload (health included)
    # comes from the data timeline, none from the wall clock
    assert outs[0] == outs[1] and len(outs[0].splitlines()) > 14000
    keys = {x["key"] for x in lines}
    assert keys == {"uuv/uuv1/align/state", "uuv/uuv1/align/result", "uuv/uuv1/health",
                    "uuv/uuv1/sensors/imu", "uuv/uuv1/sensors/octans"}
    results = [x["payload"] for x in lines if x["key"].endswith("align/result")]
    assert len(results) == 1 and results[0]["phase"] == "aligned"
    states = [x["payload"] for x in lines if x["key"].endswith("align/state")]
    assert 600 <= len(states) <= 720                       # 10 Hz of data time over 70 s
    r = results[0]
    truth = Simulator(Scenario(), seed=4).truth((r["imu_time_ns"] - T0_NS) / 1e9)
    for name, sig in (("roll", "roll"), ("pitch", "pitch"), ("heading_true", "heading")):
        err = (r[f"{name}_deg"] - float(truth[f"{name}_deg"][0]) + 180) % 360 - 180
        assert abs(err) < max(0.02, 4 * r["sigma_deg"][sig]), (name, err, r["sigma_deg"])
    health = [x["payload"] for x in lines if x["key"].endswith("health")][-1]
    ts = health["devices"]["imu"]["timesync"]
    assert ts["missing_samples"] == 0 and ts["clock_jumps"] == 0
    summary = json.loads(r_last_line(cli("replay", str(capture_file))))
    assert summary["records"] == 14700 and summary["phase"] == "aligned"


def r_last_line(r):
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


def test_replay_bad_arguments_exit_2(capture_file, tmp_path):
    r = cli("replay", str(capture_file), "--speed", "0")
    assert r.returncode == 2 and r.stderr.startswith("polar-gateway: --speed:")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    r = cli("replay", str(junk))
    assert r.returncode == 2 and "not a readable capture" in r.stderr and r.stderr.count("\n") == 1


# ---------------------------------------------------------------- evidence of issue 4

STATE_TYPES = {"phase": str, "method": str, "imu_time_ns": (int, type(None)), "elapsed_s": (int, float),
               "lat_deg": float, "lon_deg": float, "grid_angle_deg": float,
               "q_b_to_G": (list, type(None)), "q_b_to_e": (list, type(None)),
               "roll_deg": (float, type(None)), "pitch_deg": (float, type(None)),
               "heading_grid_deg": (float, type(None)), "heading_true_deg": (float, type(None)),
               "sigma_deg": dict, "gyro_bias_dph": (list, type(None)),
               "accel_bias_ug": (list, type(None)), "converged": bool}


@pytest.fixture(scope="module")
def full_replay(capture_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "full.jsonl"
    r = cli("replay", str(capture_file), "--output", str(out))
    assert r.returncode == 0, r.stderr
    return out.read_bytes()


def test_jsonl_follows_the_schema_in_publication_order(full_replay):
    lines = [json.loads(x) for x in full_replay.splitlines()]
    assert all(list(x) == ["key", "payload"] and isinstance(x["payload"], dict) for x in lines)
    states = [x["payload"] for x in lines if x["key"] == "uuv/uuv1/align/state"]
    for st in states:
        assert set(STATE_TYPES) <= set(st), set(STATE_TYPES) - set(st)
        for k, types in STATE_TYPES.items():
            assert isinstance(st[k], types), (k, st[k])
        assert set(st["sigma_deg"]) == {"roll", "pitch", "heading"}
    fine = [s for s in states if s["phase"] in ("fine", "aligned")]
    assert fine and all(len(s["q_b_to_G"]) == 4 and len(s["gyro_bias_dph"]) == 3 for s in fine)
    # publication order: each stream follows the data timeline; the result comes right after
    # the state it repeats
    t = [s["imu_time_ns"] for s in states if s["imu_time_ns"] is not None]
    assert t == sorted(t) and len(set(t)) == len(t)
    health = [x["payload"]["time_ns"] for x in lines if x["key"] == "uuv/uuv1/health"]
    assert health == sorted(health) and len(health) >= 70
    for dev in ("imu", "octans"):
        ts = [x["payload"]["t_ns"] for x in lines if x["key"] == f"uuv/uuv1/sensors/{dev}"]
        assert ts == sorted(ts)
    i = next(i for i, x in enumerate(lines) if x["key"] == "uuv/uuv1/align/result")
    assert lines[i - 1]["key"] == "uuv/uuv1/align/state" and lines[i - 1]["payload"] == lines[i]["payload"]


def test_simulated_capture_ends_aligned_close_to_its_truth_channel(capture_file, full_replay):
    from gateway.capture import read_capture
    cap = read_capture(capture_file)
    truth = {m.payload["t_host_ns"]: m.payload for m in cap.json_messages("truth")}
    assert len(truth) == 70
    # the truth channel is the simulator's truth at its time stamps
    sim = Simulator(Scenario(), seed=4)
    for t_ns, tr in list(truth.items())[::10]:
        q = sim.truth((t_ns - T0_NS) / 1e9)["q_b_to_e"][0]
        assert tr["q_b_to_e"] == pytest.approx(list(q), abs=1e-12)
    states = [json.loads(x)["payload"] for x in full_replay.splitlines() if b'/align/state"' in x[:40]]
    assert states[-1]["phase"] == "aligned"
    # states sit one IMU sample (5 ms) after the whole second of a truth sample (they follow
    # the data at 10 Hz from the first sample); compare each aligned state near a truth time
    # with that truth, allowing for the 5 ms of rocking in between (< 0.03 deg in this
    # scenario, from the truth's own rate over 5 ms) plus 4 sigma
    compared = 0
    for st in states:
        if st["phase"] != "aligned":
            continue
        t_truth = round((st["imu_time_ns"] - T0_NS) / 1e9) * 10**9 + T0_NS
        dt = abs(st["imu_time_ns"] - t_truth)
        if t_truth not in truth or dt > 6_000_000:
            continue
        q_est = st["q_b_to_e"]
        q_true = truth[t_truth]["q_b_to_e"]
        dot = abs(sum(a * b for a, b in zip(q_est, q_true)))
        err_deg = 2 * math.degrees(math.acos(min(1.0, dot)))
        moved = 2 * math.degrees(math.acos(min(1.0, abs(sum(a * b for a, b in zip(
            q_true, sim.truth((st["imu_time_ns"] - T0_NS) / 1e9)["q_b_to_e"][0]))))))
        sig = max(st["sigma_deg"].values())
        assert err_deg < moved + max(0.03, 4 * sig), (err_deg, moved, st["sigma_deg"])
        compared += 1
    assert compared >= 3


@pytest.mark.parametrize("fraction", [0.013, 0.37, 0.6180339, 0.9])
def test_a_capture_cut_at_any_byte_replays_up_to_the_cut(capture_file, full_replay, tmp_path, fraction):
    from gateway.capture import read_capture
    data = capture_file.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction) + 7])     # + 7: not on a nice boundary
    expected = sum(1 for _ in read_capture(cut).records())
    out = tmp_path / "cut.jsonl"
    r = cli("replay", str(cut), "--output", str(out))
    assert r.returncode == 0, r.stderr
    assert "truncated" in r.stderr and r.stderr.count("\n") == 1
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["truncated"] is True and summary["records"] == expected
    assert expected >= (14700 * fraction) - 3000    # at most a chunk or so (0.5 s) lost per cut
    # deterministic up to the cut: the states are those of the full replay, in the same
    # bytes, except the last one or two (the end of data flushes the parsers early)
    full = [x for x in full_replay.splitlines() if b'/align/state"' in x[:40]]
    part = [x for x in out.read_bytes().splitlines() if b'/align/state"' in x[:40]]
    if expected:
        assert len(part) >= 2 and part[:-2] == full[:len(part) - 2]


def test_real_stdbin_frames_replay_from_a_capture(tmp_path):
    from gateway.capture import CaptureWriter
    data = (REPO / "tests/data/ixblue-stdbin/log_STDBIN_V3.log").read_bytes()
    text = """[site]
latitude_deg = 48.9
longitude_deg = 2.06

[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "/dev/ttyUSB0"
baudrate = 921600
rate_hz = 200

[devices.octans]
role = "attitude_reference"
driver = "octans-stdbin"
transport = "serial"
port = "/dev/ttyUSB1"
baudrate = 115200
rate_hz = 10
"""
    path = tmp_path / "stdbin.mcap"
    t0 = 1_765_640_000_000_000_000
    with CaptureWriter(path, text) as w:
        # reads of 97 bytes (any size: frames straddle reads as on a real serial link)
        for i in range(0, len(data), 97):
            w.add_serial("octans", "octans-stdbin", data[i:i + 97], t0 + i * 10_000)
    out = tmp_path / "stdbin.jsonl"
    r = cli("replay", str(path), "--output", str(out))
    assert r.returncode == 0, r.stderr
    samples = [json.loads(x)["payload"] for x in out.read_text().splitlines()
               if json.loads(x)["key"] == "uuv/uuv1/sensors/octans"]
    # tests/data/PROVENANCE.md -> shared/testdata/README.md: 17 frames, counters 8..24; the
    # first: heading 0.0, roll 0.809, pitch -0.521 iXblue (+0.521 in our signs, bow up), the
    # quaternion as listed
    assert len(samples) == 17
    assert [s["extra"]["header"]["counter"] for s in samples] == list(range(8, 25))
    s = samples[0]
    assert s["heading_true_deg"] == 0.0
    assert s["roll_deg"] == pytest.approx(0.809, abs=1e-6)
    assert s["pitch_deg"] == pytest.approx(0.521, abs=1e-6)
    q = s["extra"]["attitude_quaternion"]
    assert (q["q0"], q["q1"], q["q2"], q["q3"]) == (
        0.9999646544456482, -0.00706720445305109, 0.00454969797283411, -0.00003185356399626471)
    assert s["extra"]["ins_user_status"]["status"] == 0x4C001102
    health = [json.loads(x)["payload"] for x in out.read_text().splitlines() if "/health" in x[:40]][-1]
    parser = health["devices"]["octans"]["parser"]
    assert parser["frames"] == 17 and parser["checksum_errors"] == 0


def test_speed_1_reproduces_the_captured_timing(tmp_path):
    path = tmp_path / "short.mcap"
    simulate(str(path), duration_s=5.0, seed=6, coarse_s=20.0)
    t0 = time.monotonic()
    r = cli("replay", str(path), "--speed", "1", "--output", str(tmp_path / "paced.jsonl"))
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    # pacing only waits: the output is the one of --speed max, byte for byte
    assert cli("replay", str(path), "--output", str(tmp_path / "max.jsonl")).returncode == 0
    assert (tmp_path / "paced.jsonl").read_bytes() == (tmp_path / "max.jsonl").read_bytes()
    late = json.loads(r.stdout.strip().splitlines()[-1])["lateness_ms"]
    assert late["n"] == 1050
    # target p99 <= 1 ms (measured 0.4-0.65 ms with the test suite running beside it); the
    # bound is 3x that for the shared 2-core machine, and still far below the 5 ms IMU period
    assert late["p99"] < 3.0, late
    assert 4.9 < wall < 5.0 + 3.0          # the records span 5 s; + interpreter start-up


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_can_logs_from_the_imu_can_encoder_replay_with_config(tmp_path, suffix):
    import can

    from drivers.imu_can import ImuCanEncoder
    # .asc keeps the start time to the millisecond, and python-can 4.6.1's ASCWriter writes
    # those milliseconds without zero padding (5 ms -> ".5", read back as 500 ms): start at
    # a time whose milliseconds have three digits
    epoch = 1_765_640_000.25
    sim = Simulator(Scenario(), 7)
    imu = sim.imu(0.0, 40.0)
    enc = ImuCanEncoder(200.0)
    path = tmp_path / f"imu{suffix}"
    frames = 0
    with can.Logger(path) as logger:
        for k in range(len(imu.t)):
            # the frames of a sample reach the host 0.2 ms after its interval ends
            for ident, data, fd in enc.encode(imu.dtheta_s[k], imu.dv_s[k], k):
                logger(can.Message(timestamp=epoch + float(imu.t[k]) + 0.0002, arbitration_id=ident,
                                   data=data, is_fd=fd, is_extended_id=ident > 0x7FF, channel="can0"))
                frames += 1
    cfg = tmp_path / "can.toml"
    cfg.write_text("""[site]
latitude_deg = 85.0
longitude_deg = 10.0

[devices.canimu]
role = "imu"
driver = "imu-can"
transport = "can"
port = "can0"
rate_hz = 200

[align]
coarse_s = 30
""")
    r = cli("replay", str(path))
    assert r.returncode == 2 and "--config" in r.stderr       # a CAN log names no devices
    out = tmp_path / "can.jsonl"
    r = cli("replay", str(path), "--config", str(cfg), "--output", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["records"] == frames and summary["engine"]["imu_samples"] == len(imu.t) == 8000
    assert summary["engine"]["imu_rejected"] == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    health = [x["payload"] for x in lines if x["key"].endswith("/health")][-1]
    assert health["devices"]["canimu"]["timesync"]["missing_samples"] == 0
    st = [x["payload"] for x in lines if x["key"].endswith("/align/state")][-1]
    assert st["phase"] == "fine"            # coarse over after 30 s (no reference: SINS only)
    # stamped at arrival (latency_s 0), a sample is 0.2 ms late: < 0.001 deg of rocking.
    # 30 s of coarse fit leave ~0.01 deg (measured 0.009 roll, 0.006 pitch, sigma 0.006);
    # a 10 s fit left 0.2 deg of sway residual, so 30 s it is
    truth = sim.truth(st["imu_time_ns"] / 1e9 - epoch)
    for name in ("roll", "pitch"):
        err = st[f"{name}_deg"] - float(truth[f"{name}_deg"][0])
        assert abs(err) < max(0.03, 4 * st["sigma_deg"][name]), (name, err, st["sigma_deg"])


def test_simulate_scenario_options_faults_are_counted_and_it_still_aligns(tmp_path):
    path = tmp_path / "faults.mcap"
    r = cli("simulate", "--out", str(path), "--duration", "70", "--seed", "4", "--coarse-s", "20",
            "--fine-s", "200", "--sea-state", "0.5", "--drop-prob", "0.01", "--garbage-prob", "0.01")
    assert r.returncode == 0, r.stderr
    faults = json.loads(r.stdout)["faults"]
    assert faults["dropped"] > 50 and faults["garbage_bursts"] > 50
    out = tmp_path / "faults.jsonl"
    assert cli("replay", str(path), "--output", str(out)).returncode == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    parser = [x["payload"] for x in lines if x["key"].endswith("/health")][-1]["devices"]["imu"]["parser"]
    # every injected fault is seen by the driver: each lost datagram a missing frame, each
    # garbage burst one resync with exactly its bytes discarded
    assert parser["missing_frames"] == faults["dropped"]
    assert parser["resyncs"] == faults["garbage_bursts"]
    assert parser["discarded_bytes"] == faults["garbage_bytes"]
    from gateway.capture import read_capture
    truth = {m.payload["t_host_ns"]: m.payload for m in read_capture(path).json_messages("truth")}
    result = [x["payload"] for x in lines if x["key"].endswith("/align/result")][0]
    assert result["phase"] == "aligned"
    # the scenario the capture was made from, at the result's exact time (its truth channel
    # agrees with it at the channel's times)
    from gateway.simulate import scenario
    sim = Simulator(scenario(sea_state=0.5), seed=4)
    t0 = next(iter(truth))
    assert truth[t0]["q_b_to_e"] == pytest.approx(list(sim.truth((t0 - T0_NS) / 1e9)["q_b_to_e"][0]), abs=1e-12)
    tr = sim.truth((result["imu_time_ns"] - T0_NS) / 1e9)
    for name, sig in (("roll", "roll"), ("pitch", "pitch"), ("heading_true", "heading")):
        err = (result[f"{name}_deg"] - float(tr[f"{name}_deg"][0]) + 180) % 360 - 180
        assert abs(err) < max(0.02, 4 * result["sigma_deg"][sig]), (name, err, result["sigma_deg"])
    assert "--sea-state" in cli("simulate", "--help").stdout
    bad = cli("simulate", "--out", str(tmp_path / "x.mcap"), "--drop-prob", "1.5")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1


def test_replay_publishes_over_zenoh_under_another_prefix(tmp_path, port, client):
    import subprocess as sp

    import zenoh

    from gateway.simulate import config_toml
    path = tmp_path / "z.mcap"
    simulate(str(path), duration_s=4.0, seed=8, coarse_s=20.0)
    cfg = tmp_path / "z.toml"        # the capture's own devices, a free loopback port
    cfg.write_text(config_toml(85.0, 10.0, 20.0, 480.0, Scenario().ref_latency_s)
                   + f'\n[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n')
    out = tmp_path / "z.jsonl"
    proc = sp.Popen([sys.executable, "-m", "gateway", "replay", str(path), "--config", str(cfg),
                     "--speed", "1", "--zenoh", "--prefix", "bench/replay", "--output", str(out)],
                    cwd=REPO, stdout=sp.PIPE, stderr=sp.PIPE, text=True)
    got = []
    try:
        end = time.monotonic() + 10.0
        while True:                  # the replay's session listens once it has started
            try:
                c = client(port)
                break
            except zenoh.ZError:
                assert time.monotonic() < end and proc.poll() is None
                time.sleep(0.1)
        sub = c.declare_subscriber("bench/replay/align/state", zenoh.handlers.RingChannel(10000))
        while proc.poll() is None:
            time.sleep(0.05)
        while (s := sub.try_recv()) is not None:
            got.append(json.loads(s.payload.to_bytes()))
        sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
        _, stderr = proc.communicate(timeout=10)
    assert proc.returncode == 0, stderr
    published = [json.loads(x)["payload"] for x in out.read_text().splitlines()
                 if json.loads(x)["key"] == "bench/replay/align/state"]
    # the subscriber joined during the 4 s of paced replay: it saw a tail of what the JSONL
    # lists, in the same order and with the same payloads
    assert len(got) >= 10 and got == published[len(published) - len(got):]

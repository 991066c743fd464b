"""simulate --imu / --reference / --can-fd / --imu-rate-hz: every device format gives a capture
that `replay` runs with nothing but the capture, and the engine aligns on it."""
import io
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from align.simulator import Simulator
from gateway.capture import read_capture
from gateway.cli import main as cli_main
from gateway.replay import replay
from gateway.simulate import T0_NS, scenario, simulate

REPO = Path(__file__).resolve().parents[2]
SHORT = {"duration_s": 30.0, "coarse_s": 20.0, "fine_s": 60.0}
IMU_CHANNEL = {"stim300": "polar.raw.serial", "kvh1750": "polar.raw.serial", "imu-can": "polar.raw.can"}


def cli(*args):
    return subprocess.run([sys.executable, "-m", "gateway", *args], check=False, cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def replayed(path):
    """In-process replay: (summary, JSONL lines, last health)."""
    buf = io.StringIO()
    summary = replay(str(path), out=buf)
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    health = [x["payload"] for x in lines if x["key"].endswith("/health")][-1]
    return summary, lines, health


def assert_close_to_truth(path, state, seed, **scenario_kw):
    """The truth channel is the scenario's truth; the final state's roll and pitch are within
    max(0.03 deg, 4 sigma) of it at the state's IMU time."""
    sim = Simulator(scenario(**scenario_kw), seed)
    truth = {m.payload["t_host_ns"]: m.payload for m in read_capture(path).json_messages("truth")}
    for t_ns in list(truth)[::7]:
        q = sim.truth((t_ns - T0_NS) / 1e9)["q_b_to_e"][0]
        assert truth[t_ns]["q_b_to_e"] == pytest.approx(list(q), abs=1e-12)
    assert abs(state["imu_time_ns"] - max(truth)) < 10_000_000      # the state is at the end
    tr = sim.truth((state["imu_time_ns"] - T0_NS) / 1e9)
    for name in ("roll", "pitch"):
        err = state[f"{name}_deg"] - float(tr[f"{name}_deg"][0])
        assert abs(err) < max(0.03, 4 * state["sigma_deg"][name]), (name, err, state["sigma_deg"])


CASES = [  # imu, reference, can_fd, imu_rate_hz
    ("stim300", "octans-nmea", False, None),
    ("kvh1750", "octans-nmea", False, None),
    ("imu-can", "octans-nmea", False, None),
    ("imu-can", "octans-nmea", True, None),
    ("stim300", "octans-stdbin", False, None),
    ("kvh1750", "none", False, None),
    ("imu-can", "octans-stdbin", False, None),
    ("kvh1750", "octans-stdbin", False, 1000.0),
]


@pytest.mark.parametrize("imu,reference,can_fd,rate", CASES,
                         ids=[f"{i}{'-fd' if fd else ''}-{r}{f'-{x:g}Hz' if x else ''}" for i, r, fd, x in CASES])
def test_every_format_replays_from_the_capture_alone_and_aligns(tmp_path, imu, reference, can_fd, rate):
    path = tmp_path / "sim.mcap"
    kw = dict(SHORT, duration_s=25.0, coarse_s=15.0) if rate else SHORT
    sim = simulate(str(path), seed=2, imu=imu, reference=reference, can_fd=can_fd, imu_rate_hz=rate, **kw)
    rate_hz = rate or 200.0
    n = int(kw["duration_s"] * rate_hz)
    assert sim["imu_samples"] == n and sim["imu_samples_lost"] == 0 and sim["imu_rate_hz"] == rate_hz
    assert sim["reference_cycles"] == (0 if reference == "none" else int(kw["duration_s"] * 10))
    assert sim["imu_datagrams"] == (4 * n if imu == "imu-can" and not can_fd else n)

    # the capture: its channels and the configuration a real installation would have
    cap = read_capture(path)
    cfg = tomllib.loads(cap.config_toml)
    dev = cfg["devices"]["imu"]
    assert cap.topics["raw/imu"] == IMU_CHANNEL[imu] and cap.devices["imu"].driver == imu
    assert (dev["driver"], dev["rate_hz"], dev["latency_s"]) == (imu, rate_hz, sim["imu_latency_s"])
    if imu == "imu-can":
        assert dev["transport"] == "can" and "baudrate" not in dev and dev["can_bitrate"] == 500000
        assert dev["driver_options"] == {"variant": "fd" if can_fd else "classic"}
    else:
        assert (dev["transport"], dev["baudrate"]) == ("serial", 921600)
        assert dev.get("datagram") == (0x93 if imu == "stim300" else None)
    if reference == "none":
        assert set(cfg["devices"]) == {"imu"} and "raw/octans" not in cap.topics
    else:
        ref_dev = cfg["devices"]["octans"]
        assert (ref_dev["driver"], ref_dev["transport"], ref_dev["baudrate"], ref_dev["rate_hz"]) == \
            (reference, "serial", 115200, 10)
        assert ref_dev["latency_s"] == sim["reference_latency_s"]
        assert cap.topics["raw/octans"] == "polar.raw.serial"
    assert_arrivals_follow_the_links(cap, imu, can_fd, rate_hz, dev["latency_s"], reference,
                                     cfg["devices"].get("octans", {}).get("latency_s"))

    # replayed with nothing but the capture
    rep, _, health = replayed(path)
    assert rep["records"] == sim["imu_datagrams"] + sim["reference_cycles"] and not rep["truncated"]
    eng = rep["engine"]
    assert eng["imu_samples"] == n and eng["imu_rejected"] == 0 and eng["imu_out_of_order"] == 0
    assert eng["restarts"] == 0
    p = health["devices"]["imu"]["parser"]
    assert p["samples"] == n and p["checksum_errors"] == 0 and p["framing_errors"] == 0
    assert p.get("missing_frames", 0) == 0 and p.get("unknown_ids", 0) == 0
    ts = health["devices"]["imu"]["timesync"]
    assert ts["missing_samples"] == 0 and ts["clock_jumps"] == 0
    if reference == "none":
        assert set(health["devices"]) == {"imu"} and eng["ref_samples"] == 0
    else:
        rp = health["devices"]["octans"]["parser"]
        assert rp["checksum_errors"] == 0 and rp["framing_errors"] == 0 and rp["samples"] == sim["reference_cycles"]
        assert eng["ref_samples"] == sim["reference_cycles"] and eng["ref_rejected"] == 0
        assert eng["ref_used"] > 50          # the fine phase used the reference
    state = rep["state"]
    assert state["phase"] == "fine"          # coarse over, fine under way (fine_s > duration)
    assert_close_to_truth(path, state, 2, imu_rate_hz=rate)


def assert_arrivals_follow_the_links(cap, imu, can_fd, rate_hz, latency_s, reference, ref_latency_s):
    """Each record arrives its transmission time (the configured latency) after its sample's
    time, plus a jitter of ~150 us mean; the configured latency is what the link takes."""
    recs = list(cap.records())
    imu_t = np.array([r.log_time_ns for r in recs if r.device == "imu"], np.int64)
    if imu == "imu-can" and not can_fd:
        ids = [r.payload.arbitration_id for r in recs if r.device == "imu"]
        assert ids[:8] == [0x101, 0x102, 0x103, 0x104] * 2 and np.all(np.diff(imu_t) >= 0)
        imu_t = imu_t[3::4]                     # a sample is there when its last frame is
        assert 4 * 111 / 500e3 <= latency_s <= 4 * 135 / 500e3     # 4 frames, 0-24 stuff bits
    elif imu == "imu-can":
        assert 0.33e-3 <= latency_s <= 0.41e-3   # 60 us arbitration + ~290 us data phase at 2 Mbit/s
    else:
        frame = 38 if imu == "stim300" else 36
        assert latency_s == pytest.approx(frame * 10 / 921600, abs=5e-6)
    k = np.arange(1, len(imu_t) + 1)
    delay = (imu_t - T0_NS - np.round(k * 1e9 / rate_hz)) / 1e9
    assert abs(delay.min() - latency_s) < (30e-6 if imu == "imu-can" else 2e-6), delay.min()
    assert 60e-6 < np.median(delay) - latency_s < 300e-6        # + the exponential jitter
    if reference == "octans-stdbin":
        frames = [r.payload for r in recs if r.device == "octans"]
        assert {len(f) for f in frames} == {73} and frames[0][:3] == b"IX\x03"
        assert ref_latency_s == pytest.approx(0.010 + 73 * 10 / 115200, abs=5e-6)
    if reference != "none":
        ref_t = np.array([r.log_time_ns for r in recs if r.device == "octans"], np.int64)
        ref_delay = (ref_t - T0_NS - np.arange(1, len(ref_t) + 1) * 100_000_000) / 1e9
        assert 0 <= ref_delay.min() - ref_latency_s < 20e-6


def test_cli_simulates_and_replays_a_can_imu_with_stdbin_the_same_as_in_process(tmp_path):
    path = tmp_path / "cli.mcap"
    r = cli("simulate", "--out", str(path), "--duration", "20", "--coarse-s", "15", "--fine-s", "60",
            "--seed", "5", "--imu", "imu-can", "--reference", "octans-stdbin")
    assert r.returncode == 0, r.stderr
    sim = json.loads(r.stdout)
    assert sim["imu"] == "imu-can" and sim["reference"] == "octans-stdbin" and sim["imu_samples"] == 4000
    same = tmp_path / "same.mcap"
    simulate(str(same), duration_s=20.0, coarse_s=15.0, fine_s=60.0, seed=5, imu="imu-can",
             reference="octans-stdbin")
    # the CLI is simulate(), deterministic (the writer thread's chunking follows the wall clock:
    # compare the contents, not the bytes)
    a, b = read_capture(path), read_capture(same)
    assert a.config_toml == b.config_toml and list(a.records()) == list(b.records())
    assert [m.payload for m in a.json_messages("truth")] == [m.payload for m in b.json_messages("truth")]
    out = tmp_path / "cli.jsonl"
    r = cli("replay", str(path), "--speed", "max", "--output", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["records"] == 16000 + 200 and summary["phase"] == "fine"
    assert summary["engine"]["imu_samples"] == 4000 and summary["engine"]["imu_rejected"] == 0
    assert summary["engine"]["ref_samples"] == 200 and summary["engine"]["ref_used"] > 30
    buf = io.StringIO()
    replay(str(path), out=buf)
    assert out.read_text() == buf.getvalue()              # CLI replay = in-process replay
    health = [json.loads(x)["payload"] for x in buf.getvalue().splitlines() if '/health"' in x[:40]][-1]
    for dev in ("imu", "octans"):
        p = health["devices"][dev]["parser"]
        assert p["checksum_errors"] == 0 and p["framing_errors"] == 0, (dev, p)


def test_kvh1750_link_faults_are_counted_and_it_still_aligns(tmp_path):
    path = tmp_path / "kvh.mcap"
    sim = simulate(str(path), seed=3, imu="kvh1750", reference="octans-stdbin", drop_prob=0.01,
                   garbage_prob=0.01, **SHORT)
    f = sim["faults"]
    assert f["dropped"] > 25 and f["garbage_bursts"] > 25 and sim["imu_samples_lost"] == f["dropped"]
    rep, _, health = replayed(path)
    p = health["devices"]["imu"]["parser"]
    # each lost frame a missing frame, each garbage burst one resync with exactly its bytes discarded
    assert p["missing_frames"] == f["dropped"]
    assert p["resyncs"] == f["garbage_bursts"] and p["discarded_bytes"] == f["garbage_bytes"]
    assert p["checksum_errors"] == 0
    assert rep["engine"]["imu_samples"] == sim["imu_samples"] - f["dropped"] == p["samples"]
    assert rep["engine"]["imu_rejected"] == 0
    assert_close_to_truth(path, rep["state"], 3)


def test_can_imu_faults_lost_frames_and_unknown_id_frames_are_counted(tmp_path, capsys):
    path = tmp_path / "can.mcap"
    code = cli_main(["simulate", "--out", str(path), "--duration", "30", "--coarse-s", "20",
                     "--fine-s", "60", "--seed", "3", "--imu", "imu-can", "--drop-prob", "0.01",
                     "--garbage-prob", "0.01"])
    assert code == 0
    sim = json.loads(capsys.readouterr().out)
    f = sim["faults"]
    assert f["frames"] == 4 * 6000 and f["dropped"] > 100 and f["garbage_bursts"] > 100
    # a sample is lost when any of its four frames is; each garbage burst is one frame
    assert f["dropped"] >= sim["imu_samples_lost"] > 0.9 * f["dropped"]
    assert sim["imu_datagrams"] == 4 * 6000 - f["dropped"] + f["garbage_bursts"]
    rep, _, health = replayed(path)
    p = health["devices"]["imu"]["parser"]
    assert p["messages"] == sim["imu_datagrams"] and p["unknown_ids"] == f["garbage_bursts"]
    assert p["missing_frames"] == sim["imu_samples_lost"]
    assert p["framing_errors"] == 0 and p["decode_errors"] == 0 and p["error_frames"] == 0
    assert rep["engine"]["imu_samples"] == 6000 - sim["imu_samples_lost"] == p["samples"]
    assert rep["engine"]["imu_rejected"] == 0
    assert_close_to_truth(path, rep["state"], 3)


@pytest.mark.parametrize("args,option", [
    (["--imu", "adis16488"], "--imu"),
    (["--reference", "phins"], "--reference"),
    (["--can-fd"], "--can-fd"),                                       # stim300 is not on CAN
    (["--imu-rate-hz", "0"], "--imu-rate-hz"),
    (["--imu-rate-hz", "fast"], "--imu-rate-hz"),
    (["--imu", "imu-can", "--imu-rate-hz", "1000"], "--imu-rate-hz"),    # > 500 kbit/s classic
    (["--imu", "kvh1750", "--imu-rate-hz", "3000"], "--imu-rate-hz"),    # > 921600 baud
])
def test_bad_device_options_exit_2_with_one_line_naming_the_option(tmp_path, capsys, args, option):
    out = tmp_path / "x.mcap"
    assert cli_main(["simulate", "--out", str(out), "--duration", "2", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and option in err and "Traceback" not in err, err
    assert not out.exists()


def test_device_options_in_help_and_usage_errors_from_the_command(tmp_path):
    help_text = cli("simulate", "--help").stdout
    for option in ("--imu", "--reference", "--can-fd", "--imu-rate-hz", "kvh1750", "octans-stdbin"):
        assert option in help_text
    r = cli("simulate", "--out", str(tmp_path / "x.mcap"), "--imu", "kvh1750", "--can-fd")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--can-fd" in r.stderr
    # the CAN FD variant carries 1000 Hz where classic CAN cannot: accepted
    assert cli_main(["simulate", "--out", str(tmp_path / "fd.mcap"), "--duration", "1", "--imu", "imu-can",
                     "--can-fd", "--imu-rate-hz", "1000", "--reference", "none"]) == 0
    assert read_capture(tmp_path / "fd.mcap").topics["raw/imu"] == "polar.raw.can"
    with pytest.raises(ValueError, match="--reference"):
        simulate(str(tmp_path / "y.mcap"), duration_s=1.0, reference="gyro")


def test_can_bus_timing_crc_and_stuffing():
    """The CAN frame times come from the real bit stream: CRC-15/CAN (check value of
    "123456789": 0x059E) and bit stuffing checked against a plain bit-by-bit reference."""
    from gateway.simulate import _bits, _crc15, _stuff_bits, can_frame_times
    bits = np.unpackbits(np.frombuffer(b"123456789", np.uint8))[None, :]
    assert int(_crc15(bits)[0]) == 0x059E

    def reference_stuffing(row):
        count, last, run = 0, None, 0
        for b in row:
            run = run + 1 if b == last else 1
            last = b
            if run == 5:
                count, last, run = count + 1, 1 - b, 1
        return count

    rng = np.random.default_rng(1)
    rows = rng.integers(0, 2, (200, 98)).astype(np.uint8)
    rows[:50, 20:60] = 0                                   # long runs, as the sign bits of small increments
    _, counted = _stuff_bits(rows, 0)
    assert counted.tolist() == [reference_stuffing(r) for r in rows]
    # a classic 8-byte frame: 111 bits unstuffed (+ stuff bits) at 500 kbit/s
    t = can_frame_times([0x101, 0x7FF], [bytes(8), b"\x55" * 8], fd=False)
    head = np.hstack([np.zeros((1, 1), np.uint8), _bits(np.array([0x101]), 11), np.zeros((1, 3), np.uint8),
                      _bits(np.array([8]), 4), np.zeros((1, 64), np.uint8)])
    full = np.hstack([head, _bits(_crc15(head), 15)])
    assert t[0] == pytest.approx((111 + reference_stuffing(full[0])) / 500e3)
    assert 111 / 500e3 <= t[1] < t[0]                    # 0x55 data: alternating bits, few stuff bits


def test_the_same_seed_gives_the_same_file_bytes(tmp_path):
    """Chunks close by size only, never on the writer's wall-clock timer."""
    from gateway.simulate import simulate
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for path in (a, b):
        simulate(str(path), duration_s=20.0, seed=12, drop_prob=0.01)
    assert a.read_bytes() == b.read_bytes() and a.stat().st_size > 100_000
    simulate(str(b), duration_s=20.0, seed=13, drop_prob=0.01)
    assert a.read_bytes() != b.read_bytes()

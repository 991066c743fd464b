"""Block replay (`replay --speed max`) against the record-by-record replay it stands for.

Both run in this process on the same capture; every JSONL line must match: same keys, same
order, every payload value equal except the attitude of the states, equal to 1e-9 deg (the
block path propagates the attitude with one vectorised scan; measured ~1e-12 deg).
"""
import io
import json
import re

import pytest

from align.simulator import Scenario, Simulator
from gateway import capture
from gateway.replay import replay
from gateway.simulate import simulate

ATTITUDE = {"q_b_to_G", "q_b_to_e", "roll_deg", "pitch_deg", "heading_grid_deg", "heading_true_deg"}


def _both(path, cfg=None):
    """(summary, lines) of the record-by-record replay and of the block replay."""
    out = {}
    for paced in (True, False):
        buf = io.StringIO()
        summary = replay(str(path), cfg, out=buf, paced_only=paced)
        out[paced] = summary, buf.getvalue().splitlines()
    return out[True], out[False]


def _close(a, b, key=""):
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_close(a[k], b[k], k) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_close(x, y, key) for x, y in zip(a, b))
    if key in ATTITUDE and isinstance(a, float) and isinstance(b, float):
        d = a - b
        if key.startswith("heading"):
            d = (d + 180.0) % 360.0 - 180.0
        return abs(d) < 1e-9
    return a == b and type(a) is type(b)


def _assert_equivalent(ref, ours):
    (s_ref, lines_ref), (s_ours, lines_ours) = ref, ours
    assert len(lines_ours) == len(lines_ref)
    for i, (x, y) in enumerate(zip(lines_ref, lines_ours)):
        if x != y:
            jx, jy = json.loads(x), json.loads(y)
            assert jx["key"] == jy["key"], (i, jx["key"], jy["key"])
            assert jx["key"].endswith("/align/state") or jx["key"].endswith("/align/result"), (i, x, y)
            assert _close(jx, jy), (i, x, y)
    for key in ("records", "publications", "engine", "truncated"):
        assert s_ours[key] == s_ref[key], key
    assert _close(s_ours["state"], s_ref["state"])
    return [json.loads(x) for x in lines_ours]


@pytest.fixture(scope="module")
def through_fine(tmp_path_factory):
    path = tmp_path_factory.mktemp("blocks") / "fine.mcap"
    simulate(str(path), duration_s=100.0, seed=4, coarse_s=20.0, fine_s=60.0)
    return path


def test_block_replay_equals_the_record_by_record_replay_through_every_phase(through_fine):
    lines = _assert_equivalent(*_both(through_fine))
    phases = [x["payload"]["phase"] for x in lines if x["key"].endswith("/align/state")]
    assert {"coarse", "fine", "aligned"} <= set(phases)
    assert sum(x["key"].endswith("/align/result") for x in lines) == 1
    kinds = {x["key"].rsplit("/", 1)[-1] for x in lines}
    assert {"state", "result", "health", "imu", "octans"} <= kinds


def test_two_block_replays_are_byte_identical(through_fine):
    runs = []
    for _ in range(2):
        buf = io.StringIO()
        replay(str(through_fine), out=buf)
        runs.append(buf.getvalue())
    assert runs[0] == runs[1] and len(runs[0]) > 1000


def test_without_output_the_summary_is_the_same(through_fine):
    ref = replay(str(through_fine), paced_only=True)
    ours = replay(str(through_fine))
    assert ours["publications"] == ref["publications"] and ours["engine"] == ref["engine"]
    assert ours["result"]["phase"] == "aligned" and _close(ours["result"], ref["result"])


def test_link_faults_and_sea_state_give_the_same_lines(tmp_path):
    path = tmp_path / "faults.mcap"
    simulate(str(path), duration_s=40.0, seed=8, coarse_s=20.0, fine_s=60.0, sea_state=1.7,
             drop_prob=0.02, garbage_prob=0.02)
    lines = _assert_equivalent(*_both(path))
    health = [x["payload"] for x in lines if x["key"].endswith("/health")][-1]
    parser = health["devices"]["imu"]["parser"]
    assert parser["missing_frames"] > 0 and parser["resyncs"] > 0


def test_other_rates_decimated_sensors_and_a_clock_jump_give_the_same_lines(tmp_path):
    """An arrival-time jump of +0.3 s halfway re-anchors the IMU timeline: the alignment
    restarts (Pipeline._check_epoch), in the block path at the same sample."""
    src = tmp_path / "src.mcap"
    simulate(str(src), duration_s=40.0, seed=9, coarse_s=15.0, fine_s=60.0)
    cap = capture.read_capture(src)
    cfg_text = cap.config_toml + "\n[publish]\nstate_rate_hz = 7\nhealth_rate_hz = 3\n"
    cfg_text = re.sub(r'(\[devices\.imu\]\n)', r'\1publish_every = 3\n', cfg_text)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(cfg_text)
    records = list(cap.records())
    t_mid = records[len(records) // 2].log_time_ns
    path = tmp_path / "jump.mcap"
    with capture.CaptureWriter(path, config_toml=cfg_text) as w:
        for rec in records:
            t = rec.log_time_ns + (300_000_000 if rec.log_time_ns >= t_mid and rec.device == "imu" else 0)
            w.add_serial(rec.device, rec.driver, rec.payload, t)
    ref, ours = _both(path, str(cfg))
    lines = _assert_equivalent(ref, ours)
    assert ours[0]["engine"]["restarts"] >= 1
    health = [x["payload"] for x in lines if x["key"].endswith("/health")][-1]
    assert health["devices"]["imu"]["timesync"]["epoch"] >= 1
    sensors = sum(x["key"].endswith("/sensors/imu") for x in lines)
    assert sensors == health["devices"]["imu"]["samples"]["published"] > 0


def test_a_per_read_imu_driver_gives_the_same_lines(tmp_path):
    """An IMU without a located bulk decode (imu-can) goes read by read inside the blocks."""
    from drivers.imu_can import ImuCanEncoder
    sim = Simulator(Scenario(), 5)
    imu = sim.imu(0.0, 25.0)
    enc = ImuCanEncoder(200.0)
    cfg_text = """[site]
latitude_deg = 85.0
longitude_deg = 10.0

[devices.canimu]
role = "imu"
driver = "imu-can"
transport = "can"
port = "can0"
rate_hz = 200

[align]
coarse_s = 15
"""
    path = tmp_path / "can.mcap"
    t0 = 1_800_000_000_000_000_000
    with capture.CaptureWriter(path, config_toml=cfg_text) as w:
        for k in range(len(imu.t)):
            for ident, data, fd in enc.encode(imu.dtheta_s[k], imu.dv_s[k], k):
                w.add_can("canimu", "imu-can", ident, data, t0 + int(imu.t[k] * 1e9) + 200_000,
                          extended=ident > 0x7FF, fd=fd)
    ref, ours = _both(path)
    lines = _assert_equivalent(ref, ours)
    assert ours[0]["engine"]["imu_samples"] == len(imu.t)
    assert [x["payload"]["phase"] for x in lines if x["key"].endswith("/align/state")][-1] == "fine"


def test_imu_status_bits_and_odd_reads_give_the_same_lines(tmp_path):
    """Flagged datagrams (status bits: invalid samples, named flags) take the general sensor
    line path; reads of 2.5 datagrams split datagrams across reads."""
    from drivers.stim300 import Stim300Encoder
    sim = Simulator(Scenario(), 6)
    imu = sim.imu(0.0, 20.0)
    enc = Stim300Encoder(rate_hz=200.0, output="increment", accel_range_g=10, datagram=0x93)
    stream = b"".join(enc.encode_batch(imu.dtheta_s[k:k + 1], imu.dv_s[k:k + 1], counter0=k % 256,
                                       status=0x21 if k % 97 == 0 else 0) for k in range(len(imu.t)))
    cfg_text = """[site]
latitude_deg = 85.0
longitude_deg = 10.0

[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "/dev/ttyUSB0"
baudrate = 921600
rate_hz = 200
datagram = 0x93

[align]
coarse_s = 12
"""
    path = tmp_path / "flags.mcap"
    t0, read = 1_800_000_000_000_000_000, 95                  # 2.5 datagrams a read
    with capture.CaptureWriter(path, config_toml=cfg_text) as w:
        for i in range(0, len(stream), read):
            w.add_serial("imu", "stim300", stream[i:i + read], t0 + int((i + read) / 38 * 5e6))
    lines = _assert_equivalent(*_both(path))
    flagged = [x["payload"] for x in lines if x["key"].endswith("/sensors/imu") and x["payload"]["flags"]]
    assert len(flagged) == len(range(0, len(imu.t), 97)) and not any(p["valid"] for p in flagged)


def test_rotated_pieces_replay_as_one_stream_in_blocks(tmp_path):
    """Each piece is read as arrays and fed in turn; the blocks continue across pieces."""
    src = tmp_path / "src.mcap"
    simulate(str(src), duration_s=30.0, seed=10, coarse_s=12.0, fine_s=60.0)
    cap = capture.read_capture(src)
    base = tmp_path / "run.mcap"
    with capture.CaptureWriter(base, config_toml=cap.config_toml, rotate_bytes=40_000,
                               chunk_bytes=16 * 1024) as w:
        for rec in cap.records():
            w.add_serial(rec.device, rec.driver, rec.payload, rec.log_time_ns)
    pieces = capture.rotated_paths(base)
    assert len(pieces) >= 3
    ref, ours = _both(base)
    _assert_equivalent(ref, ours)
    assert ours[0]["records"] == sum(1 for _ in cap.records())

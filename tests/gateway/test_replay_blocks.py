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
    # without a consumer: an engine process per piece, its engine taken back after each
    quiet = replay(str(base))
    for key in ("records", "publications", "engine", "truncated"):
        assert quiet[key] == ref[0][key], key
    assert _close(quiet["state"], ref[0]["state"])


# ---------------------------------------------------------------- without a consumer
# No --output, no --zenoh: health is only counted, blocks run 5000 records, the engine runs in
# a forked process (BlockReplay.engine_process) and its states come back at the end.

def _quiet_both(path, cfg=None):
    return replay(str(path), cfg, paced_only=True), replay(str(path), cfg)


def _assert_same_summary(ref, ours):
    for key in ("records", "publications", "engine", "truncated"):
        assert ours[key] == ref[key], key
    assert _close(ours["state"], ref["state"]) and _close(ours["result"], ref["result"])


@pytest.mark.parametrize("engine_process", [True, False])
def test_without_a_consumer_faults_and_a_clock_jump_give_the_same_summary(tmp_path, monkeypatch,
                                                                         engine_process):
    from gateway.replay_blocks import BlockReplay
    monkeypatch.setattr(BlockReplay, "engine_process", engine_process)
    monkeypatch.setattr(BlockReplay, "quiet_block", 700)      # several long blocks in 40 s
    src = tmp_path / "src.mcap"
    simulate(str(src), duration_s=40.0, seed=8, coarse_s=15.0, fine_s=60.0, sea_state=1.7,
             drop_prob=0.02, garbage_prob=0.02)
    cap = capture.read_capture(src)
    records = list(cap.records())
    t_mid = records[len(records) // 2].log_time_ns
    path = tmp_path / "jump.mcap"
    with capture.CaptureWriter(path, config_toml=cap.config_toml) as w:
        for rec in records:
            t = rec.log_time_ns + (300_000_000 if rec.log_time_ns >= t_mid and rec.device == "imu" else 0)
            w.add_serial(rec.device, rec.driver, rec.payload, t)
    ref, ours = _quiet_both(path)
    _assert_same_summary(ref, ours)
    assert ours["engine"]["restarts"] >= 1 and ours["engine"]["imu_gaps_bridged"] > 0


def test_without_a_consumer_a_failing_engine_process_is_an_error_with_its_traceback(
        through_fine, monkeypatch):
    from align.engine import AlignmentEngine
    calls = []

    def broken(self, *args, **kw):
        calls.append(1)
        if len(calls) > 3:
            raise ValueError("engine broke on purpose")
        return original(self, *args, **kw)

    original = AlignmentEngine.add_block
    monkeypatch.setattr(AlignmentEngine, "add_block", broken)    # the fork inherits it
    with pytest.raises(RuntimeError, match="(?s)replay engine process failed.*engine broke on purpose"):
        replay(str(through_fine))
    assert calls == []          # it ran in the child, not here


def _marks_cases():
    """(period, clock, IMU times, last_of, state) of blocks as the replay builds them."""
    from hypothesis import strategies as st

    @st.composite
    def case(draw):
        n = draw(st.integers(0, 60))
        period = draw(st.sampled_from([0.1, 1 / 7, 0.05, 0.3]))
        t0 = draw(st.floats(0.0, 2e9, allow_nan=False))
        clock = sorted(t0 + draw(st.floats(0.0, 0.2)) * i for i in range(n))
        per = draw(st.lists(st.integers(0, 3), min_size=n, max_size=n))   # IMU samples a record
        m = sum(per)
        base = draw(st.integers(0, 2 ** 62))
        steps = draw(st.lists(st.integers(-3_000_000, 60_000_000), min_size=m, max_size=m))
        imu = [base]
        for d in steps:
            imu.append(imu[-1] + d)
        imu = imu[1:]
        last_of = list(itertools.accumulate(per))
        newest0 = draw(st.one_of(st.none(), st.integers(base - 10 ** 9, base + 10 ** 9)))
        last_imu = None if newest0 is None else draw(st.one_of(st.none(), st.just(newest0),
                                                               st.integers(newest0 - 10 ** 9, newest0)))
        last_s = draw(st.floats(t0 - 2.0, t0 + 0.5))
        return period, clock, imu, last_of, (newest0, last_imu, last_s)
    return case()


import itertools  # noqa: E402

from hypothesis import given, settings  # noqa: E402


@settings(max_examples=400, deadline=None)
@given(_marks_cases())
def test_state_marks_by_binary_search_equal_the_record_by_record_rule(case):
    import numpy as np

    from gateway.replay_blocks import _state_marks, _state_marks_sorted
    period, clock, imu, last_of, state = case
    ref = _state_marks(period, clock, imu, last_of, state)
    fast = _state_marks_sorted(period, np.array(clock, float), np.array(imu, np.int64),
                               np.array(last_of, np.int64), state)
    if fast is not None:
        assert fast == ref
    else:    # only when the newest IMU time goes back
        seen = [x for x in (imu[k - 1] if k else state[0] for k in last_of) if x is not None]
        assert any(b < a for a, b in zip(seen, seen[1:])) or (state[1] is not None and seen[0] < state[1])


def test_state_marks_by_binary_search_decline_records_out_of_time_order():
    import numpy as np

    from gateway.replay_blocks import _state_marks_sorted
    clock, imu, last_of = [0.0, 0.5, 0.3, 0.9], [10 ** 9, 2 * 10 ** 9, 3 * 10 ** 9], [1, 1, 2, 3]
    assert _state_marks_sorted(0.1, np.array(clock), np.array(imu), np.array(last_of),
                               (None, None, 0.0)) is None


def test_octans_reads_split_and_damaged_give_the_same_lines(tmp_path):
    """The OCTANS reads of a block go to feed_reads at once: reads cut inside a sentence (no
    quiet gap between the parts: no flush there), garbage and a flipped byte in some, and a
    long silence (a flush with nothing pending) give the paced replay's lines and summary."""
    import random
    src = tmp_path / "src.mcap"
    simulate(str(src), duration_s=30.0, seed=12, coarse_s=12.0, fine_s=60.0)
    cap = capture.read_capture(src)
    rng = random.Random(5)
    path = tmp_path / "octans.mcap"
    with capture.CaptureWriter(path, config_toml=cap.config_toml) as w:
        for k, rec in enumerate(cap.records()):
            data, t = rec.payload, rec.log_time_ns
            if rec.device != "octans":
                w.add_serial(rec.device, rec.driver, data, t)
                continue
            if k % 7 == 0:
                data = b"\x00garbage$GP" + data
            if k % 11 == 0:
                i = rng.randrange(len(data))
                data = data[:i] + bytes([data[i] ^ 0x20]) + data[i + 1:]
            if 150 <= k % 400 < 160:
                continue                                  # a silence of ~1 s
            cut = rng.randrange(1, len(data))
            w.add_serial(rec.device, rec.driver, data[:cut], t - 2_000_000)
            w.add_serial(rec.device, rec.driver, data[cut:], t)
    lines = _assert_equivalent(*_both(path))
    health = [x["payload"] for x in lines if x["key"].endswith("/health")][-1]
    parser = health["devices"]["octans"]["parser"]
    assert parser["checksum_errors"] > 0 and parser["resyncs"] > 0
    _assert_same_summary(*_quiet_both(path))

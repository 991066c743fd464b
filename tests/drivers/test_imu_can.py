"""IMU over CAN: shipped DBCs, assembly by counter, incomplete sets, units, virtual buses."""
import math

import can
import pytest

from drivers.framing import counters_balance
from drivers.imu_can import (DEFAULT_DBC, ImuCanEncoder, ImuCanParser, encode_raw_record)

DTHETA = (1.25e-5, -2.5e-5, 3.0e-6)
DV = (0.0123, -0.0045, 0.04903)


@pytest.mark.parametrize("variant", ["classic", "fd"])
def test_shipped_dbc_shape(variant):
    parser = ImuCanParser(variant=variant)
    lengths = sorted(m.length for m in parser.parts.values())
    assert lengths == ([8, 8, 8, 8] if variant == "classic" else [64])
    assert all(m.is_fd == (variant == "fd") for m in parser.parts.values())
    assert parser.counter_modulus == (256 if variant == "classic" else 65536)
    assert DEFAULT_DBC[variant].is_file()


@pytest.mark.parametrize("variant", ["classic", "fd"])
def test_virtual_bus_round_trip(variant):
    protocol = can.CanProtocol.CAN_FD if variant == "fd" else can.CanProtocol.CAN_20
    channel = f"imu-test-{variant}"
    enc, parser = ImuCanEncoder(200.0, variant=variant), ImuCanParser(200.0, variant=variant)
    with can.Bus(interface="virtual", channel=channel, protocol=protocol) as tx, \
            can.Bus(interface="virtual", channel=channel, protocol=protocol) as rx:
        for k in range(50):
            for msg in enc.encode_messages(DTHETA, DV, counter=k, status=0):
                tx.send(msg)
        samples = []
        while (msg := rx.recv(timeout=0.5)) is not None:
            samples += parser.feed_message(msg)
    assert len(samples) == 50
    lsb_angle = 1e-9 if variant == "classic" else 1e-10
    for s in samples:
        assert s.dtheta_s == pytest.approx(DTHETA, abs=lsb_angle)
        assert s.dv_s == pytest.approx(DV, abs=1e-8)
        assert s.valid and not s.converted_from_rate
        assert s.temperature_c == pytest.approx(25.0)
    assert [s.counter for s in samples] == list(range(50))
    assert samples[-1].t_sensor == pytest.approx(49 / 200.0)
    assert parser.counters["incomplete_sets"] == 0 and parser.counters["sequence_gaps"] == 0


def test_incomplete_sets_gaps_unknown_ids_and_duplicates():
    enc, parser = ImuCanEncoder(), ImuCanParser(max_pending=2)
    msgs = []
    for k in range(10):
        parts = enc.encode(DTHETA, DV, counter=k)
        if k == 3:
            parts = parts[:2]          # two parts lost: set 3 never completes
        if k == 6:
            parts = []                 # whole sample lost
        msgs += parts
    msgs.insert(5, (0x7FF, b"\x00" * 8, False, 0.0))     # unknown id
    msgs.insert(9, msgs[8])                              # duplicated part
    out = parser.feed_messages(msgs) + parser.flush()
    assert [s.counter for s in out] == [0, 1, 2, 4, 5, 7, 8, 9]
    c = parser.counters
    assert c["incomplete_sets"] == 1 and c["unknown_ids"] == 1 and c["duplicate_parts"] == 1
    assert c["sequence_gaps"] == 2 and c["missing_frames"] == 2


def test_interleaved_parts_assemble_by_counter():
    enc, parser = ImuCanEncoder(), ImuCanParser()
    a, b = enc.encode(DTHETA, DV, 1), enc.encode((0, 0, 0), (0, 0, 0), 2)
    # 2 completes first but waits for 1 (still open): both come out in counter order
    assert parser.feed_messages([a[0], b[0], a[1], b[1], b[2], b[3]]) == []
    out = parser.feed_messages([a[2], a[3]])
    assert [s.counter for s in out] == [1, 2]
    assert out[0].dtheta_s == pytest.approx(DTHETA, abs=1e-9)
    assert out[1].dtheta_s == (0.0, 0.0, 0.0)


def test_status_flags_invalidate():
    enc, parser = ImuCanEncoder(), ImuCanParser()
    s, = parser.feed_messages(enc.encode(DTHETA, DV, 0, status=0b1_0100_0000))
    assert set(s.flags) == {"startup", "temperature_warning"} and not s.valid
    s, = parser.feed_messages(enc.encode(DTHETA, DV, 1, status=1 << 8))
    assert s.flags == ("temperature_warning",) and s.valid


def test_rate_units_from_signal_map(tmp_path):
    dbc = tmp_path / "rates.dbc"
    dbc.write_text('''VERSION ""
NS_ :
BS_:
BU_: IMU
BO_ 50 Gyro: 8 IMU
 SG_ Seq : 0|8@1+ (1,0) [0|255] "" IMU
 SG_ Gx : 8|16@1- (0.01,0) [-327.68|327.67] "deg/s" IMU
 SG_ Gy : 24|16@1- (0.01,0) [-327.68|327.67] "deg/s" IMU
 SG_ Gz : 40|16@1- (0.01,0) [-327.68|327.67] "deg/s" IMU
BO_ 52 Acc: 8 IMU
 SG_ Seq : 0|8@1+ (1,0) [0|255] "" IMU
 SG_ Ax : 8|16@1- (0.001,0) [-32.768|32.767] "g" IMU
 SG_ Ay : 24|16@1- (0.001,0) [-32.768|32.767] "g" IMU
 SG_ Az : 40|16@1- (0.001,0) [-32.768|32.767] "g" IMU
''')
    smap = {"gyro": ["Gx", "Gy", "Gz"], "accel": ["Ax", "Ay", "Az"], "counter": "Seq"}
    parser = ImuCanParser(100.0, dbc=dbc, signal_map=smap)
    gyro = parser.db.get_message_by_name("Gyro").encode({"Seq": 4, "Gx": 10.0, "Gy": 0, "Gz": 0})
    acc = parser.db.get_message_by_name("Acc").encode({"Seq": 4, "Ax": 0, "Ay": 0, "Az": 1.0})
    s, = parser.feed_messages([(50, gyro, False, 1.0), (52, acc, False, 1.0)])
    assert s.converted_from_rate
    assert s.dtheta_s[0] == pytest.approx(math.radians(10.0) / 100.0)
    assert s.dv_s[2] == pytest.approx(9.80665 / 100.0)
    with pytest.raises(ValueError):
        ImuCanParser(dbc=dbc, signal_map=dict(smap, gyro_unit="furlong"))
    with pytest.raises(ValueError):
        ImuCanParser(dbc=dbc, signal_map=dict(smap, gyro=["Gx", "Gy", "Nope"]))


def test_raw_records_bytes_interface():
    enc = ImuCanEncoder(variant="fd")
    data = b"".join(encode_raw_record(a, d, fd) for k in range(5)
                    for a, d, fd in enc.encode(DTHETA, DV, k))
    data = b"\xff\xff" + data[:70] + b"\x01" + data[70:]
    parser = ImuCanParser(variant="fd")
    out = parser.feed(data[:33]) + parser.feed(data[33:]) + parser.flush()
    assert [s.counter for s in out][-3:] == [2, 3, 4]
    assert parser.counters["framing_errors"] >= 1
    assert counters_balance(parser.counters, parser.buffered)


def test_error_frames_counted():
    parser = ImuCanParser()
    err = can.Message(is_error_frame=True, arbitration_id=0, data=b"")
    assert parser.feed_message(err) == []
    assert parser.counters["error_frames"] == 1


# -- lost frames, wrap-around, late frames: the assembly window -------------------------------

RATE = 200.0
DT = 1.0 / RATE


def _truth(n, seed, start=0):
    """n distinct samples (every field differs from sample to sample), counters start + k."""
    rng = __import__("numpy").random.default_rng(seed)
    return [dict(k=start + i,
                 dtheta=tuple(float(v) for v in rng.uniform(-0.1, 0.1, 3)),
                 dv=tuple(float(v) for v in rng.uniform(-1.0, 1.0, 3)),
                 status=int(rng.integers(0, 2)) << 8, temperature=float(rng.uniform(-5, 40)))
            for i in range(n)]


def _frames(enc, s):
    return enc.encode(s["dtheta"], s["dv"], s["k"], status=s["status"],
                      temperature_c=round(s["temperature"], 2))


def _feed(parser, frames, path):
    """frames: (sample index k, arbitration id, data, is_fd); timestamps k * DT (messages) or
    none at all (polar.raw.can records, the gateway's live path)."""
    if path == "messages":
        return parser.feed_messages([(a, d, fd, k * DT) for k, a, d, fd in frames]) + parser.flush()
    data = b"".join(encode_raw_record(a, d, fd) for _, a, d, fd in frames)
    return parser.feed(data) + parser.flush()


def _check_samples(out, truth, parser, lsb_angle=1e-9, lsb_vel=1e-8):
    """Every emitted sample is the encoded one with the same counter and the same time."""
    by_k = {s["k"]: s for s in truth}
    for s in out:
        k = round(s.t_sensor / DT)
        assert s.t_sensor == pytest.approx(k * DT, abs=1e-9)
        assert k in by_k, k
        e = by_k[k]
        assert s.counter == e["k"] % parser.counter_modulus
        assert s.dtheta_s == pytest.approx(e["dtheta"], abs=lsb_angle)
        assert s.dv_s == pytest.approx(e["dv"], abs=lsb_vel)
        assert s.extra["status"] == e["status"]
        assert s.temperature_c == pytest.approx(e["temperature"], abs=0.006)
        assert s.flags == (("temperature_warning",) if e["status"] else ())
    return [round(s.t_sensor / DT) for s in out]


def _runs(ks):
    """Number of runs of consecutive values in a sorted list."""
    return sum(1 for i, k in enumerate(ks) if i == 0 or ks[i - 1] != k - 1)


@pytest.mark.parametrize("path", ["messages", "records"])
@pytest.mark.parametrize("loss", [0.003, 0.01, 0.05, 0.2])
def test_lost_frames_never_merge_two_samples(loss, path):
    rng = __import__("numpy").random.default_rng(int(loss * 1000) + 7)
    n = 2000                                   # 7.8 counter cycles
    truth = _truth(n, seed=11)
    enc, parser = ImuCanEncoder(RATE), ImuCanParser(RATE)
    forced = {5: {0}, 9: {3}, 253: {1}, 254: {0, 3}, 255: {2}, 256: {0}, 261: set(),
              509: {0, 1, 2}, 510: {3}, 511: {0, 1, 2, 3}, 512: {1}}   # first/last/wrap
    frames, lost = [], {}
    for s in truth:
        parts = _frames(enc, s)
        k = s["k"]
        if k in forced:
            gone = forced[k]
        elif 0 < k < n - 1:
            gone = {i for i in range(4) if rng.random() < loss}
        else:
            gone = set()                       # first and last intact: gaps are between them
        if gone:
            lost[k] = len(gone)
        frames += [(k, *p) for i, p in enumerate(parts) if i not in gone]
    out = _feed(parser, frames, path)
    ks = _check_samples(out, truth, parser)
    assert ks == sorted(ks) and len(set(ks)) == len(ks)
    assert set(ks) == set(range(n)) - set(lost)      # every complete sample, nothing else
    c = parser.counters
    assert c["incomplete_sets"] == sum(1 for v in lost.values() if v < 4)
    assert c["missing_frames"] == len(lost)
    assert c["sequence_gaps"] == _runs(sorted(lost))
    assert c["samples"] == n - len(lost) and c["duplicate_parts"] == 0
    assert c["frames"] == len(frames)
    # the colleague's case: 5 lost its first frame; 261 (counter 5 again) is its own sample
    s261, = [s for s in out if round(s.t_sensor / DT) == 261]
    assert s261.counter == 5 and s261.dv_s == pytest.approx(truth[261]["dv"], abs=1e-8)


@pytest.mark.parametrize("p", [100, 250, 255])
def test_incomplete_set_dropped_when_max_pending_newer_counters_started(p):
    """The rule exactly, also across the wrap: set p (last frame missing) stays open while the
    head is 1..7 ahead, a late frame still completes it; the 8th newer counter drops it."""
    truth = _truth(12, seed=3, start=p)
    enc = ImuCanEncoder(RATE)
    parts = {s["k"]: _frames(enc, s) for s in truth}
    for late in range(1, 9):
        parser = ImuCanParser(RATE)
        out = parser.feed_messages(parts[p][:3])
        for k in range(p + 1, p + late + 1):
            out += parser.feed_messages(parts[k][:1])          # newer counters start
        dropped = parser.counters["incomplete_sets"]
        out += parser.feed_messages(parts[p][3:])              # p's last frame, late
        if late < 8:
            assert dropped == 0
            assert [round(s.t_sensor / DT) for s in out] == [p]
            _check_samples(out, truth, parser)
        else:
            assert dropped == 1 and out == []
            # the late frame is older than the window: a late part, nothing else changes
            c = parser.counters
            assert c["incomplete_sets"] == 1 and c["late_parts"] == 1 and c["samples"] == 0
            out = parser.feed_messages(sum((parts[k][1:] for k in range(p + 1, p + 9)), []))
            assert [round(s.t_sensor / DT) for s in out] == list(range(p + 1, p + 9))
            _check_samples(out, truth, parser)


@pytest.mark.parametrize("k0", [10, 254, 255])
def test_two_consecutive_samples_interleaved_give_both(k0):
    """Frames of k and k + 1 in random orders (each sample's own order kept or not), inside a
    stream and across the wrap: both samples, right data and time, no loss counted."""
    import itertools
    rng = __import__("numpy").random.default_rng(k0)
    truth = _truth(6, seed=k0, start=k0 - 2)
    enc = ImuCanEncoder(RATE)
    parts = {s["k"]: [(s["k"], *f) for f in _frames(enc, s)] for s in truth}
    orders = [list(o) for o in itertools.islice(itertools.permutations(range(8)), 0, 40320, 97)]
    orders.append([0, 1, 2, 4, 5, 6, 7, 3])          # k's last frame after all of k + 1
    for order in orders:
        pair = parts[k0] + parts[k0 + 1]
        frames = parts[k0 - 2] + parts[k0 - 1] + [pair[i] for i in order] + parts[k0 + 2]
        for path in ("messages", "records"):
            parser = ImuCanParser(RATE)
            out = _feed(parser, frames, path)
            ks = _check_samples(out, truth, parser)
            assert sorted(ks) == list(range(k0 - 2, k0 + 3)), order
            c = parser.counters
            assert c["incomplete_sets"] == 0 and c["duplicate_parts"] == 0
            assert c["missing_frames"] == 0 and c["sequence_gaps"] == 0, (order, ks)


def test_late_sample_comes_out_in_order_and_only_real_gaps_count():
    truth = _truth(8, seed=5)
    enc, parser = ImuCanEncoder(RATE), ImuCanParser(RATE)
    p = {s["k"]: _frames(enc, s) for s in truth}
    # 0, 1, then 3 before 2's last frame (3 waits for 2), 4 lost, 5..7 (wait for 4: the
    # window still holds it, it could come late; flush ends the wait); only 4 is a gap
    frames = p[0] + p[1] + p[2][:3] + p[3] + p[2][3:] + p[5] + p[6] + p[7]
    out = parser.feed_messages(frames)
    assert [s.counter for s in out] == [0, 1, 2, 3]
    out += parser.flush()
    assert [s.counter for s in out] == [0, 1, 2, 3, 5, 6, 7]
    _check_samples(out, truth, parser)
    c = parser.counters
    assert c["missing_frames"] == 1 and c["sequence_gaps"] == 1 and c["incomplete_sets"] == 0


def test_full_counter_cycle_of_silence_never_merges():
    """Set 5 lost its first frame, then nothing for exactly 256 samples: sample 261 carries
    counter 5 again. With receive times the silence drops set 5; on the record path (no times)
    the repeated ID with other data does (the two paths differ only in how they notice)."""
    truth = _truth(300, seed=8)
    enc = ImuCanEncoder(RATE)
    p = {s["k"]: [(s["k"], *f) for f in _frames(enc, s)] for s in truth}
    # messages: 5's first frame lost; records: 5's last frame lost (261's first ID is held)
    for path, first5 in (("messages", p[5][1:]), ("records", p[5][:3])):
        frames = p[3] + p[4] + first5 + p[261] + p[262]
        parser = ImuCanParser(RATE)
        out = _feed(parser, frames, path)
        ks = _check_samples(out, truth, parser)
        assert ks == [3, 4, 261, 262], path
        assert parser.counters["incomplete_sets"] == 1


def test_silence_longer_than_half_a_cycle_drops_open_sets_and_keeps_time():
    truth = _truth(700, seed=9)
    enc, parser = ImuCanEncoder(RATE), ImuCanParser(RATE)
    p = {s["k"]: [(s["k"], *f) for f in _frames(enc, s)] for s in truth}
    frames = p[0] + p[1][:2] + p[2][:3] + p[600] + p[601] + p[602][1:] + p[603]
    out = _feed(parser, frames, "messages")
    assert _check_samples(out, truth, parser) == [0, 600, 601, 603]
    assert parser.counters["incomplete_sets"] == 3


def test_modulus_comes_from_the_dbc_counter(tmp_path):
    """A 4-bit counter: modulus 16, max_pending at most 8; the window works at that size."""
    dbc = tmp_path / "nibble.dbc"
    dbc.write_text('''VERSION ""
NS_ :
BS_:
BU_: IMU
BO_ 64 IncA: 8 IMU
 SG_ Seq : 0|4@1+ (1,0) [0|15] "" IMU
 SG_ Gx : 4|20@1- (1e-9,0) [-0.0005|0.0005] "rad" IMU
 SG_ Gy : 24|20@1- (1e-9,0) [-0.0005|0.0005] "rad" IMU
 SG_ Gz : 44|20@1- (1e-9,0) [-0.0005|0.0005] "rad" IMU
BO_ 65 IncB: 8 IMU
 SG_ Seq : 0|4@1+ (1,0) [0|15] "" IMU
 SG_ Ax : 4|20@1- (1e-8,0) [-0.005|0.005] "m/s" IMU
 SG_ Ay : 24|20@1- (1e-8,0) [-0.005|0.005] "m/s" IMU
 SG_ Az : 44|20@1- (1e-8,0) [-0.005|0.005] "m/s" IMU
''')
    smap = {"gyro": ["Gx", "Gy", "Gz"], "accel": ["Ax", "Ay", "Az"], "counter": "Seq"}
    with pytest.raises(ValueError, match="max_pending"):
        ImuCanParser(RATE, dbc=dbc, signal_map=smap, max_pending=9)
    rng = __import__("numpy").random.default_rng(4)
    enc = ImuCanEncoder(RATE, dbc=dbc, signal_map=smap)
    parser = ImuCanParser(RATE, dbc=dbc, signal_map=smap, max_pending=4)
    assert parser.counter_modulus == 16
    truth, frames, lost = [], [], set()
    for k in range(400):
        s = dict(k=k, dtheta=tuple(rng.uniform(-4e-4, 4e-4, 3)),
                 dv=tuple(rng.uniform(-4e-3, 4e-3, 3)))
        truth.append(s)
        parts = enc.encode(s["dtheta"], s["dv"], k)
        gone = {i for i in range(2) if 0 < k < 399 and rng.random() < 0.1}
        lost |= {k} if gone else set()
        frames += [(k, *f) for i, f in enumerate(parts) if i not in gone]
    out = _feed(parser, frames, "records")
    for s in out:
        k = round(s.t_sensor / DT)
        assert s.counter == k % 16
        assert s.dtheta_s == pytest.approx(truth[k]["dtheta"], abs=1e-9)
        assert s.dv_s == pytest.approx(truth[k]["dv"], abs=1e-8)
    assert sorted(round(s.t_sensor / DT) for s in out) == sorted(set(range(400)) - lost)
    both = sum(1 for k in lost if not any(f[0] == k for f in frames))
    assert parser.counters["incomplete_sets"] == len(lost) - both


def test_fd_counter_wraps_at_65536_with_late_frames():
    enc, parser = ImuCanEncoder(RATE, variant="fd"), ImuCanParser(RATE, variant="fd")
    truth = _truth(12, seed=6, start=65530)
    frames = [(s["k"], *_frames(enc, s)[0]) for s in truth]
    frames[3], frames[4] = frames[4], frames[3]          # 65534 after 65533... swapped
    del frames[8]                                        # 65538 (counter 2) lost
    out = _feed(parser, frames, "records")
    ks = [round(s.t_sensor / DT) for s in out]           # t_sensor from TimeUs
    assert ks == [65530, 65531, 65532, 65533, 65534, 65535, 65536, 65537, 65539, 65540, 65541]
    _check_samples(out, truth, parser, lsb_angle=1e-10, lsb_vel=1e-9)
    c = parser.counters
    assert c["missing_frames"] == 1 and c["sequence_gaps"] == 1 and c["incomplete_sets"] == 0


def test_straggler_older_than_the_window_is_a_late_part():
    truth = _truth(30, seed=12)
    enc, parser = ImuCanEncoder(RATE), ImuCanParser(RATE)
    p = {s["k"]: [(s["k"], *f) for f in _frames(enc, s)] for s in truth}
    # 3's last frame comes 12 samples late; 13..15 have their frames open around it
    frames = sum((p[k] if k != 3 else p[3][:3] for k in range(0, 15)), [])
    frames += p[15][:2] + [p[3][3]] + p[15][2:] + sum((p[k] for k in range(16, 30)), [])
    out = _feed(parser, frames, "records")
    assert _check_samples(out, truth, parser) == [k for k in range(30) if k != 3]
    c = parser.counters
    assert c["late_parts"] == 1 and c["incomplete_sets"] == 1 and c["missing_frames"] == 1


@pytest.mark.parametrize("outage", [130, 200, 247])
def test_outage_over_half_a_cycle_without_times_restarts_the_window(outage):
    """Records (no receive times): after more than M/2 samples lost the counters read as
    older; two samples' worth of late parts, then the window restarts with the right time."""
    n = 20 + outage + 30
    truth = _truth(n, seed=outage)
    enc, parser = ImuCanEncoder(RATE), ImuCanParser(RATE)
    p = {s["k"]: [(s["k"], *f) for f in _frames(enc, s)] for s in truth}
    frames = sum((p[k] for k in range(20)), []) + p[20][:2]          # 20 incomplete
    frames += sum((p[k] for k in range(20 + outage, n)), [])
    out = _feed(parser, frames, "records")
    first = 20 + outage + 2                                              # two samples late
    assert _check_samples(out, truth, parser) == list(range(20)) + list(range(first, n))
    c = parser.counters
    assert c["late_parts"] == 8 and c["incomplete_sets"] == 1
    assert c["missing_frames"] == first - 20 and c["sequence_gaps"] == 1


# -- emission in counter order: held samples, latency bound, the gateway's timeline -----------

def _arrivals(frames, per_sample):
    """Receive time (s) of each frame: frames go out evenly within their position's period,
    so a frame moved later in the stream arrives later (as on a bus)."""
    return [(i // per_sample + (i % per_sample) / per_sample) * DT for i in range(len(frames))]


def _reordered(parts, n, depth_of):
    """Frames of samples 0..n-1 in order, except that the last frame of every k in depth_of
    comes right after all frames of k + depth_of[k]."""
    keyed = []
    for k in range(n):
        for i, f in enumerate(parts[k]):
            late = i == len(parts[k]) - 1 and k in depth_of
            keyed.append(((k + depth_of[k] + 0.5) if late else k, i, f))
    return [f for *_, f in sorted(keyed, key=lambda x: (x[0], x[1]))]


@pytest.mark.parametrize("variant", ["classic", "fd"])
@pytest.mark.parametrize("path", ["messages", "records"])
def test_late_last_frame_samples_come_out_in_counter_order_and_time_cleanly(variant, path):
    """The last frame of sample k after all frames of k + 1, or of k + 1 and k + 2 (FD: the
    one frame), often and across the counter wraps: every sample comes out once, in strictly
    increasing counter order, equal to the encoded one, and the gateway's ImuTimeline fed with
    them (at the arrival of the frame that released each) has no gap, jump or recovered wrap."""
    from gateway.timesync import ImuTimeline
    rng = __import__("numpy").random.default_rng(21 if variant == "classic" else 22)
    n = 1200                                       # classic: 4.7 counter cycles
    start = 0 if variant == "classic" else 65536 - 600     # fd: across the 16-bit wrap
    truth = _truth(n, seed=13, start=start)
    enc, parser = ImuCanEncoder(RATE, variant=variant), ImuCanParser(RATE, variant=variant)
    m = parser.counter_modulus
    parts = {s["k"] - start: [(s["k"], *f) for f in _frames(enc, s)] for s in truth}
    depth_of = {k: int(rng.integers(1, 3)) for k in range(n - 3) if rng.random() < 0.25}
    for k in range(n - 3):                         # and at every wrap
        if (k + start) % m in (m - 2, m - 1, 0):
            depth_of[k] = 2 if (k + start) % m == m - 1 else 1
    frames = _reordered(parts, n, depth_of)
    per = len(parts[0])
    times = _arrivals(frames, per)
    out, released_at = [], []
    for (k, a, d, fd), t in zip(frames, times):
        if path == "messages":
            got = parser.feed_messages([(a, d, fd, t)])
        else:
            got = parser.feed(encode_raw_record(a, d, fd))
        out += got
        released_at += [t] * len(got)
    tail = parser.flush()
    assert tail == []                              # nothing left waiting: the last is in order
    lsb = (1e-9, 1e-8) if variant == "classic" else (1e-10, 1e-9)
    ks = _check_samples(out, truth, parser, *lsb)
    assert ks == list(range(start, start + n))     # every one, strictly increasing
    assert [s.counter for s in out] == [(start + i) % m for i in range(n)]
    for s in out:
        assert s.valid and s.dt == DT and not s.converted_from_rate
        assert s.extra["sample_interval_s"] == pytest.approx(DT)
    c = parser.counters
    assert c["samples"] == n and c["frames"] == len(frames)
    for key in ("incomplete_sets", "missing_frames", "sequence_gaps", "late_parts",
                "duplicate_parts", "decode_errors", "unknown_ids"):
        assert c[key] == 0, key
    # held samples: never more than max_pending - 1 periods after their own last frame
    last_frame = {}
    for (k, *_), t in zip(frames, times):
        last_frame[k] = t
    held = [t - last_frame[start + i] for i, t in enumerate(released_at)]
    assert max(held) <= (parser.max_pending - 1) * DT + 1e-12
    assert max(held) > 0                           # some were held (the late ones' successors)

    timeline = ImuTimeline(RATE, m)
    placed = [timeline.place(round(t * 1e9), s.counter, s.t_sensor)
              for s, t in zip(out, released_at)]
    assert None not in placed
    assert all(b > a for a, b in zip(placed, placed[1:]))
    tc = timeline.clock.counters
    assert tc["gaps"] == tc["clock_jumps"] == tc["wraps_recovered"] == tc["duplicates"] == 0
    assert timeline.clock.epoch == 0
    # the control: the same samples with one neighbouring pair in completion order (k + 1
    # before k, what the parser emitted before) is a forward step of M - 1 periods
    swapped = out[:100] + [out[101], out[100]] + out[102:200]
    control = ImuTimeline(RATE, m)
    for s, t in zip(swapped, released_at):
        control.place(round(t * 1e9), s.counter, s.t_sensor)
    assert control.clock.counters["gaps"] + control.clock.counters["clock_jumps"] > 0


@pytest.mark.parametrize("max_pending", [1, 2, 8, 16])
@pytest.mark.parametrize("variant", ["classic", "fd"])
def test_held_sample_latency_bound_is_max_pending_minus_one_periods(max_pending, variant):
    """Sample p never completes (classic: its last frame lost; FD: its frame lost, a counter
    the head skips). Sample u > p waits for p exactly until the first frame of counter
    p + max_pending (which drops p): sample p + 1 is released on a frame of sample
    (p + 1) + max_pending - 1, the bound; samples from p + max_pending on are not held."""
    p, n = 250, 30
    truth = _truth(n, seed=max_pending, start=p - 5)
    enc = ImuCanEncoder(RATE, variant=variant)
    parser = ImuCanParser(RATE, variant=variant, max_pending=max_pending)
    frames = []
    for s in truth:
        f = [(s["k"], *x) for x in _frames(enc, s)]
        frames += f[:-1] if s["k"] == p else f
    emitted_on = {}                                # unwrapped k -> sample index of the frame
    out = []
    for k, a, d, fd in frames:
        got = parser.feed(encode_raw_record(a, d, fd))
        for s in got:
            emitted_on[round(s.t_sensor / DT)] = k
        out += got
    out += parser.flush()
    lsb = (1e-9, 1e-8) if variant == "classic" else (1e-10, 1e-9)
    ks = _check_samples(out, truth, parser, *lsb)
    assert ks == [k for k in range(p - 5, p - 5 + n) if k != p]
    for u in ks:
        if p < u < p + max_pending:
            assert emitted_on[u] == p + max_pending, u       # released when p is dropped
        else:
            assert emitted_on[u] == u, u                     # on its own last frame
        assert emitted_on[u] - u <= max_pending - 1
    assert emitted_on[p + 1] - (p + 1) == max_pending - 1    # the bound is reached
    c = parser.counters
    assert c["incomplete_sets"] == (1 if variant == "classic" else 0)
    assert c["missing_frames"] == 1 and c["sequence_gaps"] == 1 and c["late_parts"] == 0


def test_flush_emits_the_complete_in_order_and_counts_the_open():
    truth = _truth(8, seed=17, start=252)
    enc, parser = ImuCanEncoder(RATE), ImuCanParser(RATE)
    p = {s["k"]: _frames(enc, s) for s in truth}
    # 252, 253 whole; 254 open (3 frames); 255 and 256 (counter 0) whole, held for 254;
    # 257 open (1 frame); 258 whole, held
    frames = p[252] + p[253] + p[254][:3] + p[255] + p[256] + p[257][:1] + p[258]
    out = parser.feed_messages(frames)
    assert [round(s.t_sensor / DT) for s in out] == [252, 253]
    out += parser.flush()
    assert _check_samples(out, truth, parser) == [252, 253, 255, 256, 258]
    assert [s.counter for s in out] == [252, 253, 255, 0, 2]
    c = parser.counters
    assert c["incomplete_sets"] == 2 and c["missing_frames"] == 2 and c["sequence_gaps"] == 2
    assert c["samples"] == 5 and c["late_parts"] == 0
    # a frame of a flushed set afterwards cannot come out in order: a late part
    assert parser.feed_messages(p[254][3:]) == [] and parser.counters["late_parts"] == 1


def test_first_samples_wait_for_an_older_counter_seen_before_any_emission():
    """At the start of a stream the first frame seen may be of k + 1: an older counter that
    shows up before anything is emitted still comes out first."""
    truth = _truth(4, seed=18)
    enc, parser = ImuCanEncoder(RATE), ImuCanParser(RATE)
    p = {s["k"]: _frames(enc, s) for s in truth}
    frames = p[1][:3] + p[0][:2] + p[1][3:] + p[0][2:] + p[2] + p[3]
    out = parser.feed_messages(frames)
    assert _check_samples(out, truth, parser) == [0, 1, 2, 3]
    c = parser.counters
    assert c["missing_frames"] == c["sequence_gaps"] == c["late_parts"] == 0

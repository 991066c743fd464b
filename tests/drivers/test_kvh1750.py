"""KVH 1750: the three real frames, encoder round trip, modes, valid bits, sequence, resync."""
import math

import pytest

from drivers.framing import counters_balance
from drivers.kvh1750 import Kvh1750Encoder, Kvh1750Parser
from drvhelp import feed_chunks, read

G0 = 9.80665


def test_early_frame_accels_valid_gyros_not():
    parser = Kvh1750Parser(rate_hz=1000.0)
    s, = parser.feed(read("kvh1750/early.bin"))
    assert s.counter == 31 and s.temperature_c == 29.0
    assert s.extra["status"] == 0x70
    assert s.extra["gyro_raw"] == pytest.approx((0.0020160358, -0.00035362, -0.00062292),
                                                 rel=1e-5)
    assert s.extra["accel_g"] == pytest.approx((-0.0038454570, -0.00010631327, 0.99724549),
                                                rel=1e-6)
    assert not s.valid
    assert set(s.flags) == {"gyro_x_invalid", "gyro_y_invalid", "gyro_z_invalid"}
    assert s.dv_s[2] == pytest.approx(0.99724549 * G0 / 1000.0, rel=1e-6)
    assert parser.counters["invalid"] == 1


def test_basic_frame_fully_valid():
    parser = Kvh1750Parser(rate_hz=1000.0)
    s, = parser.feed(read("kvh1750/basic.bin"))
    assert s.valid and s.flags == ()
    assert s.counter == 104 and s.temperature_c == 29.0
    assert s.dtheta_s == pytest.approx((-9.7199340e-08, 8.9200860e-09, 1.2521936e-09), rel=1e-6)
    assert [v / (G0 / 1000.0) for v in s.dv_s] == pytest.approx(
        [-0.0010946046, 0.00064476696, 0.99529767], rel=1e-6)
    assert s.t_sensor == pytest.approx(0.104)
    assert not s.converted_from_rate


def test_bad_crc_frame_rejected():
    parser = Kvh1750Parser()
    assert parser.feed(read("kvh1750/bad_crc.bin")) + parser.flush() == []
    assert parser.counters["checksum_errors"] == 1 and parser.counters["frames"] == 0
    assert counters_balance(parser.counters, parser.buffered)


def test_all_three_in_one_stream_any_chunking():
    data = read("kvh1750/early.bin") + read("kvh1750/basic.bin") + read("kvh1750/bad_crc.bin")
    for step in (1, 5, 36, 1000):
        parser = Kvh1750Parser()
        out = feed_chunks(parser, data, range(step, len(data), step))
        assert [s.counter for s in out] == [31, 104]
        assert parser.counters["checksum_errors"] == 1
        assert parser.counters["sequence_gaps"] == 1 and parser.counters["missing_frames"] == 72


def test_encoder_round_trip_increment_and_rate():
    for output in ("increment", "rate"):
        enc, parser = Kvh1750Encoder(500.0, output), Kvh1750Parser(500.0, output)
        dtheta, dv = (1e-4, -2e-4, 3e-5), (0.001, -0.002, 0.0196)
        s, = parser.feed(enc.encode(dtheta, dv, sequence=9))
        assert s.dtheta_s == pytest.approx(dtheta, rel=1e-6)
        assert s.dv_s == pytest.approx(dv, rel=1e-6)
        assert s.converted_from_rate == (output == "rate")


def test_rate_mode_multiplies_by_dt():
    enc = Kvh1750Encoder(1000.0, "increment")   # writes the gyro field as is
    frame = enc.encode((0.5, 0.0, 0.0), (0, 0, 0), 1)   # 0.5 rad/s when read in rate mode
    s, = Kvh1750Parser(1000.0, "rate").feed(frame)
    assert s.dtheta_s[0] == pytest.approx(0.5e-3, rel=1e-7)


def test_garbage_and_nan_frame():
    enc = Kvh1750Encoder()
    nan_frame = enc.encode((math.nan, 0, 0), (0, 0, 0), 2)
    data = b"\xfe\x81\xff" + enc.encode((0, 0, 0), (0, 0, 0), 1) + b"\x00junk\xfe\x81\xff\x55"
    data += nan_frame + enc.encode((0, 0, 0), (0, 0, 0), 3)
    parser = Kvh1750Parser()
    out = parser.feed(data) + parser.flush()
    assert [s.counter for s in out] == [1, 3]
    assert parser.counters["out_of_range"] == 1 and parser.counters["frames"] == 3
    assert parser.counters["resyncs"] >= 1
    assert counters_balance(parser.counters, parser.buffered)


def test_invalid_accel_axis_flag():
    frame = Kvh1750Encoder().encode((0, 0, 0), (0, 0, 0), 1, status=0x57)
    s, = Kvh1750Parser().feed(frame)
    assert s.flags == ("accel_y_invalid",) and not s.valid

"""STIM300 datagrams: layouts, scaling, CRC, counter, latency, status, bulk path, resync."""
import math

import numpy as np
import pytest

from drivers.framing import counters_balance, crc32_mpeg2
from drivers.stim300 import (ACC_INCR_LSB, NORMAL_IDS, PPS_IDS, Stim300Encoder, Stim300Parser,
                             layout_of)
from drvhelp import feed_chunks

# Datagram lengths on the wire (CRC included) from TS1524 Table 5-20/5-21: ID + clusters
# (10 B each) + temperatures (7 B per cluster) [+ PPS 4 B] + counter + latency + CRC.
EXPECTED_LENGTH = {0x90: 18, 0x91: 28, 0x92: 28, 0x93: 38, 0x94: 25, 0xA5: 42, 0xA6: 42,
                   0xA7: 59}


@pytest.mark.parametrize("ident", NORMAL_IDS + PPS_IDS)
def test_layout_lengths_and_dummy_bytes(ident):
    lay = layout_of(ident)
    base = ident if ident in NORMAL_IDS else NORMAL_IDS[ident - 0xF0]
    assert lay.length == EXPECTED_LENGTH[base] + (4 if ident in PPS_IDS else 0)
    # the CRC input (without CRC, with dummies) is a whole number of 32-bit words
    assert (lay.length - 4 + lay.dummy) % 4 == 0
    assert lay.dummy in (0, 1, 2, 3)


def test_datasheet_dummy_example():
    lay = layout_of(0xA7)
    assert lay.length - 4 == 55 and lay.dummy == 1


def _random_increments(n, rate_hz, seed=0):
    rng = np.random.default_rng(seed)
    dtheta = rng.normal(0, math.radians(50) / rate_hz, (n, 3))
    dv = rng.normal(0, 3.0 / rate_hz, (n, 3)) + np.array([0, 0, 9.80665 / rate_hz])
    return dtheta, dv


@pytest.mark.parametrize("ident", NORMAL_IDS + PPS_IDS)
@pytest.mark.parametrize("output", ["increment", "rate"])
@pytest.mark.parametrize("rng_g", [5, 10, 30, 80])
def test_round_trip_every_id_output_and_range(ident, output, rng_g):
    cfg = dict(rate_hz=500.0, output=output, accel_range_g=rng_g, datagram=ident)
    dtheta, dv = _random_increments(20, 500.0)
    enc = Stim300Encoder(**cfg)
    data = enc.encode_batch(dtheta, dv, counter0=250, latency_s=0.000321, temperature_c=31.5)
    singles = b"".join(enc.encode(dtheta[i], dv[i], counter=250 + i, latency_s=0.000321,
                                  temperature_c=31.5) for i in range(20))
    assert singles == data     # the pure-Python and the numpy encoders agree byte for byte
    parser = Stim300Parser(**cfg)
    samples = parser.feed(data)                      # 20 datagrams: the numpy decode
    assert len(samples) == 20
    lay = layout_of(ident)
    one_by_one = Stim300Parser(**cfg)                # one datagram per feed: the Python decode
    assert feed_chunks(one_by_one, data, range(0, len(data), lay.length)) == samples
    assert one_by_one.counters == parser.counters
    got = np.array([s.dtheta_s for s in samples])
    tol = (2.0 ** -21 if output == "increment" else 2.0 ** -14 / 500.0) * math.pi / 180
    assert np.abs(got - dtheta).max() <= tol
    if lay.has_acc:
        dv_got = np.array([s.dv_s for s in samples])
        tol_v = ACC_INCR_LSB[rng_g] if output == "increment" else 2.0 ** -16 * 9.80665 / 500.0
        assert np.abs(dv_got - dv).max() <= tol_v
    else:
        assert all(s.dv_s is None for s in samples)
    assert all(s.converted_from_rate == (output == "rate") for s in samples)
    assert [s.counter for s in samples] == [(250 + i) % 256 for i in range(20)]
    assert samples[0].latency_s == pytest.approx(321e-6)
    assert all(s.valid and s.flags == () for s in samples)
    assert (samples[0].temperature_c is not None) == lay.has_temp
    assert parser.counters["frames"] == 20 and parser.counters["sequence_gaps"] == 0


def test_known_raw_values_scale():
    # gyro X raw = 2^21 in increment mode is exactly 1 deg; accel X raw 2^22 at 10 g = 1 m/s.
    enc = Stim300Encoder(datagram=0x91)
    data = bytearray(enc.encode((math.radians(1.0), 0, 0), (1.0, 0, 0), counter=7))
    assert data[1:4] == b"\x20\x00\x00"
    assert data[11:14] == b"\x40\x00\x00"
    s, = Stim300Parser(datagram=0x91).feed(bytes(data))
    assert s.dtheta_s[0] == pytest.approx(math.radians(1.0), abs=0)
    assert s.dv_s[0] == 1.0


def test_rate_mode_converts_with_dt():
    rate_dps, acc_g, rate_hz = 10.0, 1.0, 2000.0
    enc = Stim300Encoder(rate_hz=rate_hz, output="rate", datagram=0x91)
    data = enc.encode((math.radians(rate_dps) / rate_hz, 0, 0), (0, 0, acc_g * 9.80665 / rate_hz))
    # raw gyro = 10 deg/s * 2^14
    assert int.from_bytes(data[1:4], "big") == 10 * 2 ** 14
    assert int.from_bytes(data[17:20], "big") == 2 ** 19   # 1 g at 10 g range
    s, = Stim300Parser(rate_hz=rate_hz, output="rate", datagram=0x91).feed(data)
    assert s.converted_from_rate
    assert s.dtheta_s[0] == pytest.approx(math.radians(10.0) / 2000.0, rel=1e-12)
    assert s.dv_s[2] == pytest.approx(9.80665 / 2000.0, rel=1e-12)
    assert s.dt == 1 / 2000.0


def test_crc_includes_dummy_bytes():
    enc = Stim300Encoder(datagram=0x93)
    frame = enc.encode((0, 0, 0), (0, 0, 0))
    lay = layout_of(0x93)
    assert int.from_bytes(frame[-4:], "big") == crc32_mpeg2(frame[:-4] + bytes(lay.dummy))
    assert int.from_bytes(frame[-4:], "big") != crc32_mpeg2(frame[:-4])


def test_counter_wrap_gaps_and_t_sensor():
    enc = Stim300Encoder(rate_hz=1000.0, datagram=0x91)
    counters = [254, 255, 0, 1, 4, 5]
    data = b"".join(enc.encode((0, 0, 0), (0, 0, 0), counter=c) for c in counters)
    parser = Stim300Parser(rate_hz=1000.0, datagram=0x91)
    samples = parser.feed(data)
    t = [s.t_sensor for s in samples]
    assert t == pytest.approx([0.254, 0.255, 0.256, 0.257, 0.260, 0.261])
    assert parser.counters["sequence_gaps"] == 1
    assert parser.counters["missing_frames"] == 2


def test_status_bits_by_name_make_sample_invalid():
    enc = Stim300Encoder(datagram=0x91)
    frame = enc.encode((0, 0, 0), (0, 0, 0), status=0b0100_0001)   # startup + x channel
    parser = Stim300Parser(datagram=0x91)
    s, = parser.feed(frame)
    assert not s.valid
    assert set(s.flags) == {"gyro_startup", "gyro_x_channel", "acc_startup", "acc_x_channel"}
    assert parser.counters["invalid"] == 1


def test_out_of_range_counted_and_invalid():
    enc = Stim300Encoder(rate_hz=2000.0, datagram=0x90)
    big = math.radians(3.9)   # 3.9 deg per sample at 2 kHz = 7800 deg/s: not physical
    parser = Stim300Parser(rate_hz=2000.0, datagram=0x90)
    s, = parser.feed(enc.encode((big, 0, 0)))
    assert not s.valid and "out_of_range" in s.flags
    assert parser.counters["out_of_range"] == 1


def _stream(n=300, ident=0x93, seed=3):
    dtheta, dv = _random_increments(n, 2000.0, seed)
    return Stim300Encoder(datagram=ident).encode_batch(dtheta, dv), layout_of(ident).length


def test_bulk_and_bytewise_feeding_agree():
    data, _ = _stream()
    whole = Stim300Parser()
    a = whole.feed(data) + whole.flush()
    bytewise = Stim300Parser()
    b = feed_chunks(bytewise, data, range(1, len(data)))
    assert a == b
    assert whole.counters == bytewise.counters


def test_feed_arrays_matches_samples():
    data, _ = _stream(100)
    arrays = Stim300Parser().feed_arrays(data)
    samples = Stim300Parser().feed(data)
    assert np.array_equal(arrays["dtheta_s"], np.array([s.dtheta_s for s in samples]))
    assert np.array_equal(arrays["t_sensor"], np.array([s.t_sensor for s in samples]))


def test_resync_after_garbage_bit_flip_and_truncation():
    data, length = _stream(40)
    frames = [data[i:i + length] for i in range(0, len(data), length)]
    corrupt = bytearray(frames[5])
    corrupt[12] ^= 0x10                                  # bit flip -> CRC error
    stream = (b"\x93\x00garbage\x93" + b"".join(frames[:5]) + bytes(corrupt)
              + frames[6][:20]                            # truncated datagram
              + b"".join(frames[7:]))
    parser = Stim300Parser()
    samples = parser.feed(stream) + parser.flush()
    assert [s.counter for s in samples] == [i for i in range(40) if i not in (5, 6)]
    c = parser.counters
    assert c["checksum_errors"] >= 2 and c["resyncs"] >= 2
    assert c["sequence_gaps"] == 1 and c["missing_frames"] == 2
    assert counters_balance(c, parser.buffered)


def test_other_datagram_ids_are_not_accepted():
    other = Stim300Encoder(datagram=0x90).encode((0, 0, 0))
    parser = Stim300Parser(datagram=0x93)
    assert parser.feed(other) + parser.flush() == []
    assert parser.counters["discarded_bytes"] == len(other)


def test_bad_configuration_rejected():
    with pytest.raises(ValueError):
        Stim300Parser(datagram=0x11)
    with pytest.raises(ValueError):
        Stim300Parser(accel_range_g=7)
    with pytest.raises(ValueError):
        Stim300Parser(output="delta")


def test_status_and_range_agree_between_python_and_numpy_decodes():
    enc = Stim300Encoder(rate_hz=2000.0, datagram=0xF7)
    frames = [enc.encode((math.radians(3.9) if i % 5 == 0 else 1e-5, 0, 0), (0, 0, 0.005),
                         counter=i, status=(1 << (i % 8)) if i % 3 == 0 else 0)
              for i in range(24)]
    data = b"".join(frames)
    bulk, single = Stim300Parser(datagram=0xF7), Stim300Parser(datagram=0xF7)
    a = bulk.feed(data)
    b = feed_chunks(single, data, range(0, len(data), len(frames[0])))
    assert a == b and bulk.counters == single.counters
    assert bulk.counters["out_of_range"] == 5 and bulk.counters["invalid"] == 5 + 8 - 2
    assert a[3].flags == ("gyro_channel_error", "acc_channel_error")
    assert a[0].flags == ("gyro_x_channel", "acc_x_channel", "out_of_range")
    assert a[1].valid and not a[3].valid


def test_crlf_termination():
    dtheta, dv = _random_increments(30, 2000.0, seed=9)
    enc = Stim300Encoder(datagram=0xA5, crlf=True)
    data = enc.encode_batch(dtheta, dv)
    assert data[42:44] == b"\r\n" and len(data) == 30 * 44
    assert enc.encode(dtheta[0], dv[0], counter=0) == data[:44]
    bad = bytearray(data)
    bad[44 * 7 + 43] = 0x00                      # datagram 7 loses its LF
    whole = Stim300Parser(datagram=0xA5, crlf=True)
    single = Stim300Parser(datagram=0xA5, crlf=True)
    a = whole.feed(bytes(bad)) + whole.flush()
    b = feed_chunks(single, bytes(bad), range(0, len(bad), 44))
    assert a == b and [s.counter for s in a] == [i for i in range(30) if i != 7]
    assert whole.counters["missing_crlf"] == 1
    assert np.abs(np.array([s.dtheta_s for s in a]) - np.delete(dtheta, 7, 0)).max() < 1e-8
    # without the option, terminated datagrams are still found (the CR LF is garbage)
    plain = Stim300Parser(datagram=0xA5)
    assert len(plain.feed(data) + plain.flush()) == 30
    assert plain.counters["discarded_bytes"] == 60


def _emission_points(data: bytes) -> list[int]:
    """Where a byte-by-byte parser emits each datagram: the stream offset after the byte that
    completed it."""
    p, points = Stim300Parser(rate_hz=200, datagram=0x93), []
    for i in range(len(data)):
        points += [i + 1] * len(p.feed(data[i:i + 1]))
    return points


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_feed_located_ends_are_where_a_live_parser_emits(seed):
    rng = np.random.default_rng(seed)
    enc = Stim300Encoder(rate_hz=200)
    clean = enc.encode_batch(rng.normal(0, 1e-4, (300, 3)), rng.normal(0, 1e-3, (300, 3)))
    # garbage, a false sync waiting over a real datagram, a flipped bit
    data = bytearray(clean[:380] + bytes([0x93, 1, 2, 3]) + clean[380:1900] + b"\x93" * 3 + clean[1900:])
    data[int(rng.integers(2000, len(data)))] ^= 0x10
    data = bytes(data)
    cuts = sorted(rng.choice(np.arange(1, len(data)), 120, replace=False).tolist())
    p, ends, n, prev = Stim300Parser(rate_hz=200, datagram=0x93), [], 0, 0
    for c in cuts + [len(data)]:
        cols, e = p.feed_located(data[prev:c])
        prev = c
        assert len(e) == len(cols["counter"])
        ends += e.tolist()
    assert ends == _emission_points(data)
    assert 290 <= len(ends) < 300                   # the flipped datagram (and neighbours) lost
    whole = Stim300Parser(rate_hz=200, datagram=0x93)
    cols, e = whole.feed_located(data)
    assert e.tolist() == ends and whole.counters == p.counters

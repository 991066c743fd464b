"""iXblue StdBin V2-V5: the real captures, every block, answers, checksum, resync, decoder bugs."""
import re
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.framing import counters_balance
from drivers.octans_stdbin import (BLOCK_SIZES, EXTENDED_NAVIGATION_BLOCKS, EXTERNAL_DATA_BLOCKS,
                                   NAVIGATION_BLOCKS, OctansStdbinParser, checksum, encode_answer,
                                   encode_frame, encode_sample)
from drivers.samples import AttitudeSample
from drvhelp import feed_chunks, read

ANSWER = bytes.fromhex("414E03000DDEADBEEF000003D7")


def decode(name):
    parser = OctansStdbinParser()
    data = read(f"ixblue-stdbin/{name}")
    out = parser.feed(data) + parser.flush()
    assert parser.counters["checksum_errors"] == 0 and parser.counters["framing_errors"] == 0
    assert parser.counters["frame_bytes"] == len(data)
    return out, data


def test_v2_frame():
    (s,), data = decode("log_STDBIN_V2.log")
    h = s.extra["header"]
    assert h["version"] == 2 and h["navigation_mask"] == 0x03E3FFFF
    assert h["external_data_mask"] == 0 and h["counter"] == 2
    assert h["validity_time_100us"] == 9215311 and s.t_sensor == pytest.approx(921.5311)
    assert int.from_bytes(data[-4:], "big") == 0x00004A4C == checksum(data[:-4])
    att = s.extra["attitude_heading"]
    assert (att["heading_deg"], att["roll_deg"], att["pitch_deg"]) == pytest.approx(
        (209.982, 0.016, 0.206), abs=1e-5)
    # our signs: roll as iXblue, pitch negated
    assert s.heading_true_deg == pytest.approx(209.982, abs=1e-4)
    assert s.roll_deg == pytest.approx(0.016, abs=1e-6)
    assert s.pitch_deg == pytest.approx(-0.206, abs=1e-6)
    assert (s.heading_std_deg, s.roll_std_deg, s.pitch_std_deg) == pytest.approx(
        (2.4517534, 0.004243818, 0.004769328), rel=1e-6)
    rr = s.extra["rotation_rate_vessel_frame"]
    assert (rr["xv1_dps"], rr["xv2_dps"], rr["xv3_dps"]) == pytest.approx(
        (0.001287996, 0.0010229985, 0.0026694948), rel=1e-6)
    acc = s.extra["acceleration_vessel_frame"]
    assert (acc["xv1_mps2"], acc["xv2_mps2"], acc["xv3_mps2"]) == pytest.approx(
        (-0.00034000012, 0.000035000077, 0.000055000033), rel=1e-6)
    pos = s.extra["position"]
    assert pos["latitude_deg"] == 2.1332412116407853
    assert pos["longitude_deg"] == 48.000037178805215
    assert pos["altitude_m"] == pytest.approx(1.0547082, rel=1e-6)
    assert s.extra["system_date"] == {"day": 1, "month": 1, "year": 2006}
    assert s.extra["smart_heave"]["validity_time_100us"] == 9215311
    assert s.extra["ins_user_status"]["status"] == 0x4C000000
    alg = s.extra["ins_algorithm_status"]
    assert (alg["status1"], alg["status2"], alg["status3"], alg["status4"]) == (
        0x12, 0x30000, 0x4000000, 0x200)
    assert s.extra["temperatures"]["board_c"] == pytest.approx(158.65643, rel=1e-6)
    assert s.extra["course_speed_over_ground"]["course_deg"] == pytest.approx(266.96848)
    # INS user status 0x4C000000 = DEGRADED | ALIGNMENT | HRP_INVALID -> not a valid reference
    assert set(s.flags) == {"degraded", "alignment", "hrp_invalid"} and not s.valid


def test_v3_capture_all_frames():
    out, data = decode("log_STDBIN_V3.log")
    assert len(out) == 17
    assert [s.extra["header"]["counter"] for s in out] == list(range(8, 25))
    assert {s.extra["header"]["telegram_size"] for s in out} == {729, 637}
    s = out[0]
    assert int.from_bytes(data[725:729], "big") == 0x0000CF16
    assert s.extra["attitude_heading"]["heading_deg"] == 0.0
    assert s.roll_deg == pytest.approx(0.809, abs=1e-6)
    assert s.pitch_deg == pytest.approx(0.521, abs=1e-6)      # iXblue -0.521
    pos = s.extra["position"]
    assert (pos["latitude_deg"], pos["longitude_deg"]) == (48.899099791755994, 2.061999802664471)
    assert pos["altitude_m"] == pytest.approx(3004.5398, rel=1e-7)
    assert s.extra["system_date"] == {"day": 14, "month": 3, "year": 2019}
    assert s.extra["ins_user_status"]["status"] == 0x4C001102
    q = s.extra["attitude_quaternion"]
    assert (q["q0"], q["q1"], q["q2"], q["q3"]) == (
        0.9999646544456482, -0.00706720445305109, 0.00454969797283411, -0.00003185356399626471)
    assert s.extra["gnss1"]["quality"] == 4
    assert s.extra["gnss1"]["latitude_deg"] == 48.89909998575846
    assert s.extra["usbl1"]["beacon_id"] == "ABC"
    assert (s.extra["depth"]["depth_m"], s.extra["depth"]["depth_std_m"]) == (-102.0, 100.0)
    dvl = s.extra["dvl_ground_speed1"]
    assert (dvl["xv1_mps"], dvl["speed_of_sound_mps"], dvl["altitude_m"]) == (39.0, 1400.0, 20.0)
    assert (s.extra["lbl1"]["range_m"], s.extra["lbl1"]["range_std_m"]) == (238.0, 10.0)


def test_v3_old_v4_v5():
    (old,), _ = decode("log_STDBIN_V3_old.log")
    assert old.extra["header"]["telegram_size"] == 390
    (v4,), data4 = decode("log_STDBIN_V4.log")
    h = v4.extra["header"]
    assert (h["navigation_size"], h["telegram_size"], h["counter"],
            h["validity_time_100us"]) == (361, 392, 23, 8715306)
    assert v4.heading_true_deg == pytest.approx(357.428, abs=1e-4)
    assert v4.roll_deg == pytest.approx(-0.04, abs=1e-6)
    assert v4.pitch_deg == pytest.approx(-0.178, abs=1e-6)
    pos = v4.extra["position"]
    assert (pos["latitude_deg"], pos["longitude_deg"]) == (2.133332706885363, 47.999999832595385)
    assert pos["altitude_m"] == pytest.approx(0.15949036, rel=1e-7)
    assert v4.extra["ins_user_status"]["status"] == 0x4C000000
    q = v4.extra["attitude_quaternion"]
    assert (q["q0"], q["q1"], q["q2"], q["q3"]) == (
        0.9997469186782837, 0.00038782256888225675, -0.0015508179785683751, -0.02244032360613346)
    assert int.from_bytes(data4[-4:], "big") == 0x00006CB1
    (v5,), data5 = decode("log_STDBIN_V5.log")
    assert v5.extra["header"]["version"] == 5
    assert v5.heading_true_deg == pytest.approx(357.404, abs=1e-4)
    assert (v5.roll_deg, v5.pitch_deg) == pytest.approx((-0.04, -0.178), abs=1e-6)
    pos = v5.extra["position"]
    assert (pos["latitude_deg"], pos["longitude_deg"]) == (2.133332701513265, 47.99999983221664)
    assert pos["altitude_m"] == pytest.approx(0.16032125, rel=1e-7)
    assert int.from_bytes(data5[-4:], "big") == 0x0000718A


def test_answer_frame():
    parser = OctansStdbinParser()
    assert parser.feed(ANSWER) == []
    assert parser.counters["answers"] == 1 and list(parser.answers) == [b"\xde\xad\xbe\xef"]
    assert encode_answer(b"\xde\xad\xbe\xef") == ANSWER


def test_block_sizes_match_protocol_table():
    sizes = {bit: BLOCK_SIZES[name] for bit, name, *_ in NAVIGATION_BLOCKS}
    assert sizes[7] == 21 and sizes[15] == 16 and sizes[13] == 4
    assert sum(sizes[b] for b in range(32) if 0x03E3FFFF >> b & 1) == 286 - 21 - 4
    ext = {bit: BLOCK_SIZES[name] for bit, name, *_ in EXTENDED_NAVIGATION_BLOCKS}
    assert ext == {0: 12, 1: 12, 2: 12, 3: 12, 4: 12, 5: 21, 6: 16}
    external = {bit: BLOCK_SIZES[name] for bit, name, *_ in EXTERNAL_DATA_BLOCKS}
    assert external == {0: 5, 1: 46, 2: 46, 3: 46, 4: 13, 5: 13, 6: 49, 7: 49, 8: 49, 9: 12,
                        10: 37, 11: 33, 12: 8, 13: 8, 14: 41, 15: 41, 16: 41, 17: 41, 18: 9,
                        19: 9, 20: 9, 21: 37, 22: 33, 24: 16, 25: 17, 26: 17, 27: 40}


def _codes(fmt):
    """One type code per packed item: '>3fB8s' -> ['f', 'f', 'f', 'B', 's']."""
    out = []
    for count, code in re.findall(r"(\d*)([a-zA-Z])", fmt):
        out += [code] if code == "s" else [code] * int(count or 1)
    return out


def _all_blocks():
    """Every known block with distinct values derived from its bit."""
    blocks = {}
    for table in (NAVIGATION_BLOCKS, EXTENDED_NAVIGATION_BLOCKS, EXTERNAL_DATA_BLOCKS):
        for bit, name, fmt, _fields in table:
            sample = {"f": 1.5 + bit, "d": 10.25 + bit, "B": bit, "H": 2000 + bit,
                      "I": 1000 + bit, "i": -5 - bit, "s": b"B%d" % bit}
            blocks[name] = tuple(sample[c] for c in _codes(fmt))
    return blocks


def test_every_block_round_trips_including_decoder_bug_blocks():
    blocks = _all_blocks()
    frame = encode_frame(blocks, version=4, validity_time_100us=123, counter=7)
    parser = OctansStdbinParser()
    s, = parser.feed(frame)
    assert parser.counters["unknown_blocks"] == 0
    h = s.extra["header"]
    assert h["extended_navigation_mask"] == 0x7F and h["external_data_mask"] == 0x0F7FFFFF
    for name in blocks:
        assert name in s.extra, name
    # the blocks the iXblue decoder gets wrong sit before later blocks: their values prove the
    # offsets (ext bit 4 = 12 B; logbook = 40 B, last, but its text proves its own size)
    assert s.extra["vehicle_attitude_heading_deviation"]["heading_std_deg"] == 1.5 + 4
    assert s.extra["vehicle_position"]["latitude_deg"] == 10.25 + 5
    assert s.extra["logbook"]["custom_text"] == "B27"
    assert s.extra["logbook"]["log_id"] == 1027
    assert s.extra["utc"]["source"] == 0 and s.extra["vtg2"]["vtg_id"] == 26


def test_sample_encoder_signs():
    truth = AttitudeSample(roll_deg=2.0, pitch_deg=5.0, heading_true_deg=90.0, t_sensor=12.5,
                           heading_std_deg=0.1, roll_std_deg=0.01, pitch_std_deg=0.02)
    frame = encode_sample(truth, version=3, counter=1)
    s, = OctansStdbinParser().feed(frame)
    assert s.extra["attitude_heading"]["pitch_deg"] == -5.0     # iXblue + bow down
    assert (s.roll_deg, s.pitch_deg, s.heading_true_deg) == (2.0, 5.0, 90.0)
    assert s.t_sensor == pytest.approx(12.5) and s.valid and s.flags == ("navigation",)


def test_resync_bad_checksum_bad_version_bad_size_truncation():
    v2 = read("ixblue-stdbin/log_STDBIN_V2.log")
    v4 = read("ixblue-stdbin/log_STDBIN_V4.log")
    bad_sum = bytearray(v4)
    bad_sum[100] ^= 0x01
    bad_version = bytearray(v2)
    bad_version[2] = 9
    bad_size = bytearray(v2)
    bad_size[11:13] = struct.pack(">H", 287)
    stream = (b"IXIX\x02garbageAN" + v2 + bytes(bad_sum) + bytes(bad_version) + bytes(bad_size)
              + v4[:200] + ANSWER + v4)
    for cuts in ([], range(1, len(stream), 7)):
        parser = OctansStdbinParser()
        out = feed_chunks(parser, stream, cuts)
        assert [s.extra["header"]["counter"] for s in out] == [2, 23]
        c = parser.counters
        assert c["checksum_errors"] >= 2 and c["bad_version"] >= 1 and c["bad_size"] >= 1
        assert c["answers"] == 1
        assert counters_balance(c, parser.buffered)


def test_false_sync_waiting_frame_released_at_flush():
    v4 = read("ixblue-stdbin/log_STDBIN_V4.log")
    # 'IX' v3 header with an unknown navigation bit 31 -> size cannot be checked: parser waits
    fake = b"IX\x03" + struct.pack(">IIIHII", 1 << 31, 0, 0, 2000, 0, 0)
    parser = OctansStdbinParser()
    assert parser.feed(fake + v4) == []
    out = parser.flush()
    assert len(out) == 1 and out[0].extra["header"]["counter"] == 23


ALL_BLOCKS = _all_blocks()
EXT_NAV_NAMES = {name for _, name, *_ in EXTENDED_NAVIGATION_BLOCKS}


@settings(max_examples=150, deadline=None)
@given(names=st.sets(st.sampled_from(sorted(ALL_BLOCKS)), max_size=20),
       version=st.sampled_from([2, 3, 4, 5]), counter=st.integers(0, 2 ** 32 - 1),
       cut=st.integers(0, 2000))
def test_random_block_sets_round_trip(names, version, counter, cut):
    if version == 2:
        names = names - EXT_NAV_NAMES
    blocks = {n: ALL_BLOCKS[n] for n in names}
    frame = encode_frame(blocks, version=version, validity_time_100us=counter // 3,
                         counter=counter)
    parser = OctansStdbinParser()
    out = parser.feed(b"IX" + frame[:cut]) + parser.feed(frame[cut:]) + parser.flush()
    assert len(out) == 1 and parser.counters["unknown_blocks"] == 0
    s = out[0]
    assert s.extra["header"]["counter"] == counter
    assert set(s.extra) - {"header"} == names
    for name in names:
        decoded = s.extra[name]
        assert len(decoded) == len(blocks[name])
    if "attitude_heading" in names:
        assert s.pitch_deg == -s.extra["attitude_heading"]["pitch_deg"]

"""OCTANS/PHINS NMEA: every real line, signs, status tables, cycles, the checksum's blind spots."""
import pytest

from drivers.framing import counters_balance
from drivers.octans_nmea import OctansNmeaParser, encode_cycle, parse_sentence, sentence
from drivers.samples import AttitudeSample
from drvhelp import feed_chunks, read


def lines(name):
    return [ln for ln in read(f"nmea/{name}").split(b"\r\n") if ln]


def one(line, product="phins"):
    s = parse_sentence(line, product)
    assert s is not None, line
    return s


def sentence_balance(c):
    return c["sentences"] == (c["frames"] + c["unknown"] + c["checksum_errors"]
                              + c["framing_errors"] + c["field_errors"] + c["out_of_range"])


def test_whoi_atlantis_every_line():
    hdt, tro, lin, spd, cmp_, inf = (one(x) for x in lines("phins-whoi-atlantis.nmea"))
    assert hdt.heading_true_deg == 5.021
    assert tro.pitch_deg == 1.72 and tro.roll_deg == 0.34          # M bow up, T port up
    assert (lin.surge_m, lin.sway_m, lin.heave_m) == (0.335, 0.407, 0.542)
    assert (spd.surge_speed_mps, spd.sway_speed_mps, spd.heave_speed_mps) == (0.016, 0.309, 0.001)
    assert cmp_.extra["phcmp_lat_deg"] == pytest.approx(39 + 56.11 / 60)
    assert cmp_.extra["phcmp_speed_kn"] == 2.01
    assert inf.flags == ("navigation",) and inf.valid
    assert inf.extra["status_word"] == 0x20000000


def test_whoi_atlantis_one_cycle():
    parser = OctansNmeaParser(product="phins", cycle_leader="HDT")
    s, = parser.feed(read("nmea/phins-whoi-atlantis.nmea")) + parser.flush()
    assert (s.heading_true_deg, s.pitch_deg, s.roll_deg) == (5.021, 1.72, 0.34)
    assert (s.surge_m, s.sway_m, s.heave_m) == (0.335, 0.407, 0.542)
    assert s.heave_speed_mps == 0.001 and s.valid and s.flags == ("navigation",)
    c = parser.counters
    assert c["frames"] == 6 and c["checksum_errors"] == 0 and sentence_balance(c)


def test_bremen_phins_standard():
    parser = OctansNmeaParser(product="phins", cycle_leader="HDT")
    s, = parser.feed(read("nmea/phins-standard-bremen.nmea")) + parser.flush()
    assert s.heading_true_deg == 116.581
    assert s.roll_deg == -1.641            # iXblue roll + port up = ours
    assert s.pitch_deg == 0.490            # iXblue pitch -0.490 (bow up) -> ours +0.490
    assert (s.extra["lat_deg"], s.extra["lon_deg"], s.extra["alt_m"]) == (
        53.10245714, 8.83994382, -0.115)
    assert (s.extra["speed_east_mps"], s.extra["speed_north_mps"], s.extra["speed_up_mps"]) == (
        -0.802, -1.243, 0.0)
    assert (s.heading_std_deg, s.roll_std_deg, s.pitch_std_deg) == (1.997, 0.082, 0.101)
    assert s.heave_m == 0.014
    assert s.t_sensor == pytest.approx(33 * 60 + 56.016693)
    assert s.extra["pixse_algsts"] == (0x45, 0x4000) and s.extra["pixse_status"] == (0, 0)
    # UTMWGS, STDPOS, STDSPD, HT_STS are valid but not handled: unknown, never errors
    c = parser.counters
    assert c["unknown"] == 4 and c["frames"] == 9 and c["field_errors"] == 0
    assert sentence_balance(c)


def test_mixed_with_bad_every_line():
    ls = lines("mixed-with-bad.nmea")
    tro = one(ls[0])
    assert (tro.pitch_deg, tro.roll_deg) == (0.48, 0.43)
    assert (one(ls[1]).surge_m, one(ls[1]).sway_m, one(ls[1]).heave_m) == (0.0, -0.002, 0.006)
    assert one(ls[2]).heave_speed_mps == 0.004
    assert one(ls[3]).extra["phcmp_lat_deg"] == pytest.approx(41 + 31.43 / 60)
    inf = one(ls[4])
    assert set(inf.flags) == {"navigation", "fine_alignment", "time_received_valid",
                              "gps_received_valid"}
    assert one(ls[5]).heading_true_deg == 26.156
    assert one(ls[6]).heading_true_deg == 41.87
    ths = one(ls[7])
    assert ths.heading_true_deg == 191.75 and ths.extra["ths_mode"] == "A" and ths.valid
    att = one(ls[8])
    assert (att.roll_deg, att.pitch_deg) == (-0.729, 15.705)
    tro = one(ls[9])
    assert (tro.pitch_deg, tro.roll_deg) == (-7.44, -14.22)   # P bow down, B port down
    tro = one(ls[10])
    assert (tro.pitch_deg, tro.roll_deg) == (0.09, -0.12)
    oct_ = one(ls[11])
    assert oct_.heading_true_deg == 80.378
    assert oct_.roll_deg == -0.106 and oct_.pitch_deg == 3.105
    assert oct_.extra["heading_rate_dpm"] == -8.03
    assert oct_.t_sensor == pytest.approx(19 * 3600 + 26 * 60 + 21.4)
    assert (oct_.heave_m, oct_.surge_m, oct_.sway_m) == (0.084, -0.025, 0.013)
    assert oct_.valid
    assert parse_sentence(ls[12]) is None      # LMNIN_ wrong checksum
    assert parse_sentence(ls[13]) is None      # PHLIN wrong checksum
    hdt = one(ls[14])
    assert hdt.heading_true_deg is None        # empty field: no heading, never 0.0


def test_mixed_with_bad_counters():
    parser = OctansNmeaParser(product="phins")
    out = parser.feed(read("nmea/mixed-with-bad.nmea")) + parser.flush()
    c = parser.counters
    assert c["checksum_errors"] == 2 and c["frames"] == 13 and c["sentences"] == 15
    assert c["samples"] == len(out) == 3
    assert sentence_balance(c) and counters_balance(c, parser.buffered)


def test_rot_and_other_talkers():
    rot = one(b"$HEROT,0.0,A*2B")
    assert rot.extra["rate_of_turn_dpm"] == 0.0 and rot.flags == ()
    assert one(b"$GNHDT,244.28,T*13").heading_true_deg == 244.28
    assert one(b"$GNTHS,244.28,A*11").heading_true_deg == 244.28
    assert one(b"$GPHDT,25.50,T*37").heading_true_deg == 25.5
    assert "rot_invalid" in one(sentence("HEROT,1.5,V")).flags


def test_phtro_letters_follow_conventions():
    s = one(sentence("PHTRO,2.00,P,3.00,T"))
    assert (s.pitch_deg, s.roll_deg) == (-2.0, 3.0)
    s = one(sentence("PHTRO,2.00,M,3.00,B"))
    assert (s.pitch_deg, s.roll_deg) == (2.0, -3.0)
    assert parse_sentence(sentence("PHTRO,2.00,X,3.00,B")) is None
    assert parse_sentence(sentence("PHTRO,-2.00,M,3.00,B")) is None   # magnitudes are unsigned


def test_phinf_tables_selectable():
    word = sentence("PHINF,00000007")
    octans = one(word, "octans")
    assert not octans.valid
    assert octans.flags == ("heading_invalid", "roll_invalid", "pitch_invalid")
    phins = one(word, "phins")
    assert phins.valid
    assert phins.flags == ("dvl_received_valid", "gps_received_valid", "depth_received_valid")
    sbg = one(b"$PHINF,08030027*7B", "octans")
    assert set(sbg.flags) == {"heading_invalid", "roll_invalid", "pitch_invalid",
                              "previous_alignment", "serial_input_a_error",
                              "serial_input_b_error", "status_bit_27"}
    assert not one(sentence("PHINF,04000000"), "phins").valid   # HRP_INVALID


def test_hex_fields_are_one_to_eight_digits():
    parser = OctansNmeaParser(product="phins")
    for bad in ("PIXSE,STATUS,000000001,0", "PIXSE,STATUS,,0", "PIXSE,ALGSTS,+1,0",
                "PIXSE,ALGSTS,0x1,0", "PIXSE,STATUS, 1,0", "PHINF,0000_007"):
        parser.feed(sentence(bad))
    parser.feed(sentence("PIXSE,STATUS,0000000A,f"))
    s, = parser.flush()
    assert parser.counters["field_errors"] == 6
    assert s.extra["pixse_status"] == (10, 15)


def test_flags_kept_once_per_cycle_in_order_of_arrival():
    parser = OctansNmeaParser(cycle_leader="HDT")
    parser.feed(sentence("HEHDT,1.0,T") + sentence("HEROT,1.0,V") + sentence("HETHS,1.0,V")
                + sentence("HEROT,2.0,V") + sentence("HETHS,2.0,V"))
    s, = parser.flush()
    assert s.flags == ("rot_invalid", "ths_heading_invalid") and not s.valid


def test_phoct_status_letters_make_invalid():
    line = (b"$PHOCT,01,000201.000,E,00,356.592,E,+000.225,E,+00.039,E,+00.023,T,+00.023,"
            b"+00.016,+00.003,+00.002,-00.001,+00.000,+0001.96*04")
    s = one(line)
    assert not s.valid and "phoct_heading_invalid" in s.flags
    assert s.heading_true_deg == 356.592 and s.pitch_deg == -0.039


def test_ths_invalid_mode():
    s = one(sentence("HETHS,10.00,V"))
    assert not s.valid and s.flags == ("ths_heading_invalid",)


def test_checksum_blind_spots_caught_after_checksum():
    # A NUL, or a character inserted twice, leaves the XOR unchanged.
    good = sentence("HEHDT,5.021,T")
    nul = good.replace(b"5.021", b"5.0\x0021")
    doubled_dot = good.replace(b"5.021", b"5...021")
    doubled_comma = good.replace(b",T", b",,,T")
    doubled_letter = sentence("PHTRO,1.72,M,0.34,T").replace(b",M,", b",MMM,")
    parser = OctansNmeaParser()
    for bad in (nul, doubled_dot, doubled_comma, doubled_letter):
        assert bad[-4:-2] == good[-4:-2] or bad.startswith(b"$PHTRO")
        assert parser.feed(bad) == []
    assert parser.flush() == []
    c = parser.counters
    assert c["checksum_errors"] == 0
    assert c["non_printable"] == 1 and c["field_errors"] == 3 and c["frames"] == 0


def test_range_truncation_too_long_and_garbage():
    data = (b"\x00\xffjunk" + sentence("HEHDT,361.000,T") + b"$HEHDT,5.0"
            + sentence("HEHDT,5.021,T") + b"$" + b"A" * 300 + sentence("HEHDT,6.000,T")
            + b"$HEHDT,7.0")
    parser = OctansNmeaParser(cycle_leader="HDT")
    out = feed_chunks(parser, data, [3, 50, 51, 120])
    assert [s.heading_true_deg for s in out] == [5.021, 6.0]
    c = parser.counters
    assert c["out_of_range"] == 1 and c["truncated"] == 2 and c["too_long"] == 1
    assert c["resyncs"] == 2
    assert sentence_balance(c) and counters_balance(c, parser.buffered)


def test_repeat_rule_and_leader_rule():
    whoi = read("nmea/phins-whoi-atlantis.nmea")
    parser = OctansNmeaParser(product="phins")          # repeat rule
    out = parser.feed(whoi * 3) + parser.flush()
    assert len(out) == 3 and all(s.heading_true_deg == 5.021 and s.roll_deg == 0.34
                                 for s in out)
    uhdas = b"\r\n".join(lines("mixed-with-bad.nmea")[:6]) + b"\r\n"   # PHTRO ... HEHDT
    parser = OctansNmeaParser(product="phins", cycle_leader="PHTRO")
    out = parser.feed(uhdas * 2)
    assert len(out) == 1 and out[0].heading_true_deg == 26.156 and out[0].pitch_deg == 0.48
    assert len(parser.flush()) == 1


@pytest.mark.parametrize("protocol", ["gyrocompas1", "octans_std1", "phins_standard", "phoct"])
def test_encoder_round_trip(protocol):
    truth = AttitudeSample(roll_deg=-12.5, pitch_deg=3.25, heading_true_deg=359.5,
                           surge_m=0.1, sway_m=-0.2, heave_m=0.3, t_sensor=3723.5,
                           heading_std_deg=0.05, roll_std_deg=0.01, pitch_std_deg=0.01)
    data = encode_cycle(truth, protocol) * 2
    parser = OctansNmeaParser(cycle_leader="PHOCT" if protocol == "phoct" else "HDT")
    out = parser.feed(data) + parser.flush()
    assert len(out) == 2
    s = out[0]
    assert s.roll_deg == pytest.approx(-12.5) and s.pitch_deg == pytest.approx(3.25)
    assert s.heading_true_deg == pytest.approx(359.5)
    assert parser.counters["checksum_errors"] == 0 and parser.counters["field_errors"] == 0


def test_large_reads_numpy_framer_and_small_reads_python_framer_agree():
    data = (read("nmea/mixed-with-bad.nmea") + b"\x00garbage$$"
            + read("nmea/phins-whoi-atlantis.nmea")
            + b"$" + b"x" * 250 + read("nmea/phins-standard-bremen.nmea")) * 40
    assert len(data) > 4096 * 10
    whole, small = OctansNmeaParser(product="phins"), OctansNmeaParser(product="phins")
    a = whole.feed(data) + whole.flush()
    b = feed_chunks(small, data, range(0, len(data), 97))
    assert a == b and whole.counters == small.counters
    assert whole.counters["too_long"] == 40 and whole.counters["checksum_errors"] == 80

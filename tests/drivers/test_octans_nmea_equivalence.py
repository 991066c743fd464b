"""OCTANS/PHINS NMEA feed(): every read path gives the same samples and the same counters.

feed() decides per read how to frame and parse it: a clean span of HDT/ROT lines of at least
``column_min_bytes`` goes through the column parse (cycles built from columns), other clean
spans line by line (pure Python below 4096 bytes, numpy checks above), anything with a doubt
through the general framer. These paths must be indistinguishable: for any bytes and any
chunking, the same samples (every field, flag, extra and the order of its keys), returned by
the same feed() calls, and the same counters. The expected counters of the fixed streams were
computed with the parser as it was before these paths existed (general framer only).
"""
import dataclasses
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.framing import counters_balance
from drivers.octans_nmea import (OctansNmeaParser, _heading_sample, encode_cycle, sentence,
                                 status_flags)
from drivers.samples import AttitudeSample
from drvhelp import read

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "200")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class Columns(OctansNmeaParser):
    """Tries the column parse on every clean span, however short; counts when it is used."""

    column_min_bytes = 0

    def __init__(self, **kw):
        super().__init__(**kw)
        self.column_spans = 0

    def _talker_cycles(self, columns, out):
        done = super()._talker_cycles(columns, out)
        self.column_spans += done
        return done


class Lines(OctansNmeaParser):
    """Never the column parse: clean spans line by line."""

    column_min_bytes = 1 << 62


class General(OctansNmeaParser):
    """Only the general framer (the parser as it was before the fast paths)."""

    def _feed_clean(self, span, out):
        return False


PATHS = (OctansNmeaParser, Columns, Lines, General)


def run(cls, data: bytes, size: int | None = None, **config):
    """Feed ``data`` in reads of ``size`` bytes (all at once when None), then flush.
    Returns (the samples of each feed call and of the flush, the parser)."""
    parser = cls(**config)
    size = size or max(len(data), 1)
    per_call = [parser.feed(data[i:i + size]) for i in range(0, len(data), size)]
    per_call.append(parser.flush())
    return per_call, parser


def assert_same(a, b):
    """Same samples from the same calls, same counters; repr also compares extra's key order."""
    (calls_a, pa), (calls_b, pb) = a, b
    assert calls_a == calls_b
    assert repr(calls_a) == repr(calls_b)
    assert pa.counters == pb.counters


def sentence_balance(c):
    return c["sentences"] == (c["frames"] + c["unknown"] + c["checksum_errors"]
                              + c["framing_errors"] + c["field_errors"] + c["out_of_range"])


# -- fixed streams ----------------------------------------------------------------------------

def vectors() -> bytes:
    """The real captures, with garbage, a doubled '$' and a too-long line between them."""
    return (read("nmea/mixed-with-bad.nmea") + b"\x00garbage$$" + read("nmea/phins-whoi-atlantis.nmea")
            + b"$" + b"x" * 250 + read("nmea/phins-standard-bremen.nmea")) * 3


def talker(blemished: bool = True) -> bytes:
    """HDT/ROT lines as a gyrocompass sends them, with one of each blemish in the middle."""
    lines = [sentence(f"HEHDT,{(i * 7.31) % 360:.3f},T") if i % 3 else
             sentence(f"HEROT,{(i % 41) - 20.5:.1f},A") for i in range(600)]
    blemishes = {
        50: sentence("HEHDT,12.000,T")[:-4] + b"00\r\n",        # checksum
        90: b"\x00" + sentence("HEHDT,1.000,T"),                  # garbage byte
        130: sentence("HETHS,10.00,V"),                            # THS, invalid mode
        170: sentence("HEHDT,360.0,T") + sentence("HEHDT,400.0,T"),
        210: sentence("GPHDT,,T") + sentence("HEROT,3.0,V"),       # empty heading, ROT invalid
        250: b"$HEHDT," + b"1" * 300 + b"\r\n",                    # too long
        290: b"$HEHDT,5.0",                                        # truncated by the next '$'
        330: sentence("HEHDT,+5.,T") + sentence("HEHDT,.5,T") + sentence("HEHDT,1.2.3,T"),
        370: sentence("PHTRO,1.00,M,2.00,B") + sentence("PIXSE,HT_STS,FFFD5551"),
        410: b"\r" + sentence("HEHDT,7.000,T") + b"\n\n",           # lone CR, extra LF
    }
    if not blemished:
        blemishes = {}
    return b"".join(blemishes.get(i, b"") + line for i, line in enumerate(lines))


def cycles(damaged: bool = True) -> bytes:
    """OCTANS/PHINS cycles as encode_cycle writes them, every protocol; two of them damaged."""
    out = []
    for i in range(60):
        s = AttitudeSample(roll_deg=(i % 13) - 6.5, pitch_deg=(i % 7) - 3.25,
                           heading_true_deg=(i * 11.7) % 360, surge_m=0.01 * i, heave_m=-0.02 * i,
                           t_sensor=3600.0 + i / 10, heading_std_deg=0.05)
        protocol = ("gyrocompas1", "octans_std1", "phins_standard", "phoct")[i % 4]
        data = encode_cycle(s, protocol, status_word=(0, 7, 1 << 26)[i % 3])
        if damaged and i == 17:
            data = data[:30] + b"\xff" + data[31:]
        if damaged and i == 41:
            data = data.replace(b"\r\n", b"\n", 1)
        out.append(data)
    return b"".join(out)


STREAMS = {"vectors": vectors, "talker": talker, "cycles": cycles}

# Non-zero counters of the whole stream fed at once (product "phins"; the two leader settings
# differ only in samples), and (samples, invalid, sum of headings) per leader setting.
EXPECTED = {
    "vectors": ({"bytes": 4191, "frames": 84, "checksum_errors": 6, "framing_errors": 9,
                 "resyncs": 9, "frame_bytes": 2943, "discarded_bytes": 1044,
                 "separator_bytes": 204, "sentences": 111, "unknown": 12, "truncated": 6,
                 "too_long": 3},
                {None: (15, 0, 1259.658), "HDT": (16, 0, 684.408)}),
    "talker": ({"bytes": 12451, "frames": 609, "checksum_errors": 1, "framing_errors": 2,
                "resyncs": 6, "out_of_range": 1, "frame_bytes": 10850, "discarded_bytes": 370,
                "separator_bytes": 1231, "sentences": 615, "unknown": 1, "field_errors": 1,
                "truncated": 1, "too_long": 1, "invalid": 1},
               {None: (406, 1, 70607.82), "HDT": (407, 1, 70607.82)}),
    "cycles": ({"bytes": 7125, "frames": 209, "checksum_errors": 1, "resyncs": 1,
                "frame_bytes": 6683, "discarded_bytes": 23, "separator_bytes": 419,
                "sentences": 210, "invalid": 10},
               {None: (45, 10, 7524.0), "HDT": (45, 10, 7524.0)}),
}


@pytest.mark.parametrize("leader", [None, "HDT"])
@pytest.mark.parametrize("name", sorted(STREAMS))
@pytest.mark.parametrize("cls", PATHS, ids=lambda c: c.__name__)
def test_fixed_streams_give_the_counters_of_the_general_framer(cls, name, leader):
    counters, per_leader = EXPECTED[name]
    n_samples, n_invalid, heading_sum = per_leader[leader]
    calls, parser = run(cls, STREAMS[name](), product="phins", cycle_leader=leader)
    samples = [s for call in calls for s in call]
    c = parser.counters
    assert {k: v for k, v in c.items() if v and k not in ("samples", "invalid")} == \
        {k: v for k, v in counters.items() if k != "invalid"}
    assert (c["samples"], c["invalid"]) == (n_samples, n_invalid) == \
        (len(samples), sum(not s.valid for s in samples))
    assert sum(s.heading_true_deg or 0.0 for s in samples) == pytest.approx(heading_sum)
    assert sentence_balance(c) and counters_balance(c, parser.buffered)


def test_talker_stream_blemishes_land_in_their_samples():
    calls, _ = run(Columns, talker(), 4096, product="phins", cycle_leader="HDT")
    samples = [s for call in calls for s in call]
    assert samples[0] == AttitudeSample(extra={"rate_of_turn_dpm": -20.5, "sentences": ["ROT"]})
    assert samples[-1] == AttitudeSample(heading_true_deg=58.69, extra={"sentences": ["HDT"]})
    ths = samples[87]
    assert not ths.valid and ths.flags == ("ths_heading_invalid",)
    assert ths.extra == {"rate_of_turn_dpm": -14.5, "ths_mode": "V",
                         "sentences": ["HDT", "ROT", "THS"]}
    rot_v = samples[143]
    assert rot_v.valid and rot_v.flags == ("rot_invalid",) and rot_v.heading_true_deg is None
    assert rot_v.extra == {"rate_of_turn_dpm": -15.5, "sentences": ["HDT", "ROT", "ROT"]}


# -- every chunking, every path ---------------------------------------------------------------

@pytest.mark.parametrize("leader", [None, "HDT", "ROT", "PHTRO"])
@pytest.mark.parametrize("name", ["vectors", "talker", "clean talker", "cycles", "clean cycles"])
def test_every_chunking_and_path_gives_the_same_result(name, leader):
    data = {"clean talker": lambda: talker(blemished=False),
            "clean cycles": lambda: cycles(damaged=False)}.get(name, STREAMS.get(name))()
    config = {"product": "phins", "cycle_leader": leader}
    reference = run(General, data, **config)
    reference_samples = [s for call in reference[0] for s in call]
    for size in (None, 1, 7, 125, 256, 1000, 4096):
        for cls in PATHS:
            calls, parser = run(cls, data, size, **config)
            # whatever the path, the same total; for the same reads, the same calls
            assert [s for call in calls for s in call] == reference_samples
            assert parser.counters == reference[1].counters
            assert_same((calls, parser), run(General, data, size, **config))


@pytest.mark.parametrize("leader", [None, "HDT", "ROT"])
def test_the_column_path_is_taken_for_clean_hdt_rot_reads(leader):
    data = talker(blemished=False)
    for size in (300, 4096, None):
        calls, parser = run(Columns, data, size, cycle_leader=leader)
        assert parser.column_spans == -(-len(data) // (size or len(data)))   # every read
        assert_same((calls, parser), run(General, data, size, cycle_leader=leader))
    # a read with a blemish, or of one sentence (never a whole cycle), goes line by line
    calls, parser = run(Columns, talker(), 4096, cycle_leader=leader)
    assert 0 < parser.column_spans < len(talker()) // 4096      # the clean reads at the end
    calls, parser = run(Columns, data[:2000], 1, cycle_leader=leader)
    assert parser.column_spans == 0


def test_per_cycle_reads_as_the_simulator_writes_them():
    """One read per OCTANS cycle (octans_std1, 5 sentences): a cycle is complete when the next
    one starts, so each read returns the previous cycle."""
    reads = [encode_cycle(AttitudeSample(roll_deg=0.5 * i, pitch_deg=-0.25 * i,
                                         heading_true_deg=(10.0 * i) % 360,
                                         surge_speed_mps=0.01 * i), "octans_std1")
             for i in range(40)]
    fast, general = OctansNmeaParser(), General()
    for i, data in enumerate(reads):
        got = fast.feed(data)
        assert got == general.feed(data)
        assert len(got) == (i > 0)
        if got:
            assert got[0].heading_true_deg == pytest.approx((10.0 * (i - 1)) % 360)
            assert got[0].extra["sentences"] == ["HDT", "PHTRO", "PHLIN", "PHSPD", "PHINF"]
    assert fast.flush() == general.flush()
    assert fast.counters == general.counters and fast.counters["samples"] == 40


# -- random streams -----------------------------------------------------------------------------

ADDRESSES = ["HEHDT", "GPHDT", "GNHDT", "HEROT", "TIROT", "HETHS", "PHHDT", "H*HDT", "HEHDTX"]
ODD_NUMBERS = ["", "0", "360", "360.0", "360.5", "400", "-0.0", "-5", "+5.", ".5", "5.", "1.2.3",
               ".", "+", "-", "1e5", "007.5", " 5", "1_0", "inf"]
GOOD_LINE = st.one_of(
    st.floats(0, 359.999).map(lambda x: sentence(f"HEHDT,{x:.3f},T")),
    st.floats(-720, 720).map(lambda x: sentence(f"HEROT,{x:.1f},A")),
    st.floats(0, 359.99).map(lambda x: sentence(f"GPHDT,{x:.2f},T")))
ODD_LINE = st.one_of(
    st.builds(lambda a, n, l: sentence(f"{a},{n},{l}"), st.sampled_from(ADDRESSES),
              st.one_of(st.sampled_from(ODD_NUMBERS), st.floats(-720, 720).map(str)),
              st.sampled_from(["T", "A", "V", "S", "M", "TT", ""])),
    st.sampled_from([sentence("PHTRO,1.00,M,2.00,B"), sentence("PHINF,00000007"),
                     sentence("HEHDT,1,T,x"), sentence("HEHDT,5.0" + "0" * 190 + ",T")]))
DAMAGE = st.sampled_from([b"\x00", b"$", b"\r", b"\n", b"*", b",", b"\xff", b"$HEHDT,1", b"7"])


@st.composite
def talker_streams(draw):
    """Mostly good HDT/ROT lines, so that many reads are clean spans with one odd line in them
    (the column path must then give way), sometimes damaged bytes."""
    n = draw(st.integers(1, 250))
    odd = draw(st.lists(st.integers(0, n - 1), max_size=3))
    lines = [draw(ODD_LINE if i in odd else GOOD_LINE) for i in range(n)]
    data = bytearray(b"".join(lines))
    for position, damage in draw(st.lists(st.tuples(st.floats(0, 1), DAMAGE), max_size=2)):
        i = int(position * len(data))
        data[i:i + draw(st.integers(0, 2))] = damage
    return bytes(data)


@FUZZ
@given(data=talker_streams(), size=st.sampled_from([None, 1, 19, 64, 256, 300, 700, 4096]),
       leader=st.sampled_from([None, "HDT", "ROT", "THS"]), max_line=st.sampled_from([20, 200]))
def test_random_talker_streams_same_on_every_path(data, size, leader, max_line):
    config = {"cycle_leader": leader, "max_line": max_line}
    reference = run(General, data, size, **config)
    for cls in (OctansNmeaParser, Columns, Lines):
        assert_same(run(cls, data, size, **config), reference)
    whole = run(Columns, data, **config)
    assert [s for call in whole[0] for s in call] == [s for call in reference[0] for s in call]
    assert whole[1].counters == reference[1].counters
    c = whole[1].counters
    assert sentence_balance(c) and counters_balance(c, 0) and c["bytes"] == len(data)


@FUZZ
@given(data=talker_streams(), cuts=st.lists(st.integers(0, 20000), max_size=10))
def test_random_cuts_same_as_whole_buffer(data, cuts):
    whole, parser = run(OctansNmeaParser, data, cycle_leader="HDT")
    chunked = OctansNmeaParser(cycle_leader="HDT")
    got, prev = [], 0
    for cut in sorted(c for c in set(cuts) if c < len(data)) + [len(data)]:
        got += chunked.feed(data[prev:cut])
        prev = cut
    got += chunked.flush()
    assert got == [s for call in whole for s in call]
    assert chunked.counters == parser.counters


def clean_talker_with(*bodies: str, at: int = 100) -> bytes:
    lines = [sentence(f"HEHDT,{(i * 7.31) % 360:.3f},T") if i % 3 else
             sentence(f"HEROT,{(i % 41) - 20.5:.1f},A") for i in range(200)]
    return b"".join(lines[:at]) + b"".join(map(sentence, bodies)) + b"".join(lines[at:])


@pytest.mark.parametrize("leader", [None, "HDT"])
@pytest.mark.parametrize("bodies", [
    ("HEHDT,360.0,T",), ("HEHDT,360,T", "HEROT,360.0,A"), ("HEROT,3.0,V",), ("HETHS,10.0,A",),
    ("HEHDT,-0.0,T",), ("HEHDT,-5,T",), ("HEHDT,+5,T",), ("HEHDT,400,T",), ("PHHDT,1.0,T",),
    ("HEHDT,,T",), ("HEHDT,1.2.3,T",), ("HEROT,.,A",), ("HEROT,+1.5,A",), ("HEHDT,0,T",)])
def test_one_odd_line_in_a_clean_span(bodies, leader):
    """A clean span that is all HDT/ROT but one line: the column path either takes the line
    exactly as the handlers do (360 -> 0, signed rates) or leaves the span to them."""
    data = clean_talker_with(*bodies)
    for size in (None, 1000):
        fast = run(Columns, data, size, cycle_leader=leader)
        assert_same(fast, run(General, data, size, cycle_leader=leader))
    samples = [s for call in fast[0] for s in call]
    if bodies[0].startswith("HEHDT,360"):
        assert fast[1].column_spans and 0.0 in [s.heading_true_deg for s in samples]
        assert 360.0 not in [s.heading_true_deg for s in samples]


@pytest.mark.parametrize("leader", [None, "HDT", "ROT"])
def test_pending_cycle_and_lost_state_carry_into_the_column_path(leader):
    """Reads that end in the middle of a cycle, in any phase, each after discarded bytes: the
    next read's column path continues the pending cycle and counts the resync."""
    lines = talker(blemished=False).split(b"\r\n")[:-1]
    lines = [line + b"\r\n" for line in lines]
    for cut in range(20, 26):
        reads = [b"junk" + b"".join(lines[:cut]), b"\x00" + b"".join(lines[cut:cut + 61]),
                 b"".join(lines[cut + 61:])]
        fast, general = Columns(cycle_leader=leader), General(cycle_leader=leader)
        for chunk in reads:
            assert fast.feed(chunk) == general.feed(chunk)
        assert fast.flush() == general.flush()
        assert fast.counters == general.counters and fast.counters["resyncs"] == 2
        assert fast.column_spans == 3


def test_repeat_rule_across_reads_in_the_column_path():
    """Repeat rule (no leader): a read starting ROT HDT ROT after a pending [HDT] cycle: the
    first ROT belongs to the pending cycle, the HDT starts a new one."""
    rot_hdt = [sentence("HEROT,1.5,A"), sentence("HEHDT,10.000,T")] * 30
    reads = [sentence("HEHDT,5.000,T"), b"".join(rot_hdt)]
    fast, general = Columns(), General()
    outs = [(fast.feed(r), general.feed(r)) for r in reads]
    assert all(a == b for a, b in outs) and fast.column_spans == 1
    first = outs[1][0][0]
    assert first.heading_true_deg == 5.0 and first.extra == {"rate_of_turn_dpm": 1.5,
                                                              "sentences": ["HDT", "ROT"]}
    assert fast.flush() == general.flush() and fast.counters == general.counters


class Framed(OctansNmeaParser):
    """Counts what reaches the general framer."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.framed = 0

    def _feed_framed(self, buf, out):
        self.framed += len(buf)
        return super()._feed_framed(buf, out)


@pytest.mark.parametrize("protocol", ["gyrocompas1", "octans_std1", "phins_standard", "phoct"])
def test_clean_reads_never_reach_the_general_framer(protocol):
    """Whole clean sentences per read (the live case, one cycle per read) are framed by the
    clean-span checks alone; only the incomplete sentence at the end of a read is left to the
    general framer (it keeps it buffered)."""
    reads = [encode_cycle(AttitudeSample(roll_deg=i / 7, pitch_deg=-i / 9, heading_true_deg=i),
                          protocol) for i in range(300)]
    parser = Framed()
    for data in reads:
        parser.feed(data)
    assert parser.framed == 0 and parser.counters["frames"] == b"".join(reads).count(b"$")
    data, parser = b"".join(reads), Framed()
    for i in range(0, len(data), 4096):
        parser.feed(data[i:i + 4096])
    assert parser.framed <= 200 * (len(data) // 4096)   # at most the partial line of a read
    assert parser.counters["checksum_errors"] == parser.counters["framing_errors"] == 0


# -- pieces -------------------------------------------------------------------------------------

def test_sample_maker_gives_what_the_class_gives():
    extra = {"rate_of_turn_dpm": 1.5, "sentences": ["HDT", "ROT"]}
    made, built = _heading_sample(12.5, extra), AttitudeSample(heading_true_deg=12.5, extra=extra)
    assert type(made) is AttitudeSample and made == built
    for f in dataclasses.fields(AttitudeSample):
        assert getattr(made, f.name) == getattr(built, f.name), f.name
    assert _heading_sample(None, {}).flags == () and _heading_sample(None, {}).valid is True


def test_pixse_without_subtype_does_not_hide_the_others():
    parser = OctansNmeaParser(product="phins")
    parser.feed(sentence("PIXSE") + sentence("PIXSE,ATITUD,1.0,-2.0") + sentence("PIXSE"))
    s, = parser.flush()
    assert (s.roll_deg, s.pitch_deg) == (1.0, 2.0) and parser.counters["unknown"] == 2


def test_status_flags_gives_a_fresh_list_each_call():
    flags, invalid = status_flags(7, "octans")
    flags.append("mine")
    assert status_flags(7, "octans") == (["heading_invalid", "roll_invalid", "pitch_invalid"],
                                          True)
    assert status_flags(1 << 26, "phins") == (["hrp_invalid"], True)

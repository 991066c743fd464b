"""OCTANS/PHINS NMEA: ``feed_reads`` against the per-read loop it stands for.

    for i in range(n):
        if flush_before[i]: out += [(s, i - 1) for s in parser.flush()]
        out += [(s, i) for s in parser.feed(read_i)]

must give the same samples (==, repr, the order of their fields and of ``extra``), the same read
for each, the same counters and the same state after (what a following feed() and flush() give).
Streams: encode_cycle cycles of every protocol, split into reads of whole cycles, of several
cycles or at random bytes, random flushes, random damage, every cycle leader, both products,
and a parser that already holds a pending cycle, a partial sentence or a lost state.
"""
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.octans_nmea import OctansNmeaParser, encode_cycle, sentence
from drivers.samples import AttitudeSample

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "200")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
PROTOCOLS = ("octans_std1", "gyrocompas1", "phins_standard", "phoct")
LEADERS = (None, "HDT", "PHTRO", "PHLIN", "PHSPD", "PHINF", "PHOCT", "PIXSE,ATITUD", "ROT")
# status words: none, flags only, invalid (OCTANS bits 0-2, PHINS bit 26), unknown bits
STATUS = (0, 0x10, 0x20, 0x7, 0x1, 0x04000000, 0x20000000, 0x80000000, 0x00800000)


def loop(parser, data, ends, flush_before):
    """The per-read loop feed_reads stands for."""
    out, reads, flushed, prev = [], [], [], 0
    for i, end in enumerate(ends):
        if flush_before[i]:
            got = parser.flush()
            out += got
            reads += [i - 1] * len(got)
            flushed += [True] * len(got)
        got = parser.feed(data[prev:end])
        out += got
        reads += [i] * len(got)
        flushed += [False] * len(got)
        prev = end
    return out, reads, flushed


def fields(samples):
    """What == and repr do not see: the order of the fields set and of extra."""
    return [(list(vars(s)), list(s.extra.items())) for s in samples]


def assert_same_as_loop(data, ends, flush_before, before=b"", after=b"", parser=None,
                        min_run_reads=1, **config):
    """feed_reads against the loop; ``min_run_reads`` 1 (unless told): even one clean read
    takes the paths without feed()."""
    make = parser or OctansNmeaParser
    bulk, slow = make(**config), make(**config)
    bulk.min_run_reads = min_run_reads
    assert bulk.feed(before) == slow.feed(before)
    got, got_reads, got_flushed = bulk.feed_reads(data, ends, flush_before)
    want, want_reads, want_flushed = loop(slow, data, list(ends), list(flush_before))
    assert got == want
    assert repr(got) == repr(want)
    assert fields(got) == fields(want)
    assert got_reads == want_reads and got_flushed == want_flushed
    assert bulk.counters == slow.counters
    assert (bulk._buf, bulk._lost, bulk._cycle, bulk._sentences) == \
        (slow._buf, slow._lost, slow._cycle, slow._sentences)
    # the state after: what follows comes out the same
    tail_got, tail_want = bulk.feed(after), slow.feed(after)
    assert tail_got == tail_want and fields(tail_got) == fields(tail_want)
    end_got, end_want = bulk.flush(), slow.flush()
    assert end_got == end_want and fields(end_got) == fields(end_want)
    assert bulk.counters == slow.counters
    return got, got_reads


def cycle_bytes(i: int, protocol: str, status: int = 0) -> bytes:
    t = i / 10
    return encode_cycle(AttitudeSample(
        roll_deg=3.0 * np.sin(0.7 * t), pitch_deg=1.5 * np.sin(0.4 * t + 1.0),
        heading_true_deg=(40.0 + 5.0 * np.sin(0.05 * t)) % 360,
        surge_m=0.1 * np.cos(t), heave_m=-0.2 * np.sin(t),
        surge_speed_mps=0.2 * np.sin(0.3 * t), sway_speed_mps=0.1 * np.cos(0.3 * t),
        heave_speed_mps=0.3 * np.sin(0.9 * t), heading_std_deg=0.01 * (i % 3) or None,
        t_sensor=3600.0 + t), protocol, status_word=status)


def typical(n: int, protocol: str = "octans_std1", status=lambda i: 0):
    reads = [cycle_bytes(i, protocol, status(i)) for i in range(n)]
    return b"".join(reads), np.cumsum([len(r) for r in reads]), [True] * n


# -- fixed cases ------------------------------------------------------------------------------

@pytest.mark.parametrize("leader", LEADERS)
@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_one_cycle_a_read_a_flush_before_each(protocol, leader):
    data, ends, flush = typical(60, protocol, status=lambda i: STATUS[i % len(STATUS)])
    samples, reads = assert_same_as_loop(data, ends, flush, cycle_leader=leader,
                                         after=cycle_bytes(99, protocol))
    if leader is None:                    # one sample per read, given to it
        assert reads == list(range(59))
        assert len(samples) == 59


@pytest.mark.parametrize("product", ["octans", "phins"])
def test_typical_reads_take_the_regex_path_not_feed(product, monkeypatch):
    data, ends, flush = typical(200, status=lambda i: STATUS[i % len(STATUS)])
    fed, real_feed = [], OctansNmeaParser.feed

    def feed(self, chunk):
        fed.append(chunk)
        return real_feed(self, chunk)

    monkeypatch.setattr(OctansNmeaParser, "feed", feed)
    samples, reads, flushed = OctansNmeaParser(product=product).feed_reads(data, ends, flush)
    assert fed == []
    monkeypatch.undo()
    assert_same_as_loop(data, ends, flush, product=product)
    assert reads == list(range(199))
    assert [s.extra["status_word"] for s in samples] == \
        [STATUS[i % len(STATUS)] for i in range(199)]


def test_a_pending_cycle_from_before_goes_to_read_minus_one():
    data, ends, flush = typical(5)
    got, reads = assert_same_as_loop(data, ends, flush, before=cycle_bytes(7, "octans_std1"))
    assert reads[0] == -1 and reads[1:] == [0, 1, 2, 3]
    assert got[0].heading_true_deg == pytest.approx((40.0 + 5.0 * np.sin(0.035)) % 360, abs=1e-3)
    # no flush before read 0: the first sentence's repeat closes it, in read 0
    _, reads = assert_same_as_loop(data, ends, [False] + flush[1:],
                                   before=cycle_bytes(7, "octans_std1"))
    assert reads[0] == 0


@pytest.mark.parametrize("before", [b"", b"$HEHDT,1", b"garbage\r\n", b"$HEHDT,1.0,T*00\r\n",
                                    sentence("PHTRO,1.0,M,2.0,T") + b"$PHL"])
@pytest.mark.parametrize("flush0", [True, False])
def test_the_state_before_carries_in(before, flush0):
    data, ends, flush = typical(30)
    flush[0] = flush0
    assert_same_as_loop(data, ends, flush, before=before)


def test_no_reads_and_empty_reads():
    assert OctansNmeaParser().feed_reads(b"", [], []) == ([], [], [])
    data, ends, _ = typical(10)
    ends = np.repeat(ends, 3)              # every read followed by two empty ones
    assert_same_as_loop(data, ends, [True] * len(ends))
    assert_same_as_loop(data, ends, [i % 3 == 0 for i in range(len(ends))])
    assert_same_as_loop(b"", [0, 0], [True, True], before=cycle_bytes(1, "octans_std1"))


def test_bad_arguments_raise():
    p = OctansNmeaParser()
    with pytest.raises(ValueError):
        p.feed_reads(b"abc", [1, 2], [True, True])          # last end is not len(data)
    with pytest.raises(ValueError):
        p.feed_reads(b"abc", [2, 1, 3], [True] * 3)         # decreasing
    with pytest.raises(ValueError):
        p.feed_reads(b"abc", [3], [True, False])            # lengths differ


def test_odd_values_in_typical_reads():
    """Reads of the usual shape whose values the handlers refuse or treat specially."""
    odd = [sentence(b) for b in ("HEHDT,360.0,T", "HEHDT,360.5,T", "HEHDT,1.2.3,T", "HEHDT,.,T",
                                 "HEHDT,,T", "PHTRO,90.5,M,1.0,T", "PHTRO,1.0,P,180.5,B",
                                 "PHTRO,-1.0,M,1.0,T", "PHLIN,1-2,0,0", "PHLIN,+1,-2,.5",
                                 "PHINF,0000000G", "PHINF,0000007", "PHINF,00000007",
                                 "GPHDT,10.0,T", "PHSPD,1,2,3,4", "PHXYZ,1")]
    reads = []
    for i in range(40):
        r = cycle_bytes(i, "octans_std1").split(b"\r\n")
        if i % 3 == 1:
            k = i % 5
            r[k] = odd[i % len(odd)].rstrip(b"\r\n")
        reads.append(b"\r\n".join(r))
    ends = np.cumsum([len(r) for r in reads])
    data = b"".join(reads)
    for leader in LEADERS:
        assert_same_as_loop(data, ends, [True] * 40, cycle_leader=leader)


class Watching(OctansNmeaParser):
    """A subclass that watches _add: it must see every good sentence (no regex path)."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.seen = []

    def _add(self, key, values, out):
        self.seen.append(key)
        super()._add(key, values, out)


def test_a_subclass_watching_add_sees_every_sentence():
    data, ends, flush = typical(20)
    bulk = Watching()
    bulk.feed_reads(data, ends, flush)
    slow = Watching()
    loop(slow, data, ends, flush)
    assert bulk.seen == slow.seen and len(bulk.seen) == 100
    assert_same_as_loop(data, ends, flush, parser=Watching)


# -- random streams ---------------------------------------------------------------------------

@st.composite
def streams(draw):
    protocol = draw(st.sampled_from(PROTOCOLS))
    mixed = draw(st.booleans())
    n = draw(st.integers(0, 30))
    cycles = [cycle_bytes(draw(st.integers(0, 10_000)),
                          draw(st.sampled_from(PROTOCOLS)) if mixed else protocol,
                          draw(st.sampled_from(STATUS))) for _ in range(n)]
    # reads: one cycle each, several cycles each, cut at random bytes or around line ends
    split = draw(st.sampled_from(["cycle", "several", "bytes", "line ends"]))
    if split == "cycle":
        reads = cycles
    elif split == "several":
        reads, k = [], 0
        while k < len(cycles):
            m = draw(st.integers(0, 4))
            reads.append(b"".join(cycles[k:k + m]))
            k += m
    else:
        whole = b"".join(cycles)
        if split == "bytes" or not whole:
            cuts = draw(st.lists(st.integers(0, len(whole)), max_size=40))
        else:                             # just before or after a CR, after an LF
            lf = [k for k in range(len(whole)) if whole[k] == 10]
            cuts = [k + draw(st.integers(-1, 1)) for k in
                    draw(st.lists(st.sampled_from(lf), max_size=40))]
        cuts = sorted(cuts)
        reads = [whole[a:b] for a, b in zip([0] + cuts, cuts + [len(whole)])]
    # damage: bit flips, garbage bursts, dropped or truncated bytes, in none, few or many reads
    damaged = []
    rate = draw(st.sampled_from([0, 1, 4]))
    for r in reads:
        kind = draw(st.sampled_from(["none"] * 4 + ["flip", "garbage", "drop", "truncate"][:rate]))
        if r and kind == "flip":
            k = draw(st.integers(0, len(r) - 1))
            r = r[:k] + bytes([r[k] ^ (1 << draw(st.integers(0, 7)))]) + r[k + 1:]
        elif kind == "garbage":
            k = draw(st.integers(0, len(r)))
            r = r[:k] + draw(st.binary(min_size=1, max_size=20)) + r[k:]
        elif r and kind == "drop":
            k = draw(st.integers(0, len(r) - 1))
            r = r[:k] + r[k + draw(st.integers(1, 8)):]
        elif r and kind == "truncate":
            r = r[:draw(st.integers(0, len(r) - 1))]
        damaged.append(r)
    pattern = draw(st.sampled_from(["all", "none", "random"]))
    flush = ([True] * len(damaged) if pattern == "all" else [False] * len(damaged)
             if pattern == "none" else draw(st.lists(st.booleans(), min_size=len(damaged),
                                                     max_size=len(damaged))))
    return b"".join(damaged), np.cumsum([len(r) for r in damaged], dtype=np.int64), flush


prefixes = st.sampled_from([b"", b"$HEHDT,1", b"$PH", b"xx", b"\r",
                            encode_cycle(AttitudeSample(heading_true_deg=1.0), "octans_std1"),
                            encode_cycle(AttitudeSample(heading_true_deg=1.0), "phoct")[:40],
                            sentence("HEHDT,1.0,T")[:-1], b"$HEHDT,1.0,T*00\r\n"])


@given(streams(), st.sampled_from(LEADERS), st.sampled_from(["octans", "phins"]),
       st.sampled_from([200, 200, 60, 30]), prefixes, prefixes, st.sampled_from([1, 1, 4]))
@FUZZ
def test_random_streams_same_as_the_loop(stream, leader, product, max_line, before, after,
                                         min_run_reads):
    data, ends, flush = stream
    assert_same_as_loop(data, ends, flush, before=before, after=after, cycle_leader=leader,
                        product=product, max_line=max_line, min_run_reads=min_run_reads)


@given(streams(), st.sampled_from(LEADERS), st.integers(0, 1000))
@FUZZ
def test_random_streams_with_talker_columns(stream, leader, column_min_bytes):
    """feed() may take the HDT/ROT column path on some reads: the same."""
    data, ends, flush = stream

    class Columns(OctansNmeaParser):
        pass

    Columns.column_min_bytes = column_min_bytes
    assert_same_as_loop(data, ends, flush, cycle_leader=leader, parser=Columns)


@given(st.lists(st.sampled_from([sentence("HEHDT,10.5,T"), sentence("HEROT,1.5,A"),
                                 sentence("GPHDT,360.0,T"), sentence("HETHS,10.0,V"),
                                 sentence("PHTRO,1.0,M,2.0,T"), sentence("PHINF,00000001"),
                                 sentence("PIXSE,ATITUD,1.0,2.0"), sentence("PHOCT,01"),
                                 b"\n", b"\r\n", b"$", b"*", b"\x00"]), max_size=60),
       st.lists(st.integers(0, 3000), max_size=30), st.lists(st.booleans(), max_size=31),
       st.sampled_from(LEADERS))
@FUZZ
def test_random_sentence_mixtures(pieces, cuts, flush, leader):
    data = b"".join(pieces)
    cuts = sorted(c for c in cuts if c <= len(data)) + [len(data)]
    flush = (flush + [True] * len(cuts))[:len(cuts)]
    assert_same_as_loop(data, np.array(cuts), flush, cycle_leader=leader)


@pytest.mark.parametrize("every", [2, 7, 50])
@pytest.mark.parametrize("odd", ["range", "shape", "checksum", "split"])
def test_long_streams_with_odd_reads_now_and_then(every, odd):
    """Runs of the regex path broken by reads it cannot take (a value out of range, another
    shape, a bad checksum, a read cut in two), at the default min_run_reads too."""
    reads = []
    for i in range(600):
        r = cycle_bytes(i, "octans_std1", STATUS[i % len(STATUS)])
        if i % every == every - 1:
            rest = r.split(b"\r\n", 1)[1]
            if odd == "range":
                r = sentence("HEHDT,361.0,T") + rest
            elif odd == "shape":
                r = sentence("HEHDT,,T") + rest
            elif odd == "checksum":
                r = r.replace(b"$HEHDT,", b"$HEHDT,1", 1)
            else:
                reads.append(r[:30])
                r = r[30:]
        reads.append(r)
    data = b"".join(reads)
    ends = np.cumsum([len(r) for r in reads])
    for min_run_reads in (1, 4):
        assert_same_as_loop(data, ends, [True] * len(reads), min_run_reads=min_run_reads)
        assert_same_as_loop(data, ends, [i % 3 > 0 for i in range(len(reads))],
                            min_run_reads=min_run_reads)

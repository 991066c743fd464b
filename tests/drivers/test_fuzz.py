"""Property-based fuzzing of every driver: random bytes, mutations of valid streams, chunking.

Properties: feeding never raises; every valid frame no mutation touched is recovered; the
counters add up (every byte in a frame, discarded, a separator, or still buffered; every NMEA
sentence candidate in exactly one outcome); any chunking gives the same samples and counters.
"""
import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import registry
from drivers.framing import counters_balance
from drivers.imu_can import ImuCanEncoder, encode_raw_record
from drivers.kvh1750 import Kvh1750Encoder
from drivers.octans_nmea import OctansNmeaParser, sentence
from drivers.octans_stdbin import encode_sample
from drivers.samples import AttitudeSample
from drivers.stim300 import Stim300Encoder
from drvhelp import feed_chunks

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "200")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
CONFIGS = {"stim300": {"datagram": 0x93}, "kvh1750": {}, "imu-can": {"variant": "fd"},
           "octans-nmea": {"cycle_leader": "HDT"}, "octans-stdbin": {}}
N = 24


def make(name):
    return registry.create(name, CONFIGS[name])


def _frames(name):
    """(list of frame bytes, identity of each frame as the parser reports it)."""
    rng = np.random.default_rng(7)
    if name == "stim300":
        enc = Stim300Encoder(datagram=0x93)
        rows = [enc.encode(rng.normal(0, 1e-4, 3), rng.normal(0, 1e-3, 3), counter=i)
                for i in range(N)]
        return rows, list(range(N))
    if name == "kvh1750":
        enc = Kvh1750Encoder()
        return [enc.encode(rng.normal(0, 1e-4, 3), rng.normal(0, 1e-3, 3), i)
                for i in range(N)], list(range(N))
    if name == "octans-nmea":
        headings = [i * 7.25 + 0.5 for i in range(N)]
        return [sentence(f"HEHDT,{h:.3f},T") for h in headings], headings
    if name == "octans-stdbin":
        return [encode_sample(AttitudeSample(roll_deg=1.0, pitch_deg=-2.0,
                                             heading_true_deg=10.0 + i), version=3 + i % 3,
                              counter=i) for i in range(N)], list(range(N))
    enc = ImuCanEncoder(variant="fd")
    return [b"".join(encode_raw_record(a, d, fd) for a, d, fd in
                     enc.encode((1e-6 * i, 0, 0), (0, 0, 0.05), i)) for i in range(N)], \
        list(range(N))


def identity(name, sample):
    if name == "octans-nmea":
        return sample.heading_true_deg
    if name == "octans-stdbin":
        return sample.extra["header"]["counter"]
    return sample.counter


FRAMES = {name: _frames(name) for name in CONFIGS}
SYNC_BYTES = [b"$", b"*", b"\r\n", b",", b"IX\x03", b"AN\x03", b"\xfe\x81\xff\x55", b"\x93",
              b"\x00", b"HEHDT"]


def check_counters(name, parser, samples):
    c = parser.counters
    assert counters_balance(c, parser.buffered)
    assert c["samples"] == len(samples)
    assert c["invalid"] <= c["samples"]
    if name == "octans-nmea":
        assert c["sentences"] == (c["frames"] + c["unknown"] + c["checksum_errors"]
                                  + c["framing_errors"] + c["field_errors"] + c["out_of_range"])
    elif name != "imu-can":
        assert c["samples"] <= c["frames"]


@FUZZ
@given(name=st.sampled_from(sorted(CONFIGS)),
       data=st.lists(st.one_of(st.binary(max_size=64), st.sampled_from(SYNC_BYTES)),
                     max_size=60).map(b"".join),
       cuts=st.lists(st.integers(0, 4000), max_size=8))
def test_random_bytes_never_raise_and_counters_add_up(name, data, cuts):
    parser = make(name)
    samples = feed_chunks(parser, data, [c for c in cuts if c < len(data)])
    assert parser.buffered == 0
    check_counters(name, parser, samples)
    assert parser.counters["bytes"] == len(data)


mutation = st.tuples(st.sampled_from(["flip", "insert", "delete", "replace"]),
                     st.floats(0, 1, exclude_max=True), st.integers(0, 255),
                     st.one_of(st.binary(min_size=1, max_size=12), st.sampled_from(SYNC_BYTES)))


def mutate(frames, mutations):
    """Apply mutations in order; returns (bytes, indices of the frames they touched).

    Every byte carries the index of the frame it came from (None for inserted bytes), so
    overlapping edits are attributed correctly.
    """
    data = bytearray(b"".join(frames))
    origin = [i for i, f in enumerate(frames) for _ in f]
    touched = set()
    for kind, where, value, payload in mutations:
        if not data:
            break
        pos = int(where * len(data))
        if kind in ("flip", "replace"):
            new = data[pos] ^ (1 << (value % 8)) if kind == "flip" else value
            if new != data[pos] and origin[pos] is not None:
                touched.add(origin[pos])
            data[pos] = new
        elif kind == "insert":
            left = origin[pos - 1] if pos > 0 else None
            if left is not None and left == origin[pos]:   # strictly inside one frame
                touched.add(left)
            data[pos:pos] = payload
            origin[pos:pos] = [None] * len(payload)
        else:
            end = min(len(data), pos + 1 + value % 16)
            touched.update(o for o in origin[pos:end] if o is not None)
            del data[pos:end]
            del origin[pos:end]
    return bytes(data), touched


@FUZZ
@given(name=st.sampled_from(["stim300", "kvh1750", "octans-nmea", "octans-stdbin"]),
       mutations=st.lists(mutation, min_size=1, max_size=6),
       cuts=st.lists(st.integers(0, 20000), max_size=6))
def test_untouched_frames_are_recovered(name, mutations, cuts):
    frames, ids = FRAMES[name]
    data, touched = mutate(frames, mutations)
    parser = make(name)
    samples = feed_chunks(parser, data, [c for c in cuts if c < len(data)])
    got = {identity(name, s) for s in samples}
    expected = {ids[i] for i in range(len(frames)) if i not in touched}
    assert expected <= got
    check_counters(name, parser, samples)


@FUZZ
@given(name=st.sampled_from(sorted(CONFIGS)),
       mutations=st.lists(mutation, max_size=4),
       cuts=st.lists(st.integers(0, 20000), min_size=1, max_size=12))
def test_any_chunking_gives_the_same_result(name, mutations, cuts):
    frames, _ = FRAMES[name]
    data, _ = mutate(frames, mutations) if mutations else (b"".join(frames), set())
    whole = make(name)
    reference = whole.feed(data) + whole.flush()
    chunked = make(name)
    got = feed_chunks(chunked, data, [c for c in cuts if c < len(data)])
    assert got == reference
    assert chunked.counters == whole.counters


class _Recorder(OctansNmeaParser):
    """The streaming parser, recording every good sentence's key and values."""

    column_min_bytes = 1 << 62   # line by line: the HDT/ROT column path builds cycles directly

    def __init__(self, **kw):
        super().__init__(**kw)
        self.seen = []

    def _add(self, key, values, out):
        self.seen.append((key, values))
        super()._add(key, values, out)


NMEA_MIX = [sentence(b) for b in (
    "HEHDT,12.500,T", "GPHDT,,T", "HETHS,359.99,V", "GNTHS,1.5,A", "HEROT,-12.5,A",
    "HEROT,3.0,V", "HEHDT,360.0,T", "HEHDT,400.0,T", "HEHDT,+5.,T", "HEHDT,.5,T",
    "HEHDT,-0.0,T", "HEHDT,12,T,x", "PHTRO,1.00,M,2.00,B", "PIXSE,ATITUD,1.0,-2.0",
    "PHINF,04000000", "PIXSE,HT_STS,FFFD5551", "HEHDT,1e5,T", "HEHDT,0x10,T", "HEHDTX,1,T",
    "HEROT,1.0,AA")]


@FUZZ
@given(picks=st.lists(st.integers(0, len(NMEA_MIX) - 1), min_size=1, max_size=40),
       mutations=st.lists(mutation, max_size=5),
       cut=st.integers(0, 3000))
def test_nmea_bulk_path_matches_streaming(picks, mutations, cut):
    frames = [NMEA_MIX[i] for i in picks]
    data, _ = mutate(frames, mutations) if mutations else (b"".join(frames), set())
    stream = _Recorder(product="phins")
    stream.feed(data[:cut])
    stream.feed(data[cut:])
    bulk = OctansNmeaParser(product="phins")
    cols = {k: list(v) for k, v in bulk.feed_arrays(data[:cut]).items()}
    for k, v in bulk.feed_arrays(data[cut:]).items():
        cols[k] += list(v)
    skip = {"samples", "invalid"}
    assert {k: v for k, v in bulk.counters.items() if k not in skip} == \
        {k: v for k, v in stream.counters.items() if k not in skip}
    assert cols["sentence"] == [key for key, _ in stream.seen]
    for i, (key, values) in enumerate(stream.seen):
        expected = values.get("heading_true_deg")
        got = cols["heading_true_deg"][i]
        assert (got != got and expected is None) or got == expected
        rot = values.get("extra", {}).get("rate_of_turn_dpm")
        got = cols["rate_of_turn_dpm"][i]
        assert (got != got and rot is None) or got == rot
        assert cols["valid"][i] == (not values.get("invalid", False))


NMEA_BYTES = SYNC_BYTES + [b"\r", b"\n", b"*", b"HEHDT,5.021,T*29", b"*29", b"\x7f", b"a" * 30]


@FUZZ
@given(data=st.lists(st.one_of(st.sampled_from(NMEA_BYTES), st.binary(max_size=8),
                               st.sampled_from(NMEA_MIX)), max_size=80).map(b"".join),
       max_line=st.sampled_from([8, 20, 200]))
def test_nmea_python_and_numpy_framers_agree(data, max_line):
    from drivers.octans_nmea import TOO_LONG, frame_sentences, frame_sentences_py
    a, b = frame_sentences(data, max_line), frame_sentences_py(data, max_line)
    assert a.code.tolist() == b.code
    assert a.start.tolist() == b.start
    assert [s for s, c in zip(a.stop.tolist(), b.code) if c != TOO_LONG] == \
        [s for s, c in zip(b.stop, b.code) if c != TOO_LONG]
    assert a.gap_sep.tolist() == b.gap_sep and a.gap_discard.tolist() == b.gap_discard
    assert (a.tail_sep, a.tail_discard, a.consumed) == (b.tail_sep, b.tail_discard, b.consumed)

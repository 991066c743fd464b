"""OCTANS/PHINS NMEA: the speed paths of feed() against the parser as it was before them.

test_octans_nmea_equivalence.py compares the read paths with the general framer of the same
parser, so the pieces every path shares (the handlers of HDT, PHTRO, PHLIN, PHSPD and PHINF,
the cycle assembly ``_add`` / ``_cycle_sample``, the samples the makers build) are checked here
against copies of their earlier, plainer versions: ``Before`` is the general framer with those
copies, i.e. the parser before the fast paths. Outputs must be identical: every sample (==,
repr, so every field, flag, extra and its key order), the call that returns it, every counter.
"""
import dataclasses
import itertools
import json
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import drivers.octans_nmea as nmea
from drivers.octans_nmea import (FieldError, OctansNmeaParser, RangeError, _angle, _heading,
                                 _hex, _num, encode_cycle, sentence, status_flags)
from drivers.samples import AttitudeSample
from test_octans_nmea_equivalence import cycles, talker, vectors

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "200")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# -- the earlier versions ---------------------------------------------------------------------

def old_hdt(f, product):
    if f[2] != "T":
        raise FieldError(f[2])
    return {"heading_true_deg": _heading(_num(f[1]))}


def old_phtro(f, product):
    pitch, pitch_letter, roll, roll_letter = _num(f[1]), f[2], _num(f[3]), f[4]
    if pitch_letter not in ("M", "P") or roll_letter not in ("T", "B"):
        raise FieldError(pitch_letter + roll_letter)
    if (f[1][:1] in "+-" and f[1]) or (f[3][:1] in "+-" and f[3]):
        raise FieldError("signed magnitude")
    if pitch is not None and pitch_letter == "P":
        pitch = -pitch
    if roll is not None and roll_letter == "B":
        roll = -roll
    return {"pitch_deg": _angle(pitch, 90.0), "roll_deg": _angle(roll, 180.0)}


def old_phlin(f, product):
    return {"surge_m": _num(f[1]), "sway_m": _num(f[2]), "heave_m": _num(f[3])}


def old_phspd(f, product):
    return {"surge_speed_mps": _num(f[1]), "sway_speed_mps": _num(f[2]),
            "heave_speed_mps": _num(f[3])}


def old_phinf(f, product):
    if len(f[1]) != 8:
        raise FieldError(f[1])
    word = _hex(f[1])
    flags, invalid = status_flags(word, product)
    return {"flags": flags, "invalid": invalid, "extra": {"status_word": word}}


OLD_HANDLERS = {"HDT": old_hdt, "PHTRO": old_phtro, "PHLIN": old_phlin, "PHSPD": old_phspd,
                "PHINF": old_phinf}
_MERGED = frozenset(("extra", "flags", "invalid"))


class Before(OctansNmeaParser):
    """The general framer only, with the earlier handlers and cycle assembly."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self._old_cycle = None
        self._seen = set()

    def _feed_clean(self, span, out):
        return False

    def _parse_fields(self, text):
        fields = text.split(",")
        key, handler, min_fields = nmea._route(fields)
        handler = OLD_HANDLERS.get(key, handler)
        if handler is None:
            return nmea.UNKNOWN, key, None
        try:
            if len(fields) < min_fields:
                raise FieldError("too few fields")
            return nmea.GOOD, key, handler(fields, self.product)
        except RangeError:
            return nmea.RANGE, key, None
        except (FieldError, ValueError):
            return nmea.FIELD, key, None

    def _add(self, key, values, out):
        cyc = self._old_cycle
        if cyc is not None and (key == self.cycle_leader if self.cycle_leader is not None
                                else key in self._seen):
            out.extend(self._emit())
            cyc = None
        if cyc is None:
            cyc = self._old_cycle = {"flags": [], "extra": {}, "invalid": False,
                                     "sentences": []}
        self._seen.add(key)
        cyc["sentences"].append(key)
        for name, value in values.items():
            if value is None:
                continue
            if name not in _MERGED:
                cyc[name] = value
            elif name == "extra":
                for k, v in value.items():
                    if v is not None:
                        cyc["extra"][k] = v
            elif name == "flags":
                for flag in value:
                    if flag not in cyc["flags"]:
                        cyc["flags"].append(flag)
            else:
                cyc["invalid"] |= value

    def _emit(self):
        cyc = self._old_cycle
        if cyc is None:
            return []
        self._old_cycle = None
        self._seen = set()
        flags, extra = cyc.pop("flags"), cyc.pop("extra")
        extra["sentences"] = cyc.pop("sentences")
        valid = not cyc.pop("invalid")
        sample = AttitudeSample(valid=valid, flags=tuple(flags), extra=extra, **cyc)
        self.counters["samples"] += 1
        if not sample.valid:
            self.counters["invalid"] += 1
        return [sample]


def run_reads(cls, reads, flush_each=False, **config):
    parser = cls(**config)
    calls = []
    for data in reads:
        calls.append(parser.feed(data))
        if flush_each:
            calls.append(parser.flush())
    calls.append(parser.flush())
    return calls, parser


def assert_as_before(reads, flush_each=False, **config):
    fast, fp = run_reads(OctansNmeaParser, reads, flush_each, **config)
    slow, sp = run_reads(Before, reads, flush_each, **config)
    assert fast == slow
    assert repr(fast) == repr(slow)
    assert fp.counters == sp.counters
    return fast, fp


# -- the handlers -------------------------------------------------------------------------------

NUMBERS = ["", "0", "0.0", "1.5", "-1.5", "+1.5", "90", "90.0", "90.01", "-90.01", "180",
           "180.5", "360", "360.0", "360.5", "400", "-0.0", ".5", "5.", "1.2.3", ".", "+", "-",
           "1e5", " 5", "1_0", "inf", "nan", "007.5", "12345678901234567890.5"]
HEX = ["00000000", "00000007", "04000000", "ffffffff", "FFFFFFFF", "0000000", "000000000",
       "0000000g", "+0000007", " 0000007", "0x000007", ""]


def outcome(handler, fields, product="octans"):
    try:
        return "good", handler(fields, product)
    except RangeError:
        return "range", None
    except (FieldError, ValueError):
        return "field", None


def same_outcome(got, want) -> bool:
    """Same outcome and values (repr: -0.0 is not 0.0). Now PHINF's flags are a tuple and the
    plain handlers leave an empty field out where they gave None: the cycle merge skips None,
    so both set the same."""
    if got[0] != "good" or want[0] != "good":
        return got == want
    return repr({k: (list(v) if k == "flags" else v) for k, v in got[1].items()}) == \
        repr({k: v for k, v in want[1].items() if v is not None})


@given(st.lists(st.one_of(st.sampled_from(NUMBERS), st.sampled_from(["T", "M", "P", "B", "A",
                                                                      "x", ""]),
                          st.floats(-400, 400).map(str), st.sampled_from(HEX)),
                min_size=5, max_size=5),
       st.sampled_from(["octans", "phins"]))
@FUZZ
def test_handlers_as_before(fields, product):
    f = ["ADDR"] + fields
    for key, old in OLD_HANDLERS.items():
        new = nmea.SENTENCES[key][0]
        assert same_outcome(outcome(new, f, product), outcome(old, f, product)), (key, f)


def test_handlers_on_every_listed_field():
    for key, old in OLD_HANDLERS.items():
        new = nmea.SENTENCES[key][0]
        for a in NUMBERS + HEX:
            for b in NUMBERS[:12] + ["T", "M", "P", "B"]:
                for letter in ("T", "M", "P", "B", "A", "x"):
                    f = ["ADDR", a, letter, b, letter if letter != "M" else "T", a]
                    assert same_outcome(outcome(new, f), outcome(old, f)), (key, f)


# -- whole streams ------------------------------------------------------------------------------

PROTOCOLS = ("gyrocompas1", "octans_std1", "phins_standard", "phoct")


def cycle_reads(n=60):
    out = []
    for i in range(n):
        s = AttitudeSample(roll_deg=(i % 13) - 6.5, pitch_deg=(i % 7) - 3.25,
                           heading_true_deg=(i * 11.7) % 360, surge_m=0.01 * i,
                           heave_m=-0.02 * i, surge_speed_mps=0.1 * (i % 5) - 0.2,
                           t_sensor=3600.0 + i / 10, heading_std_deg=0.05)
        out.append(encode_cycle(s, PROTOCOLS[i % 4], status_word=(0, 7, 1 << 26)[i % 3]))
    return out


@pytest.mark.parametrize("leader", [None, "HDT", "PHTRO", "PHINF"])
@pytest.mark.parametrize("flush_each", [False, True])
def test_per_cycle_reads_as_before(leader, flush_each):
    reads = cycle_reads()
    _, parser = assert_as_before(reads, flush_each, cycle_leader=leader, product="phins")
    assert parser.counters["frames"] == b"".join(reads).count(b"$")


@pytest.mark.parametrize("leader", [None, "HDT", "ROT"])
@pytest.mark.parametrize("size", [None, 1, 125, 4096])
def test_fixed_streams_as_before(leader, size):
    for data in (vectors(), talker(), talker(blemished=False), cycles(), cycles(damaged=False)):
        step = size or len(data)
        reads = [data[i:i + step] for i in range(0, len(data), step)]
        assert_as_before(reads, cycle_leader=leader, product="phins")


ODD_BODIES = ["HEHDT,,T", "HEHDT,360.0,T", "HEHDT,400,T", "HEHDT,-1,T", "HEHDT,1.2.3,T",
              "PHTRO,,M,,T", "PHTRO,95.0,M,1.0,T", "PHTRO,1.0,P,190.0,B", "PHTRO,+1.0,M,1.0,T",
              "PHTRO,1.0,X,1.0,T", "PHTRO,1.0,M", "PHLIN,,,", "PHLIN,1,x,2", "PHLIN,1,2",
              "PHSPD,-0.0,+1.,.5", "PHSPD,1e3,0,0", "PHINF,0000000G", "PHINF,0007", "PHINF",
              "PHINF,FFFFFFFF", "PHINF,04000000", "HETHS,1.0,V", "HEROT,1.0,V", "PHXYZ,1,2",
              "PIXSE,ATITUD,1.0,-2.0", ("PHOCT,01,120000.000,T,00,010.000,T,+001.000,T,+01.000,"
                                        "T,+00.000,T,+00.000,+00.000,+00.000,+00.000,+00.000,"
                                        "+00.000,+000.00")]
DAMAGE = st.sampled_from([b"\x00", b"$", b"\r", b"\n", b"*", b",", b"\xff", b"7", b"A"])


@st.composite
def damaged_cycle_reads(draw):
    """Reads of one cycle each (sometimes two, sometimes a cut), with odd sentences in them and
    sometimes damaged bytes (a bad checksum in the middle of a read, garbage, a lost CR)."""
    reads = []
    for i in range(draw(st.integers(1, 12))):
        s = AttitudeSample(roll_deg=draw(st.floats(-200, 200)), pitch_deg=draw(st.floats(-95, 95)),
                           heading_true_deg=draw(st.floats(0, 359.9)),
                           surge_m=draw(st.floats(-5, 5)), heave_speed_mps=draw(st.floats(-2, 2)))
        lines = encode_cycle(s, draw(st.sampled_from(PROTOCOLS)),
                             draw(st.sampled_from([0, 7, 1 << 26, 0xFFFFFFFF]))).split(b"\r\n")
        lines = [line + b"\r\n" for line in lines if line]
        for _ in range(draw(st.integers(0, 2))):
            lines.insert(draw(st.integers(0, len(lines))),
                         sentence(draw(st.sampled_from(ODD_BODIES))))
        data = bytearray(b"".join(lines))
        for position, damage in draw(st.lists(st.tuples(st.floats(0, 1), DAMAGE), max_size=2)):
            j = int(position * len(data))
            data[j:j + draw(st.integers(0, 1))] = damage
        reads.append(bytes(data))
    joined = b"".join(reads)
    cuts = sorted(draw(st.lists(st.integers(0, len(joined)), max_size=3)))
    if cuts and draw(st.booleans()):
        bounds = [0] + cuts + [len(joined)]
        reads = [joined[a:b] for a, b in itertools.pairwise(bounds)]
    return reads


@FUZZ
@given(reads=damaged_cycle_reads(), flush_each=st.booleans(),
       leader=st.sampled_from([None, "HDT", "PHTRO", "PHINF"]),
       product=st.sampled_from(["octans", "phins"]), max_line=st.sampled_from([30, 200]))
def test_random_cycle_reads_as_before(reads, flush_each, leader, product, max_line):
    assert_as_before(reads, flush_each, cycle_leader=leader, product=product, max_line=max_line)


def test_a_bad_line_inside_a_clean_read_hands_the_rest_to_the_general_framer():
    """A short read whose lines are all well-formed but one has a bad checksum (or is too long,
    or lacks the '*'): the lines before it are taken as clean, it and the rest are framed."""
    good = [sentence("HEHDT,10.000,T"), sentence("PHTRO,1.00,M,2.00,B"),
            sentence("PHLIN,0.100,0.200,0.300")]
    for bad in (sentence("PHSPD,0.1,0.2,0.3")[:-4] + b"00\r\n", b"$PHSPD,1,2,3\r\n",
                b"$P" + b"H" * 250 + b"\r\n", b"$*\r\n"):
        read = b"".join(good[:2]) + bad + good[2] + sentence("PHINF,00000007")
        _, parser = assert_as_before([read, read, read], cycle_leader=None)
        assert parser.counters["frames"] == 12


# -- the sample objects -------------------------------------------------------------------------

def test_fast_path_samples_are_ordinary_samples():
    data = b"".join(sentence(f"HEHDT,{i * 1.5:.3f},T") + sentence(f"HEROT,{i - 5:.1f},A")
                    for i in range(200))
    parser = OctansNmeaParser(cycle_leader="HDT")
    columns = parser.feed(data)                     # column path, cycles built in bulk
    one = OctansNmeaParser().feed(b"".join(cycle_reads(3)))
    for made in columns[:3] + one:
        built = AttitudeSample(**{f.name: getattr(made, f.name)
                                  for f in dataclasses.fields(AttitudeSample)})
        assert type(made) is AttitudeSample and made == built and repr(made) == repr(built)
        assert dataclasses.asdict(made) == dataclasses.asdict(built)
        assert json.dumps(dataclasses.asdict(made)) == json.dumps(dataclasses.asdict(built))
        made.t_host_ns = 123                     # the gateway stamps the arrival time
        made.flags += ("x",)
        assert made.t_host_ns == 123 and made.flags[-1] == "x"
    fresh = OctansNmeaParser(cycle_leader="HDT").feed(data)[0]
    assert fresh.t_host_ns is None and fresh.flags == () and fresh.valid is True
    assert AttitudeSample().t_host_ns is None and AttitudeSample().flags == ()
    assert columns[0].extra is not columns[1].extra
    assert columns[0].extra["sentences"] is not columns[1].extra["sentences"]


@pytest.mark.parametrize("leader", [None, "HDT"])
def test_the_class_call_fallback_gives_the_same_samples(monkeypatch, leader):
    """Were AttitudeSample a slots class (no class attributes), the fast paths build with the
    class call; the samples are the same."""
    reads = cycle_reads() + [talker(blemished=False)]
    fast, _ = run_reads(OctansNmeaParser, reads, cycle_leader=leader)
    monkeypatch.setattr(nmea, "_CLASS_DEFAULTS", False)
    slow, _ = run_reads(OctansNmeaParser, reads, cycle_leader=leader)
    assert fast == slow and repr(fast) == repr(slow)


def test_a_subclass_watching_add_sees_every_good_sentence():
    """_add is the hook every good sentence goes through (tests record it); the clean path's
    inline copy of it is not used when a subclass overrides it."""
    class Watch(OctansNmeaParser):
        def __init__(self, **kw):
            super().__init__(**kw)
            self.keys = []

        def _add(self, key, values, out):
            self.keys.append(key)
            super()._add(key, values, out)

    reads = cycle_reads(8)
    parser = Watch()
    samples = [s for data in reads for s in parser.feed(data)] + parser.flush()
    assert parser.keys == [k for s in samples for k in s.extra["sentences"]]
    assert len(parser.keys) == parser.counters["frames"] == b"".join(reads).count(b"$")

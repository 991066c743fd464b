"""iXblue OCTANS / PHINS NMEA 0183 output: streaming sentence parser, cycle assembler, encoder.

References (../shared/research/protocols.md section 1; signs from ../shared/spec/conventions.md):
- Framing: '$' addr,fields '*' hh CR LF, hh = XOR of the bytes between '$' and '*'
  (SBG-Systems/sbgECom doc/nmeaMessages.md; Norwegian Subsea GYROCOMPAS1).
- HEHDT/HETHS/HEROT (any talker for HDT/THS/ROT): gpsd driver_nmea0183.c processTHS/processROT.
- PHTRO/PHLIN/PHSPD/PHCMP/PHINF: WHOI PHINS doc (AT029L04 NAV_IMU.txt), Reson SeaBat 8101 manual.
- PHOCT ("IXSEA TAH"): sbgECom nmeaMessages.md.
- PIXSE (PHINS standard): rock-drivers/drivers-phins_ixsea src/PhinsStandardParser.cpp.
- PHINF tables: OCTANS status (Reson "OCTANS STD 1"), PHINS INS user status
  (rock-drivers PhinsRaw.hpp PhinsUserStatus).

Checks, in order: '$' start, a terminator (CR or LF) before the next '$' and within
``max_line`` bytes, '*hh', the XOR checksum, printable ASCII (the XOR misses NULs and doubled
characters), a known address, the minimum field count, every field parsing strictly, values in
range. Each sentence candidate lands in exactly one counter:
``sentences == frames + unknown + checksum_errors + framing_errors + field_errors + out_of_range``.

Cycle rule: the sentences of one output cycle make one AttitudeSample. With ``cycle_leader`` set
(e.g. "HDT"), a cycle is emitted when the leader arrives and the cycle so far is not empty. Without
it, a cycle is emitted when a sentence type already present in the current cycle arrives again
(the device repeats its fixed sentence list every cycle). ``flush()`` emits the pending cycle.
Within a cycle, a later sentence overwrites a field an earlier one set; an empty field sets
nothing (it never becomes 0).

Read paths of ``feed`` (same samples and counters whichever is taken, for any chunking; see
tests/drivers/test_octans_nmea_equivalence.py and test_octans_nmea_speedpaths.py): the span of
whole lines of a read, from its first '$' to its last CR LF, is checked for clean lines; a clean
span of HDT and ROT lines of ``column_min_bytes`` or more is parsed as columns and its cycles
built from them (``talker_columns``), another clean span line by line (short spans:
``_clean_lines`` checks the lines up to the first that fails, dispatches those, and hands the
rest of the span to the general framer; long ones: ``clean_lines_np``); a span with any
doubt, and the bytes around it, go through the general framer (``frame_sentences_py`` /
``frame_sentences``), which decides every byte.

``feed_reads`` takes many reads at once (a replay): the same samples, counters and state as
``flush()`` / ``feed()`` read by read, with the read each sample belongs to; the reads that are
only clean lines skip ``feed()`` (tests/drivers/test_octans_nmea_feed_reads.py).
"""
from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass

import numpy as np

from .framing import new_counters, nmea_checksum
from .samples import AttitudeSample

_UTC = re.compile(r"\d{6}(\.\d*)?")
_LAT = re.compile(r"\d{4}(\.\d*)?")

OCTANS_STATUS_BITS = {
    0: "heading_invalid", 1: "roll_invalid", 2: "pitch_invalid", 3: "position_invalid",
    4: "position_calculation_started", 5: "previous_alignment",
    8: "fog_x1_error", 9: "fog_x2_error", 10: "fog_x3_error", 11: "optical_source_error",
    12: "acc_x1_error", 13: "acc_x2_error", 14: "acc_x3_error", 15: "analog_input_error",
    16: "serial_input_a_error", 17: "serial_input_b_error", 18: "serial_input_c_error",
    20: "serial_output_a_full", 21: "serial_output_b_full", 22: "serial_output_c_full",
}
OCTANS_INVALID_BITS = 0x7

PHINS_USER_STATUS_BITS = {
    0: "dvl_received_valid", 1: "gps_received_valid", 2: "depth_received_valid",
    3: "usbl_received_valid", 4: "lbl_received_valid", 5: "gps2_received_valid",
    6: "emlog_received_valid", 7: "manual_gps_received_valid", 8: "time_received_valid",
    9: "fog_anomaly", 10: "acc_anomaly", 11: "temperature_err", 12: "cpu_overload",
    13: "dynamic_exceeded", 14: "speed_saturation", 15: "altitude_saturation",
    16: "input_a_err", 17: "input_b_err", 18: "input_c_err", 19: "input_d_err",
    20: "input_e_err", 21: "output_a_err", 22: "output_b_err", 23: "output_c_err",
    24: "output_d_err", 25: "output_e_err", 26: "hrp_invalid", 27: "alignment",
    28: "fine_alignment", 29: "navigation", 30: "degraded", 31: "failure",
}
PHINS_INVALID_BITS = 1 << 26


def status_flags(word: int, product: str) -> tuple[list[str], bool]:
    """Named flags of a PHINF word and whether it says heading/roll/pitch are invalid."""
    flags, invalid = _status_flags(word, product)
    return list(flags), invalid


@functools.lru_cache(maxsize=256)     # a device repeats its status word cycle after cycle
def _status_flags(word: int, product: str) -> tuple[tuple[str, ...], bool]:
    table = PHINS_USER_STATUS_BITS if product == "phins" else OCTANS_STATUS_BITS
    invalid_mask = PHINS_INVALID_BITS if product == "phins" else OCTANS_INVALID_BITS
    flags = tuple(table.get(bit, f"status_bit_{bit}") for bit in range(32) if word >> bit & 1)
    return flags, bool(word & invalid_mask)


class FieldError(ValueError):
    """A field that does not parse."""


class RangeError(ValueError):
    """A field that parses but is outside its physical range."""


_NUMBER_CHARS = "0123456789.+-"
_DIGITS_DOT = "0123456789."
_HEX_CHARS = "0123456789ABCDEFabcdef"


def _num(text: str) -> float | None:
    """Strict NMEA number: optional sign, digits, optional fraction; empty -> None.

    Made only of the characters ``0-9 . + -`` (strip() leaves something exactly when another
    character is present), a text is accepted by float() exactly when it has that syntax: no
    exponent, space, '_', inf or nan can be spelt with them, and float() raises ValueError
    otherwise. Half the cost of a regex match.
    """
    if not text:
        return None
    if text.strip(_NUMBER_CHARS):
        raise FieldError(text)
    return float(text)


def _req(text: str) -> float:
    value = _num(text)
    if value is None:
        raise FieldError("empty")
    return value


def _hex(text: str) -> int:
    """1 to 8 hex digits (int() alone would also take a sign, spaces, '_' and '0x')."""
    if not 0 < len(text) <= 8 or text.strip(_HEX_CHARS):
        raise FieldError(text)
    return int(text, 16)


def _heading(value: float | None) -> float | None:
    if value is None:
        return None
    if not 0.0 <= value <= 360.0:
        raise RangeError(value)
    return 0.0 if value == 360.0 else value


def _angle(value: float | None, limit: float) -> float | None:
    if value is not None and not -limit <= value <= limit:
        raise RangeError(value)
    return value


def _utc_s(text: str) -> float | None:
    """hhmmss.sss -> seconds of the UTC day."""
    if not text:
        return None
    if not _UTC.fullmatch(text):
        raise FieldError(text)
    h, m, s = int(text[0:2]), int(text[2:4]), float(text[4:])
    if h > 23 or m > 59 or s >= 61.0:
        raise RangeError(text)
    return h * 3600 + m * 60 + s


def _neg(value: float | None) -> float | None:
    return None if value is None else -value


# Each handler returns a dict of AttitudeSample fields (None values are dropped later), with
# "extra" (dict) and "flags" (list) merged, and "invalid" (bool) making the sample invalid.

# The handlers of the common sentences (HDT, PHTRO, PHLIN, PHSPD, PHINF) spell _num, _heading,
# _angle and _hex out (one syntax check over all their numbers, then float()): the same
# outcome, and every syntax error (FieldError, ValueError) is still found before any range
# error (RangeError), which decides the counter. Those of HDT, PHTRO, PHLIN and PHSPD (_PLAIN)
# leave empty fields out instead of returning None for them, so that _add can merge them with
# one dict update.

def _hdt(f, product):
    text = f[1]
    if f[2] != "T" or text.strip(_NUMBER_CHARS):
        raise FieldError(f[2] + text)
    if not text:
        return {}
    value = float(text)
    if not 0.0 <= value <= 360.0:
        raise RangeError(value)
    return {"heading_true_deg": 0.0 if value == 360.0 else value}


def _ths(f, product):
    mode = f[2]
    if mode not in ("A", "E", "M", "S", "V"):
        raise FieldError(mode)
    out = {"heading_true_deg": _heading(_num(f[1])), "extra": {"ths_mode": mode}}
    if mode == "V":
        out["flags"] = ["ths_heading_invalid"]
        out["invalid"] = True
    return out


def _rot(f, product):
    if f[2] not in ("A", "V"):
        raise FieldError(f[2])
    out = {"extra": {"rate_of_turn_dpm": _num(f[1])}}
    if f[2] == "V":
        out["flags"] = ["rot_invalid"]
    return out


def _phtro(f, product):
    pitch_text, pitch_letter, roll_text, roll_letter = f[1], f[2], f[3], f[4]
    if pitch_letter not in ("M", "P") or roll_letter not in ("T", "B"):
        raise FieldError(pitch_letter + roll_letter)
    # magnitudes: a sign is an error wherever it is (first: signed magnitude; elsewhere not a
    # number), so digits and '.' only
    if (pitch_text + roll_text).strip(_DIGITS_DOT):
        raise FieldError(pitch_text + roll_text)
    pitch = float(pitch_text) if pitch_text else None
    roll = float(roll_text) if roll_text else None
    # conventions.md: pitch +mag for M (bow up), -mag for P; roll +mag for T, -mag for B.
    if pitch is not None:
        if pitch_letter == "P":
            pitch = -pitch
        if not -90.0 <= pitch <= 90.0:
            raise RangeError(pitch)
    if roll is not None:
        if roll_letter == "B":
            roll = -roll
        if not -180.0 <= roll <= 180.0:
            raise RangeError(roll)
    if pitch is None or roll is None:
        return _set({"pitch_deg": pitch, "roll_deg": roll})
    return {"pitch_deg": pitch, "roll_deg": roll}


def _phlin(f, product):
    a, b, c = f[1], f[2], f[3]
    if (a + b + c).strip(_NUMBER_CHARS):
        raise FieldError(a + b + c)
    if a and b and c:
        return {"surge_m": float(a), "sway_m": float(b), "heave_m": float(c)}
    return _set({"surge_m": float(a) if a else None, "sway_m": float(b) if b else None,
                 "heave_m": float(c) if c else None})


def _phspd(f, product):
    a, b, c = f[1], f[2], f[3]
    if (a + b + c).strip(_NUMBER_CHARS):
        raise FieldError(a + b + c)
    if a and b and c:
        return {"surge_speed_mps": float(a), "sway_speed_mps": float(b),
                "heave_speed_mps": float(c)}
    return _set({"surge_speed_mps": float(a) if a else None,
                 "sway_speed_mps": float(b) if b else None,
                 "heave_speed_mps": float(c) if c else None})


def _set(values: dict) -> dict:
    """The values that are not None (what the cycle merge keeps)."""
    return {k: v for k, v in values.items() if v is not None}


def _phcmp(f, product):
    lat = f[1]
    if lat:
        if not _LAT.fullmatch(lat) or f[2] not in ("N", "S"):
            raise FieldError(lat)
        lat_deg = int(lat[:2]) + float(lat[2:]) / 60.0
        lat_deg = -lat_deg if f[2] == "S" else lat_deg
    else:
        lat_deg = None
    return {"extra": {"phcmp_lat_deg": lat_deg, "phcmp_speed_kn": _num(f[3])}}


def _phinf(f, product):
    return _phinf_values(f[1], product)


@functools.lru_cache(maxsize=256)     # a device repeats its status word cycle after cycle
def _phinf_values(text: str, product: str) -> dict:
    """_phinf's values; one dict shared by every call with the same word (its readers, _add
    and feed_arrays, never change a handler's values)."""
    if len(text) != 8 or text.strip(_HEX_CHARS):
        raise FieldError(text)
    word = int(text, 16)
    flags, invalid = _status_flags(word, product)
    return {"flags": flags, "invalid": invalid, "extra": {"status_word": word}}


_PHOCT_STATUS = ("T", "E", "I")


def _phoct(f, product):
    if f[1] != "01":
        raise FieldError(f[1])
    statuses = (f[3], f[6], f[8], f[10], f[12])
    if any(s not in _PHOCT_STATUS for s in statuses):
        raise FieldError("status")
    flags = []
    for name, s in zip(("utc", "heading", "roll", "pitch", "heave"), statuses):
        if s != "T":
            flags.append(f"phoct_{name}_{'invalid' if s == 'E' else 'initialising'}")
    invalid = any(s != "T" for s in statuses[1:4])
    if not f[4].isdigit():
        raise FieldError(f[4])
    return {
        "t_sensor": _utc_s(f[2]),
        "heading_true_deg": _heading(_num(f[5])),
        "roll_deg": _angle(_num(f[7]), 180.0),        # iXblue roll + port up = ours
        "pitch_deg": _angle(_neg(_num(f[9])), 90.0),  # iXblue pitch + bow down: negate
        "heave_m": _num(f[13]), "surge_m": _num(f[14]), "sway_m": _num(f[15]),
        "heave_speed_mps": _num(f[16]), "surge_speed_mps": _num(f[17]),
        "sway_speed_mps": _num(f[18]),
        "flags": flags, "invalid": invalid,
        "extra": {"heave_primary_m": _num(f[11]), "heading_rate_dpm": _num(f[19]),
                  "phoct_latency": int(f[4])},
    }


def _atitud(f, product):
    return {"roll_deg": _angle(_num(f[2]), 180.0), "pitch_deg": _angle(_neg(_num(f[3])), 90.0)}


def _positi(f, product):
    lat, lon = _angle(_num(f[2]), 90.0), _num(f[3])
    if lon is not None and not -180.0 <= lon <= 360.0:
        raise RangeError(lon)
    return {"extra": {"lat_deg": lat, "lon_deg": lon, "alt_m": _num(f[4])}}


def _speed(f, product):
    return {"extra": {"speed_east_mps": _num(f[2]), "speed_north_mps": _num(f[3]),
                      "speed_up_mps": _num(f[4])}}


def _stdhrp(f, product):
    return {"heading_std_deg": _num(f[2]), "roll_std_deg": _num(f[3]),
            "pitch_std_deg": _num(f[4])}


def _heave(f, product):
    return {"surge_m": _num(f[2]), "sway_m": _num(f[3]), "heave_m": _num(f[4])}


def _time(f, product):
    return {"t_sensor": _utc_s(f[2])}


def _status(f, product):
    return {"extra": {"pixse_status": (_hex(f[2]), _hex(f[3]))}}


def _algsts(f, product):
    return {"extra": {"pixse_algsts": (_hex(f[2]), _hex(f[3]))}}


# key -> (handler, minimum number of comma-separated fields including the address)
SENTENCES = {
    "HDT": (_hdt, 3), "THS": (_ths, 3), "ROT": (_rot, 3),
    "PHTRO": (_phtro, 5), "PHLIN": (_phlin, 4), "PHSPD": (_phspd, 4), "PHCMP": (_phcmp, 5),
    "PHINF": (_phinf, 2), "PHOCT": (_phoct, 20),
    "PIXSE,ATITUD": (_atitud, 4), "PIXSE,POSITI": (_positi, 5), "PIXSE,SPEED_": (_speed, 5),
    "PIXSE,STDHRP": (_stdhrp, 5), "PIXSE,HEAVE_": (_heave, 5), "PIXSE,TIME__": (_time, 3),
    "PIXSE,STATUS": (_status, 4), "PIXSE,ALGSTS": (_algsts, 4),
}
_TALKER_SENTENCES = ("HDT", "THS", "ROT")
# keys whose handler returns only plain sample fields (no "extra", "flags" or "invalid"), and
# never None (an empty field is left out)
_PLAIN = frozenset(("HDT", "PHTRO", "PHLIN", "PHSPD"))


def sentence_key(fields: list[str]) -> str:
    """Dispatch key of a sentence: 'HDT' for any talker's HDT, 'PIXSE,SUB', or the address."""
    addr = fields[0]
    if addr == "PIXSE" and len(fields) > 1:
        return "PIXSE," + fields[1]
    if len(addr) == 5 and addr[0] != "P" and addr[2:] in _TALKER_SENTENCES:
        return addr[2:]
    return addr


# address (or 'PIXSE,SUB') -> (key, handler or None when unknown, minimum field count). Filled
# on first sight: sentence_key and the table lookup then cost one dict lookup per sentence.
# Bounded, as addresses come from the wire (only checksum-valid ones, but still).
_ROUTES: dict[str, tuple] = {}
_ROUTES_MAX = 1024


def _route(fields: list[str]) -> tuple:
    """(key, handler, minimum field count) of a sentence; see _ROUTES."""
    addr = fields[0]
    if addr == "PIXSE":               # keyed 'PIXSE,SUB'; never cached as plain 'PIXSE'
        if len(fields) == 1:
            return "PIXSE", None, 0
        addr = "PIXSE," + fields[1]
    route = _ROUTES.get(addr)
    if route is None:
        key = sentence_key(fields)
        route = (key, *SENTENCES.get(key, (None, 0)))
        if len(_ROUTES) < _ROUTES_MAX:
            _ROUTES[addr] = route
    return route


# Framing outcome codes of frame_sentences, and sentence outcome codes of the field parsing.
OK, TOO_LONG, TRUNCATED, NO_STAR, BAD_CHECKSUM, NON_PRINTABLE = range(6)
GOOD, UNKNOWN, FIELD, RANGE = range(4)
_FRAMING_SUBCOUNTER = {TOO_LONG: "too_long", TRUNCATED: "truncated",
                       NON_PRINTABLE: "non_printable"}
_ARRAY_COLUMNS = ("heading_true_deg", "roll_deg", "pitch_deg", "rate_of_turn_dpm")
_HEX_LUT = np.full(256, -1, np.int16)
for _i, _ch in enumerate(b"0123456789ABCDEF"):
    _HEX_LUT[_ch] = _i
for _i, _ch in enumerate(b"abcdef"):
    _HEX_LUT[_ch] = 10 + _i
_PRINTABLE = np.zeros(256, bool)
_PRINTABLE[0x20:0x7F] = True
_THS_MODE = np.zeros(256, bool)
_THS_MODE[list(b"AEMSV")] = True
_ROT_STATUS = np.zeros(256, bool)
_ROT_STATUS[list(b"AV")] = True
_POW10 = 10 ** np.arange(16, dtype=np.int64)
_POW10F = _POW10.astype(np.float64)   # exact: every 10^k < 2^53


@dataclass
class Framed:
    """Sentence candidates of one buffer, in order (see ``frame_sentences``). The per-candidate
    fields are numpy arrays from ``frame_sentences``, lists from ``frame_sentences_py``."""

    arr: np.ndarray | None   # the buffer as uint8 (None from the Python framer)
    start: np.ndarray        # index of each candidate's '$'
    stop: np.ndarray         # index of the byte that ended it (CR, LF or the next '$')
    code: np.ndarray         # OK, TOO_LONG, TRUNCATED, NO_STAR, BAD_CHECKSUM, NON_PRINTABLE
    gap_sep: np.ndarray      # CR/LF bytes between the previous candidate and this one
    gap_discard: np.ndarray  # other bytes there (garbage)
    tail_sep: int
    tail_discard: int
    consumed: int            # bytes processed; the rest is an incomplete sentence


def frame_sentences(buf: bytes, max_line: int) -> Framed:
    """Find and check every sentence candidate of ``buf`` at once (numpy).

    Every '$' starts a candidate, ended by the first CR, LF or '$' after it. Longer than
    ``max_line`` without an end: TOO_LONG (only its '$' is dropped; what follows is scanned as
    garbage). Ended by '$': TRUNCATED. Otherwise the text must end in '*hh' with the XOR of the
    bytes between '$' and '*', and be printable ASCII. A last candidate that may still complete
    is left unconsumed.
    """
    arr = np.frombuffer(buf, np.uint8)
    n = arr.size
    is_term = (arr == 13) | (arr == 10)
    dollars = np.flatnonzero(arr == 36)
    terms = np.flatnonzero(is_term)
    big = n + max_line + 2
    nt_i = np.searchsorted(terms, dollars, side="right")
    nt = np.where(nt_i < terms.size, terms[np.minimum(nt_i, max(terms.size - 1, 0))]
                  if terms.size else big, big)
    nd = np.append(dollars[1:], big)
    stop = np.minimum(nt, nd)
    found = stop < dollars + 1 + max_line
    too_long = ~found & (n >= dollars + 1 + max_line)
    consumed = n
    if dollars.size and not found[-1] and not too_long[-1]:
        consumed = int(dollars[-1])
        dollars, stop, found, too_long = dollars[:-1], stop[:-1], found[:-1], too_long[:-1]
    code = np.full(dollars.size, OK, np.int8)
    stop_c = np.minimum(stop, n - 1)
    code[found & (arr[stop_c] == 36)] = TRUNCATED
    body_len = stop - dollars - 1
    star = np.maximum(stop_c - 3, 0)
    shape_ok = (body_len >= 4) & (arr[star] == 42)
    code[found & (code == OK) & ~shape_ok] = NO_STAR
    xor = np.bitwise_xor.accumulate(arr) if n else arr
    h1 = _HEX_LUT[arr[np.maximum(stop_c - 2, 0)]]
    h2 = _HEX_LUT[arr[np.maximum(stop_c - 1, 0)]]
    sent = np.where((h1 >= 0) & (h2 >= 0), h1 * 16 + h2, -1)
    computed = (xor[np.maximum(stop_c - 4, 0)] ^ xor[dollars]) if n else sent
    checking = found & (code == OK)
    code[checking & (sent != computed)] = BAD_CHECKSUM
    # counts of positions in ranges by binary search: much cheaper than cumsums over the buffer
    bad_chars = np.flatnonzero(~_PRINTABLE[arr])
    nonprint = np.searchsorted(bad_chars, stop) - np.searchsorted(bad_chars, dollars + 1)
    code[found & (code == OK) & (nonprint > 0)] = NON_PRINTABLE
    code[too_long] = TOO_LONG
    end = np.where(too_long, dollars + 1, stop)
    gap_start = np.concatenate([[0], end[:-1]]).astype(np.int64)
    gap_sep = np.searchsorted(terms, dollars) - np.searchsorted(terms, gap_start)
    gap_discard = (dollars - gap_start) - gap_sep
    tail_start = int(end[-1]) if dollars.size else 0
    tail_sep = int(np.searchsorted(terms, consumed) - np.searchsorted(terms, tail_start))
    tail_discard = (consumed - tail_start) - tail_sep
    return Framed(arr, dollars, stop, code, gap_sep, gap_discard, tail_sep, tail_discard,
                  consumed)


_TERM = re.compile(rb"[\r\n$]")
_NON_PRINTABLE = re.compile(rb"[^\x20-\x7e]")
_HEX2 = re.compile(rb"[0-9A-Fa-f]{2}")
SMALL_BUFFER = 4096   # below this, the pure-Python framer and checks (numpy: ~100 us a call)


def frame_sentences_py(buf: bytes, max_line: int) -> Framed:
    """``frame_sentences`` in pure Python (same rules, same result; ``arr`` is None), for short
    buffers."""
    n = len(buf)
    starts, stops, codes, gap_sep, gap_discard = [], [], [], [], []
    pos, consumed = 0, n
    while True:
        d = buf.find(b"$", pos)
        if d < 0:
            break
        limit = min(n, d + 1 + max_line)
        m = _TERM.search(buf, d + 1, limit)
        if m is None:
            if limit - d - 1 < max_line:
                consumed = d          # may still complete
                break
            code, stop, end = TOO_LONG, limit, d + 1
        else:
            stop = end = m.start()
            code = TRUNCATED if buf[stop] == 36 else _check_sentence(buf[d + 1:stop])
        gap = buf[pos:d]
        sep = gap.count(b"\r") + gap.count(b"\n")
        starts.append(d)
        stops.append(stop)
        codes.append(code)
        gap_sep.append(sep)
        gap_discard.append(len(gap) - sep)
        pos = end
    tail = buf[pos:consumed]
    tail_sep = tail.count(b"\r") + tail.count(b"\n")
    return Framed(None, starts, stops, codes, gap_sep, gap_discard, tail_sep,
                  len(tail) - tail_sep, consumed)


def _check_sentence(body: bytes) -> int:
    if len(body) < 4 or body[-3] != 0x2A:
        return NO_STAR
    if not _HEX2.fullmatch(body, len(body) - 2) or nmea_checksum(body[:-3]) != int(body[-2:], 16):
        return BAD_CHECKSUM
    if _NON_PRINTABLE.search(body):
        return NON_PRINTABLE
    return OK


def _bulk_standard(arr, start, stop, outcome, keys, cols, valid) -> None:
    """Vectorised HDT / THS / ROT in their standard shape 'ttXXX,<number>,<letter>*hh'.

    Rows it decides get an outcome; rows in any other shape keep -1 (parsed one by one).
    """
    if start.size == 0:
        return
    # Candidates that reached here span >= 5 bytes, so start + 7 <= n + 2: pad, never clip.
    padded = np.concatenate([arr, np.zeros(24, np.uint8)])

    def at(idx):
        return padded[idx]

    head = padded[start[:, None] + np.arange(7)].astype(np.int32)   # '$ttXXX,'
    addr_ok = (head[:, 6] == 44) & (head[:, 1] != 80) & np.all(head[:, 1:6] != 44, axis=1)
    name = (head[:, 3] << 16) | (head[:, 4] << 8) | head[:, 5]
    kind = np.full(start.size, -1, np.int8)
    for code, sentence_type in enumerate((b"HDT", b"THS", b"ROT")):
        kind[addr_ok & (name == int.from_bytes(sentence_type, "big"))] = code
    # ',<letter>*' ends the text, and the number field holds no comma
    field_start = start + 7
    field_end = stop - 5
    width = field_end - field_start
    commas = np.flatnonzero(arr == 44)
    inner = np.searchsorted(commas, field_end) - np.searchsorted(commas, field_start)
    shape = (kind >= 0) & (width >= 0) & (width <= 15) & (at(field_end) == 44) & (inner == 0)
    rows = np.flatnonzero(shape)
    if rows.size == 0:
        return
    fs, w, kind_r = field_start[rows], width[rows], kind[rows]
    letter = at(stop[rows] - 4)
    # Strict number '[+-]?(\d+\.?\d*|\.\d+)', column by column over all rows at once.
    mantissa = np.zeros(rows.size, np.int64)
    n_digits = np.zeros(rows.size, np.int32)
    n_dots = np.zeros(rows.size, np.int32)
    decimals = np.zeros(rows.size, np.int32)
    bad = np.zeros(rows.size, bool)
    negative = np.zeros(rows.size, bool)
    for j in range(int(w.max())):
        ch = padded[fs + j]
        present = j < w
        digit = ((ch - 48) < 10) & present          # uint8 wraps below '0'
        dot = (ch == 46) & present
        other = present & ~digit & ~dot
        if j == 0:
            negative = (ch == 45) & present
            other &= ~(negative | (ch == 43))
        bad |= other
        mantissa = np.where(digit, mantissa * 10 + (ch.astype(np.int64) - 48), mantissa)
        decimals += digit & (n_dots > 0)
        n_dots += dot
        n_digits += digit
    empty = w == 0
    number_ok = ~bad & (n_dots <= 1) & (n_digits >= 1)
    # m / 10^k with m < 2^53 and 10^k exact: one correctly rounded division = float(text)
    value = mantissa / _POW10F[decimals]
    value = np.where(negative, -value, value)
    value = np.where(empty, np.nan, value)
    letter_ok = np.select([kind_r == 0, kind_r == 1], [letter == 84, _THS_MODE[letter]],
                          _ROT_STATUS[letter])
    field_ok = (number_ok | empty) & letter_ok
    is_heading = kind_r <= 1
    in_range = ~is_heading | empty | ((value >= 0.0) & (value <= 360.0))
    res = np.where(~field_ok, FIELD, np.where(~in_range, RANGE, GOOD)).astype(np.int8)
    outcome[rows] = res
    keys[rows] = np.array(["HDT", "THS", "ROT"], object)[kind_r]
    heading = np.where(value == 360.0, 0.0, value)
    cols["heading_true_deg"][rows] = np.where(is_heading, heading, np.nan)
    cols["rate_of_turn_dpm"][rows] = np.where(kind_r == 2, value, np.nan)
    valid[rows] = ~((kind_r == 1) & (letter == 86))   # THS mode V: heading invalid


# -- clean spans ----------------------------------------------------------------------------
# A read from the device is almost always whole good sentences back to back: '$' text '*hh'
# CR LF. feed() checks that cheaply for the span from the first '$' to the last CR LF and then
# needs no general framer; any doubt (garbage, a bad checksum, a lone CR or LF, a long line, a
# non-printable byte) sends the span through the general framer, which decides every byte.

_PRINTABLE_BYTES = bytes(range(0x20, 0x7F))
_HEX_PAIR = {a + b: int(a + b, 16) for a in _HEX_CHARS for b in _HEX_CHARS}
# XOR of a whole line '$' text '*' h1 h2 CR LF whose checksum h1h2 is right (256: not hex)
_LINE_XOR = np.full((256, 256), 256, np.int16)
for _pair, _value in _HEX_PAIR.items():
    _a, _b = map(ord, _pair)
    _LINE_XOR[_a, _b] = _value ^ _a ^ _b ^ 0x24 ^ 0x2A ^ 0x0D ^ 0x0A


def _clean_span(buf: bytes) -> tuple[int, int]:
    """(index of the first '$', index just past the last CR LF after it), or (0, 0)."""
    lo = buf.find(b"$")
    end = buf.rfind(b"\r\n")
    if lo < 0 or end < lo:
        return 0, 0
    return lo, end + 2


def _only_lines(span: bytes, k: int) -> bool:
    """``span`` ('$' ... CR LF, k CR LF in it) is k lines '$' printable text without '$' CR LF."""
    return (span.count(b"$") == k and span.count(b"\n$") == k - 1
            and len(span.translate(None, _PRINTABLE_BYTES)) == 2 * k)


def _prefix_xor(data: bytes) -> bytes:
    """Byte i of the result is the XOR of data[0] .. data[i].

    XOR has no carries, so XOR-ing the whole buffer, read as one integer, with itself shifted by
    1, 2, 4, ... bytes folds every byte into all the bytes after it: log2(n) big-integer steps
    instead of n Python ones.
    """
    n = len(data)
    x = int.from_bytes(data, "little")
    x ^= x << 8                           # the steps of a read of up to 128 bytes, unrolled
    x ^= x << 16
    x ^= x << 32
    x ^= x << 64
    x ^= x << 128
    x ^= x << 256
    x ^= x << 512
    shift = 1024
    while shift < 8 * n:
        x ^= x << shift
        shift <<= 1
    # bytes from n on (the shifted-out high part) are never read: no mask
    return x.to_bytes(max(n, (x.bit_length() + 7) >> 3), "little")


def clean_lines_np(span: bytes, max_line: int):
    """For a long span (_prefix_xor grows as n log n): (uint8 array, index of each line's '$',
    index of its CR) when every line of ``span`` ('$' ... CR LF) is a sentence that passes
    every framing check of ``frame_sentences`` (so each is one OK candidate), else None. Short
    spans are checked line by line (``OctansNmeaParser._clean_lines``)."""
    k = span.count(b"\r\n")
    if not _only_lines(span, k):
        return None
    arr = np.frombuffer(span, np.uint8)
    cr = np.flatnonzero(arr == 13)        # exactly the k CRs of the CR LFs (_only_lines)
    start = np.empty(k, np.intp)
    start[0] = 0
    start[1:] = cr[:-1] + 2
    length = cr - start
    if length.min() < 5 or length.max() > max_line or not (arr[cr - 3] == 42).all():
        return None
    # one XOR per whole line (CR LF included): the checksum digits are folded into _LINE_XOR
    if not (np.bitwise_xor.reduceat(arr, start) == _LINE_XOR[arr[cr - 2], arr[cr - 1]]).all():
        return None
    return arr, start, cr


_HDT_ROT = np.array(["HDT", "ROT"], object)
# _LINE_XOR indexed by the two checksum digits read as one little-endian u16: h1 + 256 * h2
_LINE_XOR16 = np.ascontiguousarray(_LINE_XOR.T).ravel()


@functools.lru_cache(maxsize=None)
def _talker_span_pattern(max_line: int) -> re.Pattern | None:
    """Whole lines of HDT and ROT in their usual shape, '$ttHDT,<heading>,T*hh' and
    '$ttROT,<rate>,A*hh' CR LF: framed OK, printable, a talker address (5 printable characters,
    no ',' or '$', not 'P' first), number characters only (no sign on the heading), at most
    ``max_line`` long (12 bytes besides the number)."""
    if max_line < 13:
        return None
    width = max_line - 12
    line = (rb"\$[\x20-\x23\x25-\x2b\x2d-\x4f\x51-\x7e][\x20-\x23\x25-\x2b\x2d-\x7e]"
            rb"(?:HDT,[0-9.]{1,%d}+,T|ROT,[0-9.+-]{1,%d}+,A)\*[0-9A-Fa-f]{2}\r\n" % (width, width))
    # atomic and possessive: a line can match only one way (it ends at its CR LF), and not
    # keeping backtracking points makes the match a third cheaper
    return re.compile(rb"(?>%s)*+" % line)


def talker_columns(span: bytes, max_line: int):
    """Every line of ``span`` ('$' ... CR LF) as a good HDT or ROT (status A) sentence:
    (is ROT per line, bool array; its value, float, a heading of 360 already 0; index of its
    '$'; index of its CR), or None when any line is anything else (THS, status V, an empty or
    signed heading, ... : the line-by-line path then decides). One regex match over the span
    does every check but the checksum, the number syntax and the range: about 0.25 us per line
    in all, against 3 us line by line."""
    pattern = _talker_span_pattern(max_line)
    if pattern is None or not pattern.fullmatch(span):
        return None
    buf = span + b"$"                     # a sentinel: every line ends at the next '$'
    arr = np.frombuffer(buf, np.uint8)
    dollars = (arr == 36).nonzero()[0]    # one '$' per line, at its start, then the sentinel
    start, end = dollars[:-1], dollars[1:]
    # one XOR per whole line (CR LF included; the sentinel is a segment of its own): the
    # checksum digits h1 h2, 4 and 3 bytes before the next '$', are read as one little-endian
    # u16 (an unaligned view with a 1-byte stride) and folded into _LINE_XOR16
    xor = np.bitwise_xor.reduceat(arr, dollars)
    pairs = np.ndarray((arr.size - 1,), "<u2", buf, 0, (1,))
    if not (xor[:-1] == _LINE_XOR16[pairs[end - 4]]).all():
        return None
    try:                                  # two commas per line: every other piece is a number
        values = list(map(float, span.split(b",")[1::2]))
    except ValueError:                    # number characters but not a number: '.', '1.2.'
        return None
    rot = arr[start + 3] == 82            # 'R'
    if max(values) >= 360.0:              # headings are unsigned here, rates unbounded
        v = np.array(values)
        if (~rot & (v > 360.0)).any():
            return None
        for i in np.flatnonzero(~rot & (v == 360.0)).tolist():
            values[i] = 0.0
    return rot, values, start, end - 2


def _talker_values(is_rot: bool, value: float) -> dict:
    """What _hdt / _rot return for a line of ``talker_columns``."""
    return {"extra": {"rate_of_turn_dpm": value}} if is_rot else {"heading_true_deg": value}


# -- many reads at once (feed_reads) ---------------------------------------------------------
# A replay hands a device's reads over one at a time, each (typically) one whole output cycle
# after an idle flush. feed_reads takes them all at once: the lines are checked once over the
# whole data, the reads whose bytes are only clean lines are dispatched without feed(), and
# runs of reads that are each exactly one cycle of the usual sentences are parsed by one regex
# per run into the samples' fields. Everything else goes through feed() read by read.

@dataclass
class _ReadPlan:
    """Where the reads of ``feed_reads`` fall on the lines of their data (``_plan_reads``).

    A line is the bytes up to and including a CR LF (from the start or the previous CR LF).
    It is clean when it is one sentence that passes every framing check, '$' first and no other
    '$', printable, 5 to ``max_line`` bytes before its CR, '*hh' with the XOR of its text: then
    however the reads cut it, feed() frames it as one OK candidate and its CR LF as separators,
    and dispatches it in the read that holds its CR. Per read r (bytes ends[r - 1] .. ends[r]):
    """

    start: np.ndarray       # each line's first byte
    cr: np.ndarray          # its CR
    line_at_start: list     # r -> index of the clean line that starts where read r starts, or -1
    covered: list           # r -> every byte of read r is in a clean line
    at_line: list           # r -> read r ends where a clean line starts or ends
    cuts_line: list         # r -> read r ends inside a clean line, after its '$', up to its CR
                            # (a flush there would cut the line: feed() must decide)
    at_line_np: np.ndarray  # at_line as an array
    flush: np.ndarray       # r -> a flush before read r (r == n: False)


def _plan_reads(data: bytes, ends: np.ndarray, flush: list, max_line: int) -> _ReadPlan:
    """The lines of ``data`` and how the reads ending at ``ends`` fall on them (numpy, once)."""
    flush_np = np.zeros(len(flush) + 1, bool)
    flush_np[:-1] = flush
    arr = np.frombuffer(data, np.uint8)
    cr = np.flatnonzero(arr == 13)
    cr = cr[arr[np.minimum(cr + 1, arr.size - 1)] == 10] if cr.size else cr
    if cr.size and cr[-1] == arr.size - 1:
        cr = cr[:-1]                                  # a CR last: no LF after it
    start = np.empty(cr.size, np.int64)
    start[:1] = 0
    start[1:] = cr[:-1] + 2
    end = cr + 2
    length = cr - start
    shaped = (length >= 5) & (length <= max_line)
    # (indices of the lines not so shaped are 0: what they read there is masked out)
    star, h1, h2 = (np.where(shaped, cr - k, 0) for k in (3, 2, 1))
    dollar_first = arr[start] == 36       # start <= cr: inside the data
    shaped &= dollar_first & (arr[star] == 42)
    # one '$' (first) and no byte outside 0x20-0x7E (so no CR or LF) before the CR. When every
    # '$' of the lines is a first byte, and the only such bytes are the CR LFs (the usual
    # case), no line has another; else counts of positions in ranges by binary search.
    if cr.size and data.count(b"$", 0, int(end[-1])) != int(dollar_first.sum()):
        dollars = np.flatnonzero(arr == 36)
        shaped &= np.searchsorted(dollars, cr) - np.searchsorted(dollars, start) == 1
    if data.translate(None, _PRINTABLE_BYTES) != b"\r\n" * cr.size:
        bad = np.flatnonzero(~_PRINTABLE[arr])
        shaped &= np.searchsorted(bad, cr) == np.searchsorted(bad, start)
    # one XOR per whole line, CR LF included (_LINE_XOR folds in the checksum digits)
    line_xor = np.bitwise_xor.reduceat(arr[:end[-1]], start) if cr.size else cr
    clean = shaped & (line_xor == _LINE_XOR[arr[h1], arr[h2]])
    # per read r: where its end e falls, j the lines ending at or before e (the line after
    # them holds e, if any)
    e = np.asarray(ends, np.int64)
    s = np.concatenate([[0], e[:-1]])
    if not cr.size:
        none = np.zeros(e.size, bool)
        return _ReadPlan(start, cr, [-1] * e.size, (e == s).tolist(), none.tolist(),
                         none.tolist(), none, flush_np)
    j = np.searchsorted(end, e, side="right")
    jc = np.minimum(j, cr.size - 1)
    inside = (j < cr.size) & clean[jc]               # e in a clean line (at or after its start)
    jp = np.maximum(j - 1, 0)
    at_line = (inside & (e == start[jc])) | ((j > 0) & (end[jp] == e) & clean[jp])
    cuts_line = inside & (e > start[jc]) & (e <= cr[jc])
    # read r is covered when the lines holding its first and last bytes and all between are
    # clean: no unclean line among them, by counts of unclean lines
    unclean = np.concatenate([[0], np.cumsum(~clean)])
    ks = np.searchsorted(end, s, side="right")      # the line holding byte s
    kl = np.searchsorted(end, e - 1, side="right")  # the line holding byte e - 1
    covered = (e == s) | ((kl < cr.size)
                          & (unclean[np.minimum(kl + 1, cr.size)] == unclean[ks]))
    ksc = np.minimum(ks, cr.size - 1)
    line_at_start = np.where((ks < cr.size) & (start[ksc] == s) & clean[ksc], ks, -1)
    return _ReadPlan(start, cr, line_at_start.tolist(), covered.tolist(), at_line.tolist(),
                     cuts_line.tolist(), at_line, flush_np)


# The sentences a cycle read may be made of on the regex path, in the shape encode_cycle gives
# them (one group per field): every line this matches is a good sentence for its handler
# whenever float() takes its numbers and they are in range (``_cycle_builder`` checks that).
# Anything else (an empty or signed field, more fields, another talker spelling) goes the
# line-by-line way, which decides as the handlers do.
_CYCLE_LINE = {
    "HDT": r"\$[A-OQ-Z][A-Z]HDT,([0-9.]++),T\*..\r\n",
    "PHTRO": r"\$PHTRO,([0-9.]++),([MP]),([0-9.]++),([TB])\*..\r\n",
    "PHLIN": r"\$PHLIN,([0-9.+-]++),([0-9.+-]++),([0-9.+-]++)\*..\r\n",
    "PHSPD": r"\$PHSPD,([0-9.+-]++),([0-9.+-]++),([0-9.+-]++)\*..\r\n",
    "PHINF": r"\$PHINF,([0-9A-Fa-f]{8})\*..\r\n",
}
_CYCLE_FIELDS = {"HDT": ("heading_true_deg",), "PHTRO": ("pitch_deg", "roll_deg"),
                 "PHLIN": ("surge_m", "sway_m", "heave_m"),
                 "PHSPD": ("surge_speed_mps", "sway_speed_mps", "heave_speed_mps"),
                 "PHINF": ()}


@functools.lru_cache(maxsize=64)
def _cycle_patterns(keys: tuple[str, ...]) -> tuple[re.Pattern, re.Pattern] | None:
    """(one cycle of these sentences in this order, a run of such cycles), or None when the
    regex path cannot build their samples: a sentence it does not know, one twice, or PHINF
    before another (its flags must come after the fields of the sentences before it)."""
    if (len(set(keys)) != len(keys) or any(k not in _CYCLE_LINE for k in keys)
            or ("PHINF" in keys and keys[-1] != "PHINF")):
        return None
    one = "".join(_CYCLE_LINE[k] for k in keys)
    # the run without groups (every '(' above opens one): only its end is wanted
    return re.compile(one), re.compile(f"(?:{one.replace('(', '(?:')})*+")


class _NotRegular(Exception):
    """A cycle of the regex path that the handlers would not take as it is."""


# The code of one sentence in a cycle builder of _cycle_builder: {a}, {b}, ... are its regex
# groups, {v} the variable(s) of its fields. The checks are the handlers' for what the regex
# lets through (number characters that float() may still refuse: ValueError; a range).
_CYCLE_CODE = {
    "HDT": """
        {v0} = float({a})
        if {v0} >= 360.0:                 # digits and '.' only: never below 0
            if {v0} > 360.0:
                raise _NotRegular
            {v0} = 0.0""",
    "PHTRO": """
        {v0} = -float({a}) if {b} == "P" else float({a})
        {v1} = -float({c}) if {d} == "B" else float({c})
        if not (-90.0 <= {v0} <= 90.0 and -180.0 <= {v1} <= 180.0):
            raise _NotRegular""",
    "PHLIN": """
        {v0}, {v1}, {v2} = float({a}), float({b}), float({c})""",
    "PHINF": """
        info = infos.get({a})             # (status word, flags, invalid)
        if info is None:
            values = _phinf_values({a}, product)
            info = infos[{a}] = (values["extra"]["status_word"], values["flags"],
                                 values["invalid"])""",
}
_CYCLE_CODE["PHSPD"] = _CYCLE_CODE["PHLIN"]


@functools.lru_cache(maxsize=64)
def _cycle_builder(keys: tuple[str, ...]):
    """A function (groups, product, samples) -> number of invalid samples, that appends to
    ``samples`` the sample of each cycle of ``keys`` (a tuple of its regex groups each, from
    ``_cycle_patterns``) as ``_add`` and ``_cycle_sample`` build it: the same fields in the
    same order ("extra", the fields of the sentences in order, then PHINF's "flags" and
    "valid"; extra: status_word, sentences). A cycle the handlers would not take as it is
    raises (ValueError or _NotRegular) with the samples before it appended. Generated from
    the keys (as ``_sample_maker`` is from the fields), so that a cycle costs one pass of
    plain statements and one dict display. Needs ``_CLASS_DEFAULTS``."""
    groups, body, fields = [], [], []
    for key in keys:
        width = len(_CYCLE_FIELDS[key]) or 1
        names = {f"v{f}": f"v{len(body)}_{f}" for f in range(width)}
        mine = [f"g{len(groups) + f}" for f in range(re.compile(_CYCLE_LINE[key]).groups)]
        groups += mine
        body.append(_CYCLE_CODE[key].format(**names, **dict(zip("abcd", mine))))
        fields += [f"{name!r}: {names[f'v{f}']}" for f, name in enumerate(_CYCLE_FIELDS[key])]
    extra = '{"status_word": info[0], ' if "PHINF" in keys else "{"
    tail = ("""
        if info[1]:
            cyc["flags"] = info[1]        # a tuple already (as tuple(list) at the emit)
        if info[2]:
            cyc["valid"] = False
            invalid += 1""" if "PHINF" in keys else "")
    code = f"""
def build(groups, product, samples, float=float, new=object.__new__, cls=AttitudeSample):
    infos = {{}}                          # (the defaults: locals, cheaper than globals)
    invalid = 0
    append = samples.append
    for {", ".join(groups)}, in groups:{"".join(body)}
        cyc = {{"extra": {extra}"sentences": {list(keys)!r}}}, {", ".join(fields)}}}{tail}
        sample = new(cls)
        sample.__dict__ = cyc
        append(sample)
    return invalid
"""
    env = {"AttitudeSample": AttitudeSample, "_NotRegular": _NotRegular,
           "_phinf_values": _phinf_values}
    exec(code, env)
    return env["build"]


class OctansNmeaParser:
    """Streaming parser of OCTANS/PHINS NMEA output; emits one AttitudeSample per cycle."""

    # Clean spans of at least this many bytes try the HDT/ROT column parse (talker_columns):
    # its numpy and regex calls cost about 10 us whatever the size, the line-by-line path
    # about 3 us per sentence. An attribute, so that tests can force either path.
    column_min_bytes = 256
    # feed_reads takes runs of at least this many clean reads without feed() (see there); an
    # attribute, so that tests can force either way
    min_run_reads = 4

    def __init__(self, product: str = "octans", cycle_leader: str | None = None,
                 max_line: int = 200):
        if product not in ("octans", "phins"):
            raise ValueError(f"product must be 'octans' or 'phins', not {product!r}")
        if cycle_leader is not None and cycle_leader not in SENTENCES:
            raise ValueError(f"unknown cycle_leader {cycle_leader!r}")
        self.product = product
        self.cycle_leader = cycle_leader
        self.max_line = max_line
        self.counters = new_counters("sentences", "unknown", "field_errors", "non_printable",
                                     "truncated", "too_long")
        self._buf = b""
        self._lost = False
        self._cycle: dict | None = None   # the pending cycle's sample fields (see _add)
        self._sentences: list[str] = []   # and its sentence keys

    @property
    def buffered(self) -> int:
        return len(self._buf)

    # -- framing -----------------------------------------------------------------------------
    def feed(self, data: bytes) -> list[AttitudeSample]:
        """Parse ``data`` (any chunk of the stream); returns the cycles it completed."""
        self.counters["bytes"] += len(data)
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        out: list[AttitudeSample] = []
        # Framing is local (a candidate runs from its '$' to the next CR, LF or '$'), so the
        # bytes before the first '$', the span of whole lines up to the last CR LF and the rest
        # can be framed one after the other with the same result as all at once.
        lo, hi = _clean_span(buf)
        rest = buf
        if hi:
            if lo:
                self._feed_framed(buf[:lo], out)
            span = buf if lo == 0 and hi == len(buf) else buf[lo:hi]
            if not self._feed_clean(span, out):
                self._feed_framed(span, out)
            rest = buf[hi:]
        if not rest:
            self._buf = b""
        elif rest[0] == 36 and len(rest) <= self.max_line and not _TERM.search(rest, 1):
            self._buf = rest              # the start of a sentence ('$', no end yet): waits
        else:
            self._buf = rest[self._feed_framed(rest, out):]
        return out

    def _feed_framed(self, buf: bytes, out: list) -> int:
        """The general framer over ``buf``: every candidate and every byte between them decided
        and counted. Returns the bytes consumed (the rest is an incomplete sentence)."""
        c = self.counters
        if len(buf) < SMALL_BUFFER:
            fr = frame_sentences_py(buf, self.max_line)
            starts, stops, codes, gap_sep, gap_discard = (
                fr.start, fr.stop, fr.code, fr.gap_sep, fr.gap_discard)
        else:
            fr = frame_sentences(buf, self.max_line)
            starts, stops, codes = fr.start.tolist(), fr.stop.tolist(), fr.code.tolist()
            gap_sep, gap_discard = fr.gap_sep.tolist(), fr.gap_discard.tolist()
        for i, code in enumerate(codes):
            c["separator_bytes"] += gap_sep[i]
            if gap_discard[i]:
                self._drop(gap_discard[i])
            c["sentences"] += 1
            start, stop = starts[i], stops[i]
            if code == OK:
                self._dispatch(buf[start + 1:stop - 3].decode("ascii"), stop - start, out)
            else:
                self._count_bad_frame(code, 1 if code == TOO_LONG else stop - start)
        c["separator_bytes"] += fr.tail_sep
        if fr.tail_discard:
            self._drop(fr.tail_discard)
        return fr.consumed

    def _feed_clean(self, span: bytes, out: list) -> bool:
        """``span`` ('$' ... CR LF) when it is only good-framed sentences; False (nothing done)
        when it is not, and the general framer must decide."""
        if len(span) >= self.column_min_bytes:
            columns = talker_columns(span, self.max_line)
            if columns is not None and self._talker_cycles(columns, out):
                return True
        if len(span) < SMALL_BUFFER:
            k = span.count(b"\r\n")
            if not _only_lines(span, k):
                return False
            lines = span.decode("ascii").split("\r\n")
            lines.pop()                   # the span ends in CR LF: an empty last piece
            done = self._clean_lines(lines, _prefix_xor(span), out)
            if done < len(span):          # a line failed a check: the general framer decides
                self._feed_framed(span[done:], out)   # from it (framing is local)
            return True
        lines = clean_lines_np(span, self.max_line)
        if lines is None:
            return False
        _, start, cr = lines
        self._count_lines(start.size)
        text = span.decode("ascii")
        for s, e in zip(start.tolist(), cr.tolist()):
            self._dispatch(text[s + 1:e - 3], e - s, out)
        return True

    def _count_lines(self, k: int) -> None:
        """k sentence candidates, each followed by its CR LF."""
        self.counters["sentences"] += k
        self.counters["separator_bytes"] += 2 * k

    def _count_bad_frame(self, code: int, nbytes: int) -> None:
        c = self.counters
        if code == BAD_CHECKSUM:
            c["checksum_errors"] += 1
        else:
            c["framing_errors"] += 1
            if code in _FRAMING_SUBCOUNTER:
                c[_FRAMING_SUBCOUNTER[code]] += 1
        self._drop(nbytes)

    def flush(self) -> list[AttitudeSample]:
        """End of stream: a partial sentence is a framing error; emit the pending cycle."""
        if self._buf:
            # the framers leave only an incomplete sentence ('$' ...) in the buffer
            self.counters["sentences"] += 1
            self._count_bad_frame(TRUNCATED, len(self._buf))
            self._buf = b""
        return self._emit()

    def _drop(self, n: int) -> None:
        self.counters["discarded_bytes"] += n
        self._lost = True

    # -- sentences ---------------------------------------------------------------------------
    def _clean_lines(self, lines: list[str], xor: bytes, out: list) -> int:
        """The lines ('$' text '*hh', no CR LF) of a short span that passed ``_only_lines``,
        each checked (5 to ``max_line`` long, '*hh' with the XOR of the text; ``xor``: the
        span's ``_prefix_xor``), so that it is one OK candidate of ``frame_sentences``, and
        dispatched (``_dispatch_lines``: as ``_dispatch`` and ``_add`` do, inlined, about a
        quarter cheaper a read: the common case of the short reads a replay or a live port
        gives). It stops at the first line that fails a check (the general framer decides from
        there) and returns the index in the span where it stopped."""
        max_line, hex_pair = self.max_line, _HEX_PAIR
        pos = 0
        for done, line in enumerate(lines):
            n = len(line)
            # the text between '$' and '*' is xor[pos + 1 .. pos + n - 4]
            if (n < 5 or n > max_line or line[-3] != "*"
                    or hex_pair.get(line[-2:]) != xor[pos + n - 4] ^ xor[pos]):
                break
            pos += n + 2
        else:
            done = len(lines)
        self._dispatch_lines(lines[:done] if done < len(lines) else lines, out)
        return pos

    def _dispatch(self, text: str, nbytes: int, out: list) -> None:
        """A framed, checksum-valid, printable sentence (between '$' and '*')."""
        c = self.counters
        outcome, key, values = self._parse_fields(text)
        if outcome == GOOD:
            self._accept(key, values, nbytes, out)
        elif outcome == UNKNOWN:
            c["unknown"] += 1
            c["frame_bytes"] += nbytes
        else:
            c["out_of_range" if outcome == RANGE else "field_errors"] += 1
            self._drop(nbytes)

    def _accept(self, key: str, values: dict, nbytes: int, out: list) -> None:
        """A good sentence: counted, into the cycle."""
        c = self.counters
        c["frames"] += 1
        c["frame_bytes"] += nbytes
        if self._lost:
            c["resyncs"] += 1
            self._lost = False
        self._add(key, values, out)

    def _parse_fields(self, text: str) -> tuple[int, str | None, dict | None]:
        fields = text.split(",")
        key, handler, min_fields = _ROUTES.get(fields[0]) or _route(fields)
        if handler is None:
            return UNKNOWN, key, None
        try:
            if len(fields) < min_fields:
                raise FieldError("too few fields")
            return GOOD, key, handler(fields, self.product)
        except RangeError:
            return RANGE, key, None
        except (FieldError, ValueError):
            return FIELD, key, None

    # -- HDT / ROT columns ------------------------------------------------------------------
    def _talker_cycles(self, columns, out: list) -> bool:
        """Cycles of a span of good HDT/ROT lines (``talker_columns``): the whole cycles inside
        it built from the columns, the lines before the first and from the last cycle start
        one by one. False (nothing done) when it holds no whole cycle."""
        rot, values, start, cr = columns
        if self.cycle_leader == "HDT" and _CLASS_DEFAULTS:
            return self._hdt_led_cycles(columns, out)
        keys = _HDT_ROT[rot.view(np.int8)].tolist()
        bounds = self._cycle_starts(rot, keys)
        if len(bounds) < 2:
            return False
        self._count_lines(len(keys))
        first, last = bounds[0], bounds[-1]
        for i in range(first):            # they continue the pending cycle
            self._accept(keys[i], _talker_values(rot[i], values[i]), int(cr[i] - start[i]), out)
        out.extend(self._emit())          # a cycle ends where the first whole one starts
        tail = [(keys[i], _talker_values(rot[i], values[i]), int(cr[i] - start[i]))
                for i in range(last, len(keys))]
        c = self.counters
        c["frames"] += last - first       # lines back to back: '$' .. CR, then LF
        c["frame_bytes"] += int(cr[last - 1] + 2 - start[first]) - 2 * (last - first)
        # (a resync, if bytes were lost before, is counted by the first tail line's _accept)
        samples = _talker_samples(values, keys, bounds)
        c["samples"] += len(samples)
        out.extend(samples)
        for key, value, n in tail:        # they open the next pending cycle
            self._accept(key, value, n, out)
        return True

    def _hdt_led_cycles(self, columns, out: list) -> bool:
        """``_talker_cycles`` with ``cycle_leader`` "HDT" (the usual gyrocompass set-up), which
        needs no list of keys: a cycle is an HDT line and the ROT lines after it, the lines
        before the first HDT continue the pending cycle (all ROT), the last HDT and its ROTs
        open the next one."""
        rot, values, start, cr = columns
        bounds = (~rot).nonzero()[0].tolist()
        if len(bounds) < 2:
            return False
        self._count_lines(len(values))
        first, last = bounds[0], bounds[-1]
        accept = self._accept
        for i in range(first):            # they continue the pending cycle
            accept("ROT", {"extra": {"rate_of_turn_dpm": values[i]}},
                   int(cr[i] - start[i]), out)
        out.extend(self._emit())          # a cycle ends where the first whole one starts
        c = self.counters
        c["frames"] += last - first       # lines back to back: '$' .. CR, then LF
        c["frame_bytes"] += int(cr[last - 1] + 2 - start[first]) - 2 * (last - first)
        samples = _hdt_led_samples(values, bounds)
        c["samples"] += len(samples)
        out.extend(samples)
        # (a resync, if bytes were lost before, is counted by the first tail line's _accept)
        tail = cr[last:] - start[last:]
        accept("HDT", {"heading_true_deg": values[last]}, int(tail[0]), out)
        for i in range(last + 1, len(values)):     # they open the next pending cycle
            accept("ROT", {"extra": {"rate_of_turn_dpm": values[i]}}, int(tail[i - last]), out)
        return True

    def _cycle_starts(self, rot: np.ndarray, keys: list[str]) -> list[int]:
        """Lines that start a new cycle (``_add``'s rule, from the current pending cycle)."""
        leader = self.cycle_leader
        if leader is not None:
            if leader == "HDT":
                return np.flatnonzero(~rot).tolist()
            return np.flatnonzero(rot).tolist() if leader == "ROT" else []
        seen = set(self._sentences) if self._cycle is not None else set()
        bounds = []
        for i, key in enumerate(keys):
            if key in seen:
                bounds.append(i)
                seen = {key}
            else:
                seen.add(key)
        return bounds

    # -- many reads at once ------------------------------------------------------------------
    def feed_reads(self, data: bytes, ends, flush_before) -> tuple[list[AttitudeSample],
                                                                   list[int], list[bool]]:
        """n reads at once: read i is ``data[ends[i - 1]:ends[i]]`` (``ends`` non-decreasing,
        ``ends[-1] == len(data)``), with ``flush()`` called before it where
        ``flush_before[i]``. Returns (samples, reads, flushed): the samples, in order, that the
        loop

            for i in range(n):
                if flush_before[i]: out += [(s, i - 1) for s in parser.flush()]
                out += [(s, i) for s in parser.feed(read_i)]

        gives, and reads[j] the index that loop pairs sample j with: i for a sample of
        ``feed(read_i)``, i - 1 for one of the flush before read i (-1: the flush before read 0
        emitted a cycle pending from before this data), and flushed[j] whether it came from a
        flush (then it was emitted while read reads[j] + 1 was handed over: replay needs both,
        the arrival that stamps the sample and the read it is emitted at). The counters and the
        state left (bytes buffered, pending cycle, lost state) are also the loop's.

        Reads whose bytes are only clean lines (``_ReadPlan``; a flush between them cuts no
        line) are dispatched line by line without feed(), a flush being a cut in the line
        stream (``_feed_run``); among them, runs of reads that are each one whole cycle of the
        usual sentences between two flushes are parsed into their samples by one regex per run
        (``_cycle_reads``). Every other read goes through feed() itself."""
        data = bytes(data)
        flush = [bool(f) for f in flush_before]
        n = len(flush)
        ends = np.asarray(ends, np.int64).reshape(-1)
        if (ends.size != n or (n == 0 and data)
                or (n and (ends[0] < 0 or ends[-1] != len(data) or (np.diff(ends) < 0).any()))):
            raise ValueError("ends: one non-decreasing offset per flag, the last len(data)")
        out: list[AttitudeSample] = []
        reads: list[int] = []
        flushed: list[bool] = []
        if n == 0:
            return out, reads, flushed
        plan = _plan_reads(data, ends, flush, self.max_line)
        offsets = [0] + ends.tolist()
        i = 0
        while i < n:
            if flush[i]:
                self._flushed(out, reads, flushed, i - 1)
            # a run can start only where feed() would hold nothing back; a short one costs
            # less through feed() (_feed_run's numpy calls cost about 15 us whatever its size)
            j = i if self._buf else self._run_end(plan, flush, i)
            if j - i >= self.min_run_reads:
                self._feed_run(data, plan, ends, flush, i, j, out, reads, flushed)
                i = j
                continue
            got = self.feed(data[offsets[i]:offsets[i + 1]])
            if got:
                out += got
                reads += [i] * len(got)
                flushed += [False] * len(got)
            i += 1
        return out, reads, flushed

    def _flushed(self, out: list, reads: list, flushed: list, read: int) -> None:
        """flush(), its samples given to ``read``."""
        got = self.flush()
        if got:
            out += got
            reads += [read] * len(got)
            flushed += [True] * len(got)

    @staticmethod
    def _run_end(plan: _ReadPlan, flush: list, i: int) -> int:
        """The end j of the reads i .. j - 1 that ``_feed_run`` can take (i when none): read i
        starts at a clean line, every byte to the end of read j - 1 is in clean lines and ends
        at a line boundary (so nothing is left buffered), and no flush between them falls
        inside a line (it would cut it: a truncated sentence, for feed() to count)."""
        if plan.line_at_start[i] < 0:
            return i
        covered, at_line, cuts_line = plan.covered, plan.at_line, plan.cuts_line
        n = len(covered)
        j = best = i
        while j < n and covered[j] and (j == i or not (flush[j] and cuts_line[j - 1])):
            if at_line[j]:
                best = j + 1
            j += 1
        return best

    def _feed_run(self, data: bytes, plan: _ReadPlan, ends: np.ndarray, flush: list, i: int,
                  j: int, out: list, reads: list, flushed: list) -> None:
        """Reads i .. j - 1 of ``_run_end`` (the flush before read i already done): their clean
        lines in order, each dispatched as feed() would in the read that holds its CR, the
        flushes before reads i + 1 .. j - 1 emitting the pending cycle between lines."""
        s = int(ends[i - 1]) if i else 0
        e = int(ends[j - 1])
        self.counters["bytes"] += e - s
        k0 = plan.line_at_start[i]
        k1 = int(np.searchsorted(plan.cr, e))        # lines whose CR comes before e
        text = data[s:e].decode("ascii")             # clean lines: printable ASCII

        def lines(a: int, b: int) -> list[str]:     # the run's lines a .. b - 1, split apart
            if a >= b:
                return []
            return text[int(plan.start[k0 + a]) - s:int(plan.cr[k0 + b - 1]) - s].split("\r\n")

        line_read = np.searchsorted(ends[i:j], plan.cr[k0:k1], side="right") + i
        # first[r - i]: the first line dispatched by read r or later (first[j - i] == k1 - k0)
        first = np.searchsorted(line_read, np.arange(i, j + 1))
        line_read = line_read.tolist()
        # reads that may be one cycle of the regex path: whole lines, at least one, between two
        # flushes (the pending cycle is None before, and the flush after emits the cycle)
        if type(self)._add is OctansNmeaParser._add and _CLASS_DEFAULTS:
            fl = plan.flush
            whole = plan.at_line_np[i:j].copy()      # ends at a line boundary
            whole[1:] &= plan.at_line_np[i:j - 1]    # and starts at one (read i: at a line)
            starts_cycle = (whole & fl[i:j] & fl[i + 1:j + 1] & (np.diff(first) > 0)).tolist()
        else:
            starts_cycle = [False] * (j - i)
        first = first.tolist()
        # the regex path takes at most `chunk` reads a call, doubled after each call that took
        # them all: a read it cannot take (the line-by-line way decides) then wastes no more
        # regex work than the reads it took before, so the work stays linear in the reads
        chunk = 16
        r = i
        while r < j:
            if r > i and flush[r]:
                self._flushed(out, reads, flushed, r - 1)
            if starts_cycle[r - i]:
                b = self._cycle_reads(text, s, ends, first, lines, starts_cycle, i, r,
                                      min(j, r + chunk), out, reads, flushed)
                chunk = min(2 * chunk, 4096) if b == r + chunk else 1
                if b > r:
                    r = b
                    continue
            g = r + 1                                # line by line up to the next such read
            while g < j and not starts_cycle[g - i]:
                g += 1
            pos = first[r - i]
            for q in range(r + 1, g):
                if flush[q]:
                    cut = first[q - i]
                    self._run_lines(lines(pos, cut), line_read[pos:cut], out, reads, flushed)
                    pos = cut
                    self._flushed(out, reads, flushed, q - 1)
            cut = first[g - i]
            self._run_lines(lines(pos, cut), line_read[pos:cut], out, reads, flushed)
            r = g

    def _run_lines(self, lines: list[str], line_read: list, out: list, reads: list,
                   flushed: list) -> None:
        """``_dispatch_lines`` in a run: a sample that line k emits goes to read line_read[k]."""
        at: list[int] = []
        self._dispatch_lines(lines, out, at)
        reads += [line_read[k] for k in at]
        flushed += [False] * len(at)

    def _cycle_reads(self, text: str, s: int, ends: np.ndarray, first: list, lines,
                     starts_cycle: list, i: int, r: int, j: int, out: list, reads: list,
                     flushed: list) -> int:
        """The regex path of ``_feed_run``: from read r (to j at most), the reads that are each
        one cycle of the sentences of read r (``_cycle_patterns``) in their usual shape, with
        good values. Their samples and counters are those of the cycle rule; returns the read
        after them (r when read r is not such a cycle)."""
        m = first[r + 1 - i] - first[r - i]
        b = r + 1
        while b < j and starts_cycle[b - i] and first[b + 1 - i] - first[b - i] == m:
            b += 1
        keys = []
        for line in lines(first[r - i], first[r + 1 - i]):
            fields = line[1:-3].split(",")
            keys.append((_ROUTES.get(fields[0]) or _route(fields))[0])
        keys = tuple(keys)
        patterns = _cycle_patterns(keys)
        leader = self.cycle_leader
        if patterns is None or (leader is not None and leader in keys[1:]):
            return r                              # the rule cuts such a read: not one cycle
        one, run = patterns
        pos = (int(ends[r - 1]) if r else 0) - s
        stop = int(ends[b - 1]) - s
        # a match is m whole lines from a '$' at a line start: b - r matches over the b - r
        # reads of m lines each cover them all, one per read; fewer, and the reads that match
        # are those up to where the run of cycles from pos ends
        groups = one.findall(text, pos, stop)
        if len(groups) < b - r:
            groups = one.findall(text, pos, run.match(text, pos, stop).end())
        if one.groups == 1:
            groups = [(g,) for g in groups]
        samples: list[AttitudeSample] = []
        try:
            invalid = _cycle_builder(keys)(groups, self.product, samples)
        except (ValueError, _NotRegular):     # the cycles before the first odd one
            invalid = sum(not sample.valid for sample in samples)
        c = len(samples)
        if not c:
            return r
        k = c * m                                 # good sentences, each followed by CR LF
        counters = self.counters
        counters["sentences"] += k
        counters["separator_bytes"] += 2 * k
        counters["frames"] += k
        counters["frame_bytes"] += (int(ends[r + c - 1]) - s - pos) - 2 * k
        counters["samples"] += c
        counters["invalid"] += invalid
        if self._lost:                            # the first good sentence after a loss
            counters["resyncs"] += 1
            self._lost = False
        out += samples
        reads += range(r, r + c)
        flushed += [True] * c             # each read's cycle: closed by the flush after it
        # as the last emit leaves it (read only while a cycle is pending, but the same state)
        self._sentences = samples[-1].extra["sentences"]
        return r + c

    def _dispatch_lines(self, lines: list[str], out: list, emitted_at: list | None = None) -> None:
        """Clean lines ('$' text '*hh', already checked: each one OK candidate of
        ``frame_sentences``), each dispatched as ``_dispatch`` and ``_add`` do, inlined: the
        same outcomes, counters and cycles. With ``emitted_at``, the index of the line whose
        arrival emitted each new sample is appended to it (feed_reads gives it to its read)."""
        if not lines:
            return
        c = self.counters
        product, leader = self.product, self.cycle_leader
        routes = _ROUTES
        add = self._add
        # every good sentence goes through _add, the hook a subclass may watch: the inline
        # copy of it (when a cycle is pending) only when it is this class's own
        inline = type(self)._add is OctansNmeaParser._add
        lost, cyc = self._lost, self._cycle
        bad = bad_bytes = 0
        for k, line in enumerate(lines):
            fields = line[1:-3].split(",")
            key, handler, min_fields = routes.get(fields[0]) or _route(fields)
            if handler is None:
                c["unknown"] += 1
                bad += 1                  # not a frame, but its bytes are frame bytes
                continue
            try:
                if len(fields) < min_fields:
                    raise FieldError("too few fields")
                values = handler(fields, product)
            except RangeError:
                c["out_of_range"] += 1
            except (FieldError, ValueError):
                c["field_errors"] += 1
            else:
                if lost:
                    c["resyncs"] += 1
                    lost = False
                if inline and cyc is not None:    # _add, spelt out
                    sentences = self._sentences
                    if key == leader if leader is not None else key in sentences:
                        out.append(self._emit_sample())
                        if emitted_at is not None:
                            emitted_at.append(k)
                        cyc = self._cycle = {"extra": {}}
                        self._sentences = [key]
                    else:
                        sentences.append(key)
                    if key in _PLAIN:
                        cyc.update(values)
                    else:
                        _merge(cyc, values)
                    continue
                before = len(out)
                add(key, values, out)
                if emitted_at is not None:
                    emitted_at += [k] * (len(out) - before)
                cyc = self._cycle
                continue
            bad += 1                      # a field or range error: dropped
            bad_bytes += len(line)
            lost = True
        self._lost = lost
        done = len(lines)
        c["sentences"] += done            # each followed by its CR LF
        c["separator_bytes"] += 2 * done
        c["frames"] += done - bad
        c["frame_bytes"] += sum(map(len, lines)) - bad_bytes
        c["discarded_bytes"] += bad_bytes

    # -- vectorised bulk path ----------------------------------------------------------------
    def feed_arrays(self, data: bytes) -> dict[str, np.ndarray]:
        """Bulk path: every good sentence of ``data`` as one row of column arrays.

        Same framing, checks and counters as ``feed`` (``samples``/``invalid`` excepted: no
        cycles are assembled here, so do not mix it with ``feed`` on one parser). HDT, THS and
        ROT in their standard shape are validated and parsed with numpy; other sentences go
        through the same handlers as ``feed``. Missing values are NaN in these arrays.
        Columns: sentence (str), heading_true_deg, roll_deg, pitch_deg, rate_of_turn_dpm,
        valid (the sentence itself does not flag the data invalid).
        """
        c = self.counters
        c["bytes"] += len(data)
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        fr = frame_sentences(buf, self.max_line)
        self._buf = buf[fr.consumed:]
        arr = fr.arr
        ok = np.flatnonzero(fr.code == OK)
        m = ok.size
        outcome = np.full(m, -1, np.int8)
        cols = {name: np.full(m, np.nan) for name in _ARRAY_COLUMNS}
        keys = np.empty(m, object)
        valid = np.ones(m, bool)
        _bulk_standard(arr, fr.start[ok], fr.stop[ok], outcome, keys, cols, valid)
        for j in np.flatnonzero(outcome < 0).tolist():
            i = ok[j]
            res, key, values = self._parse_fields(
                buf[fr.start[i] + 1:fr.stop[i] - 3].decode("ascii"))
            outcome[j] = res
            keys[j] = key
            if res == GOOD:
                merged = {**values.get("extra", {}), **values}
                for name in _ARRAY_COLUMNS:
                    if merged.get(name) is not None:
                        cols[name][j] = merged[name]
                valid[j] = not values.get("invalid", False)
        self._bulk_counters(fr, ok, outcome)
        good = outcome == GOOD
        result = {name: col[good] for name, col in cols.items()}
        result["sentence"] = keys[good]
        result["valid"] = valid[good]
        return result

    def _bulk_counters(self, fr, ok: np.ndarray, outcome: np.ndarray) -> None:
        c = self.counters
        code = fr.code.copy()
        full = np.full(code.size, GOOD, np.int8)   # per candidate: outcome or framing code
        full[ok] = outcome
        nbytes = np.where(code == TOO_LONG, 1, fr.stop - fr.start)
        c["sentences"] += int(code.size)
        c["separator_bytes"] += int(fr.gap_sep.sum()) + fr.tail_sep
        c["checksum_errors"] += int((code == BAD_CHECKSUM).sum())
        framing = (code != OK) & (code != BAD_CHECKSUM)
        c["framing_errors"] += int(framing.sum())
        for sub, name in _FRAMING_SUBCOUNTER.items():
            c[name] += int((code == sub).sum())
        is_ok = code == OK
        good = is_ok & (full == GOOD)
        unknown = is_ok & (full == UNKNOWN)
        c["frames"] += int(good.sum())
        c["unknown"] += int(unknown.sum())
        c["field_errors"] += int((is_ok & (full == FIELD)).sum())
        c["out_of_range"] += int((is_ok & (full == RANGE)).sum())
        kept = good | unknown
        c["frame_bytes"] += int(nbytes[kept].sum())
        c["discarded_bytes"] += int(nbytes[~kept].sum() + fr.gap_discard.sum()) + fr.tail_discard
        # Lost/resync state machine, vectorised: events in stream order are (gap: set lost if
        # bytes were discarded) then (sentence: good clears, bad sets, unknown keeps).
        n = code.size
        ev = np.full(2 * n + 2, -1, np.int8)
        ev[0] = int(self._lost)
        ev[1:2 * n + 1:2] = np.where(fr.gap_discard > 0, 1, -1)
        ev[2:2 * n + 2:2] = np.where(good, 0, np.where(unknown, -1, 1))
        ev[-1] = 1 if fr.tail_discard else -1
        last = np.maximum.accumulate(np.where(ev >= 0, np.arange(ev.size), 0))
        state = ev[last]
        lost_before = state[1:2 * n + 1:2].astype(bool)
        c["resyncs"] += int((good & lost_before).sum())
        self._lost = bool(state[-1])

    # -- cycles ------------------------------------------------------------------------------
    def _add(self, key: str, values: dict, out: list) -> None:
        """A good sentence's handler values into the cycle (after emitting the cycle it ends):
        a later value overwrites, None sets nothing, flags are kept once in order of arrival.

        The pending cycle is the dict of the fields its sample will have: "extra" always, the
        plain fields set so far, "flags" (a list) once a flag is set, "valid" (False) once a
        sentence says invalid; its sentence keys are ``_sentences``."""
        cyc = self._cycle
        if cyc is not None:
            sentences = self._sentences
            if key == self.cycle_leader if self.cycle_leader is not None else key in sentences:
                out.append(self._emit_sample())
                cyc = None
            else:
                sentences.append(key)
        if cyc is None:
            cyc = self._cycle = {"extra": {}}
            self._sentences = [key]
        if key in _PLAIN:
            cyc.update(values)
        else:
            _merge(cyc, values)

    def _emit(self) -> list[AttitudeSample]:
        """The pending cycle's sample, if there is one."""
        return [] if self._cycle is None else [self._emit_sample()]

    def _emit_sample(self) -> AttitudeSample:
        cyc = self._cycle
        self._cycle = None
        c = self.counters
        c["samples"] += 1
        if "valid" in cyc:                # only ever False
            c["invalid"] += 1
        return _cycle_sample(cyc, self._sentences)


_MERGED = frozenset(("extra", "flags", "invalid"))


def _merge(cyc: dict, values: dict) -> None:
    """A handler's values into a pending cycle of ``_add``: see there."""
    if values.keys() == _PHINF_KEYS:      # PHINF (and any flags + invalid + extra), quicker
        if values["flags"]:
            _merge_flags(cyc, values["flags"])
        if values["invalid"]:
            cyc["valid"] = False
        if values["extra"]:
            _merge_extra(cyc["extra"], values["extra"])
        return
    for name, value in values.items():
        if value is None:
            continue
        if name not in _MERGED:
            cyc[name] = value
        elif name == "extra":
            _merge_extra(cyc["extra"], value)
        elif name == "flags":
            if value:
                _merge_flags(cyc, value)
        elif value:                       # "invalid"
            cyc["valid"] = False


_PHINF_KEYS = {"flags": 0, "invalid": 0, "extra": 0}.keys()


def _merge_extra(extra: dict, value: dict) -> None:
    for k, v in value.items():
        if v is not None:
            extra[k] = v


def _merge_flags(cyc: dict, value) -> None:
    flags = cyc.get("flags")
    if flags is None:
        flags = cyc["flags"] = []
    for flag in value:
        if flag not in flags:
            flags.append(flag)

# True when every AttitudeSample field but ``extra`` has its default as a class attribute (a
# plain dataclass without __post_init__): a new object then equals AttitudeSample(**given) once
# the given fields and ``extra`` are stored, whatever the others. _cycle_sample and
# _hdt_led_samples store only those (0.3 us a sample less than the class call); without it,
# the class call.
_CLASS_DEFAULTS = (not hasattr(AttitudeSample, "__slots__")
                   and not hasattr(AttitudeSample, "__post_init__")
                   and all(f.name == "extra"
                           or (f.default is not dataclasses.MISSING
                               and AttitudeSample.__dict__.get(f.name, f) is f.default)
                           for f in dataclasses.fields(AttitudeSample)))


def _cycle_sample(cyc: dict, sentences: list[str]) -> AttitudeSample:
    """The sample of a pending cycle of ``_add`` (the dict is consumed): its fields, flags as a
    tuple, extra with the sentences last."""
    cyc["extra"]["sentences"] = sentences
    flags = cyc.get("flags")
    if flags is not None:
        cyc["flags"] = tuple(flags)
    if not _CLASS_DEFAULTS:
        return AttitudeSample(**cyc)
    sample = _new_object(AttitudeSample)
    sample.__dict__ = cyc                 # the handlers' keys are field names
    return sample


_new_object = object.__new__


def _sample_maker(*given: str):
    """A function (*given values) -> AttitudeSample equal to ``AttitudeSample(**given)``
    (every other field at its default), that allocates the object and stores the fields itself,
    on a line run once per cycle. AttitudeSample is a plain dataclass whose defaults are class
    attributes, so only the given fields (and those with a default factory) are stored: 0.11 us
    against 0.35 us for the class call (0.19 us when it was a slots class and every slot had to
    be stored). Generated from the dataclass fields, so it follows the class; a class with a
    ``__post_init__`` gets the class call."""
    cls = AttitudeSample
    if hasattr(cls, "__post_init__"):
        return lambda *values: cls(**dict(zip(given, values)))
    slots = hasattr(cls, "__slots__")
    env = {"_new": object.__new__, "_cls": cls}
    body = []
    for f in dataclasses.fields(cls):
        if f.name in given:
            value = f.name
        elif f.default is not dataclasses.MISSING:
            if not slots and cls.__dict__.get(f.name, dataclasses.MISSING) is f.default:
                continue                  # the class attribute is the default
            if f.default in (None, True, False) or (type(f.default) is tuple and not f.default):
                value = repr(f.default)   # a constant: cheaper than a global
            else:
                env["_default_" + f.name] = f.default
                value = "_default_" + f.name
        else:
            env["_factory_" + f.name] = f.default_factory
            value = f"_factory_{f.name}()"
        body.append(f"    sample.{f.name} = {value}\n")
    exec(f"def make({', '.join(given)}):\n    sample = _new(_cls)\n{''.join(body)}"
         f"    return sample\n", env)
    return env["make"]


_heading_sample = _sample_maker("heading_true_deg", "extra")


def _talker_samples(values: list, keys: list[str], bounds: list[int]) -> list[AttitudeSample]:
    """The cycles [bounds[j], bounds[j + 1]) of good HDT/ROT lines as ``_add`` and
    ``_cycle_sample`` build them: heading from the cycle's last HDT, extra rate_of_turn_dpm
    from its last ROT, then extra sentences.

    Such a cycle is its first line then only lines of the other type (a line of the first
    one's type starts the next cycle, by the leader rule as by the repeat rule), so the last
    of each type is the first line or the cycle's last line.
    """
    make = _heading_sample
    return [(make(values[a], {"sentences": keys[a:b]} if b - a == 1 else
                  {"rate_of_turn_dpm": values[b - 1], "sentences": keys[a:b]})
             if keys[a] == "HDT" else
             make(None if b - a == 1 else values[b - 1],
                  {"rate_of_turn_dpm": values[a], "sentences": keys[a:b]}))
            for a, b in zip(bounds, bounds[1:])]


def _hdt_led_samples(values: list, bounds: list[int]) -> list[AttitudeSample]:
    """``_talker_samples`` when every cycle [bounds[j], bounds[j + 1]) is an HDT line and then
    only ROT lines (``cycle_leader`` "HDT"): heading from the HDT, extra rate_of_turn_dpm from
    the last ROT, then extra sentences. Needs ``_CLASS_DEFAULTS``."""
    new, cls = object.__new__, AttitudeSample
    samples = [new(cls) for _ in range(len(bounds) - 1)]
    for sample, a, b in zip(samples, bounds, bounds[1:]):
        sample.heading_true_deg = values[a]
        n = b - a
        sample.extra = (
            {"sentences": ["HDT"]} if n == 1 else
            {"rate_of_turn_dpm": values[b - 1], "sentences": ["HDT", "ROT"]} if n == 2 else
            {"rate_of_turn_dpm": values[b - 1], "sentences": ["HDT"] + ["ROT"] * (n - 1)})
    return samples


def parse_sentence(line: bytes | str, product: str = "octans") -> AttitudeSample | None:
    """One complete sentence -> the sample it alone makes, or None when it is rejected."""
    parser = OctansNmeaParser(product=product)
    if isinstance(line, str):
        line = line.encode("latin-1")
    parser.feed(line.rstrip(b"\r\n") + b"\r\n")
    samples = parser.flush()
    return samples[0] if samples else None


# -- encoder --------------------------------------------------------------------------------

def sentence(body: str) -> bytes:
    """'$' body '*' hh CR LF."""
    raw = body.encode("ascii")
    return b"$" + raw + b"*%02X\r\n" % nmea_checksum(raw)


def encode_cycle(sample: AttitudeSample, protocol: str = "gyrocompas1",
                 status_word: int = 0) -> bytes:
    """One output cycle in our signs -> bytes.

    protocols: "gyrocompas1" (HEHDT, PHTRO, PHINF), "octans_std1" (+ PHLIN, PHSPD),
    "phins_standard" (HEHDT, PIXSE ATITUD/HEAVE_/STDHRP/TIME__), "phoct".
    """
    h = sample.heading_true_deg
    hdg = "" if h is None else f"{h:.3f}"
    lines = []
    if protocol in ("gyrocompas1", "octans_std1"):
        lines.append(f"HEHDT,{hdg},T")
        pitch, roll = sample.pitch_deg or 0.0, sample.roll_deg or 0.0
        lines.append(f"PHTRO,{abs(pitch):.2f},{'M' if pitch >= 0 else 'P'},"
                     f"{abs(roll):.2f},{'T' if roll >= 0 else 'B'}")
        if protocol == "octans_std1":
            lines.append(f"PHLIN,{sample.surge_m or 0.0:.3f},{sample.sway_m or 0.0:.3f},"
                         f"{sample.heave_m or 0.0:.3f}")
            lines.append(f"PHSPD,{sample.surge_speed_mps or 0.0:.3f},"
                         f"{sample.sway_speed_mps or 0.0:.3f},{sample.heave_speed_mps or 0.0:.3f}")
        lines.append(f"PHINF,{status_word:08X}")
    elif protocol == "phins_standard":
        lines.append(f"HEHDT,{hdg},T")
        lines.append(f"PIXSE,ATITUD,{sample.roll_deg or 0.0:.3f},{-(sample.pitch_deg or 0.0):.3f}")
        lines.append(f"PIXSE,HEAVE_,{sample.surge_m or 0.0:.3f},{sample.sway_m or 0.0:.3f},"
                     f"{sample.heave_m or 0.0:.3f}")
        if sample.heading_std_deg is not None:
            lines.append(f"PIXSE,STDHRP,{sample.heading_std_deg:.3f},"
                         f"{sample.roll_std_deg or 0.0:.3f},{sample.pitch_std_deg or 0.0:.3f}")
        if sample.t_sensor is not None:
            lines.append(f"PIXSE,TIME__,{_hhmmss(sample.t_sensor, 6)}")
    elif protocol == "phoct":
        t = _hhmmss(sample.t_sensor or 0.0, 3)
        lines.append(
            f"PHOCT,01,{t},T,00,{h or 0.0:07.3f},T,{sample.roll_deg or 0.0:+08.3f},T,"
            f"{-(sample.pitch_deg or 0.0):+07.3f},T,{sample.heave_m or 0.0:+07.3f},T,"
            f"{sample.heave_m or 0.0:+07.3f},{sample.surge_m or 0.0:+07.3f},"
            f"{sample.sway_m or 0.0:+07.3f},{sample.heave_speed_mps or 0.0:+07.3f},"
            f"{sample.surge_speed_mps or 0.0:+07.3f},{sample.sway_speed_mps or 0.0:+07.3f},"
            f"{0.0:+08.2f}")
    else:
        raise ValueError(f"unknown protocol {protocol!r}")
    return b"".join(sentence(line) for line in lines)


def _hhmmss(t: float, decimals: int) -> str:
    t = t % 86400.0
    h, rem = divmod(t, 3600.0)
    m, s = divmod(rem, 60.0)
    width = 3 + decimals if decimals else 2
    return f"{int(h):02d}{int(m):02d}{s:0{width}.{decimals}f}"

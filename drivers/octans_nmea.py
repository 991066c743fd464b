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
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .framing import new_counters, nmea_checksum
from .samples import AttitudeSample

_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)")
_HEX = re.compile(r"[0-9A-Fa-f]{1,8}")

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
    table = PHINS_USER_STATUS_BITS if product == "phins" else OCTANS_STATUS_BITS
    invalid_mask = PHINS_INVALID_BITS if product == "phins" else OCTANS_INVALID_BITS
    flags = [table.get(bit, f"status_bit_{bit}") for bit in range(32) if word >> bit & 1]
    return flags, bool(word & invalid_mask)


class FieldError(ValueError):
    """A field that does not parse."""


class RangeError(ValueError):
    """A field that parses but is outside its physical range."""


def _num(text: str) -> float | None:
    """Strict NMEA number: optional sign, digits, optional fraction; empty -> None."""
    if not text:
        return None
    if not _NUMBER.fullmatch(text):
        raise FieldError(text)
    return float(text)


def _req(text: str) -> float:
    value = _num(text)
    if value is None:
        raise FieldError("empty")
    return value


def _hex(text: str) -> int:
    if not _HEX.fullmatch(text):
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
    if not re.fullmatch(r"\d{6}(\.\d*)?", text):
        raise FieldError(text)
    h, m, s = int(text[0:2]), int(text[2:4]), float(text[4:])
    if h > 23 or m > 59 or s >= 61.0:
        raise RangeError(text)
    return h * 3600 + m * 60 + s


def _neg(value: float | None) -> float | None:
    return None if value is None else -value


# Each handler returns a dict of AttitudeSample fields (None values are dropped later), with
# "extra" (dict) and "flags" (list) merged, and "invalid" (bool) making the sample invalid.

def _hdt(f, product):
    if f[2] != "T":
        raise FieldError(f[2])
    return {"heading_true_deg": _heading(_num(f[1]))}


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
    pitch, pitch_letter, roll, roll_letter = _num(f[1]), f[2], _num(f[3]), f[4]
    if pitch_letter not in ("M", "P") or roll_letter not in ("T", "B"):
        raise FieldError(pitch_letter + roll_letter)
    if (f[1][:1] in "+-" and f[1]) or (f[3][:1] in "+-" and f[3]):
        raise FieldError("signed magnitude")
    # conventions.md: pitch +mag for M (bow up), -mag for P; roll +mag for T, -mag for B.
    if pitch is not None and pitch_letter == "P":
        pitch = -pitch
    if roll is not None and roll_letter == "B":
        roll = -roll
    return {"pitch_deg": _angle(pitch, 90.0), "roll_deg": _angle(roll, 180.0)}


def _phlin(f, product):
    return {"surge_m": _num(f[1]), "sway_m": _num(f[2]), "heave_m": _num(f[3])}


def _phspd(f, product):
    return {"surge_speed_mps": _num(f[1]), "sway_speed_mps": _num(f[2]),
            "heave_speed_mps": _num(f[3])}


def _phcmp(f, product):
    lat = f[1]
    if lat:
        if not re.fullmatch(r"\d{4}(\.\d*)?", lat) or f[2] not in ("N", "S"):
            raise FieldError(lat)
        lat_deg = int(lat[:2]) + float(lat[2:]) / 60.0
        lat_deg = -lat_deg if f[2] == "S" else lat_deg
    else:
        lat_deg = None
    return {"extra": {"phcmp_lat_deg": lat_deg, "phcmp_speed_kn": _num(f[3])}}


def _phinf(f, product):
    if len(f[1]) != 8:
        raise FieldError(f[1])
    word = _hex(f[1])
    flags, invalid = status_flags(word, product)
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


def sentence_key(fields: list[str]) -> str:
    """Dispatch key of a sentence: 'HDT' for any talker's HDT, 'PIXSE,SUB', or the address."""
    addr = fields[0]
    if addr == "PIXSE" and len(fields) > 1:
        return "PIXSE," + fields[1]
    if len(addr) == 5 and addr[0] != "P" and addr[2:] in _TALKER_SENTENCES:
        return addr[2:]
    return addr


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
SMALL_BUFFER = 4096   # below this, frame_sentences_py (numpy costs ~100 us per call)


def frame_sentences_py(buf: bytes, max_line: int) -> Framed:
    """``frame_sentences`` in pure Python (same rules, same result; ``arr`` is None), for the
    short reads of a live serial port."""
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


class OctansNmeaParser:
    """Streaming parser of OCTANS/PHINS NMEA output; emits one AttitudeSample per cycle."""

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
        self._cycle: dict | None = None
        self._seen: set[str] = set()

    @property
    def buffered(self) -> int:
        return len(self._buf)

    # -- framing -----------------------------------------------------------------------------
    def feed(self, data: bytes) -> list[AttitudeSample]:
        """Parse ``data`` (any chunk of the stream); returns the cycles it completed."""
        c = self.counters
        c["bytes"] += len(data)
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        if len(buf) < SMALL_BUFFER:
            fr = frame_sentences_py(buf, self.max_line)
            starts, stops, codes, gap_sep, gap_discard = (
                fr.start, fr.stop, fr.code, fr.gap_sep, fr.gap_discard)
        else:
            fr = frame_sentences(buf, self.max_line)
            starts, stops, codes = fr.start.tolist(), fr.stop.tolist(), fr.code.tolist()
            gap_sep, gap_discard = fr.gap_sep.tolist(), fr.gap_discard.tolist()
        out: list[AttitudeSample] = []
        for i, code in enumerate(codes):
            c["separator_bytes"] += gap_sep[i]
            if gap_discard[i]:
                self._drop(gap_discard[i])
            c["sentences"] += 1
            start, stop = starts[i], stops[i]
            if code == OK:
                self._dispatch(buf[start + 1:stop - 3], stop - start, out)
            else:
                self._count_bad_frame(code, 1 if code == TOO_LONG else stop - start)
        c["separator_bytes"] += fr.tail_sep
        if fr.tail_discard:
            self._drop(fr.tail_discard)
        self._buf = buf[fr.consumed:]
        return out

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
            # frame_sentences leaves only an incomplete sentence ('$' ...) in the buffer
            self.counters["sentences"] += 1
            self._count_bad_frame(TRUNCATED, len(self._buf))
            self._buf = b""
        return self._emit()

    def _drop(self, n: int) -> None:
        self.counters["discarded_bytes"] += n
        self._lost = True

    # -- sentences ---------------------------------------------------------------------------
    def _dispatch(self, text: bytes, nbytes: int, out: list) -> None:
        """A framed, checksum-valid, printable sentence (between '$' and '*')."""
        c = self.counters
        outcome, key, values = self._parse_fields(text)
        if outcome == UNKNOWN:
            c["unknown"] += 1
            c["frame_bytes"] += nbytes
            return
        if outcome != GOOD:
            c["out_of_range" if outcome == RANGE else "field_errors"] += 1
            self._drop(nbytes)
            return
        c["frames"] += 1
        c["frame_bytes"] += nbytes
        if self._lost:
            c["resyncs"] += 1
            self._lost = False
        self._add(key, values, out)

    def _parse_fields(self, text: bytes) -> tuple[int, str | None, dict | None]:
        fields = text.decode("ascii").split(",")
        key = sentence_key(fields)
        entry = SENTENCES.get(key)
        if entry is None:
            return UNKNOWN, key, None
        handler, min_fields = entry
        try:
            if len(fields) < min_fields:
                raise FieldError("too few fields")
            return GOOD, key, handler(fields, self.product)
        except RangeError:
            return RANGE, key, None
        except (FieldError, ValueError):
            return FIELD, key, None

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
            res, key, values = self._parse_fields(buf[fr.start[i] + 1:fr.stop[i] - 3])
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
        if self._cycle is not None:
            leader_rule = self.cycle_leader is not None and key == self.cycle_leader
            repeat_rule = self.cycle_leader is None and key in self._seen
            if leader_rule or repeat_rule:
                out.extend(self._emit())
        if self._cycle is None:
            self._cycle = {"flags": [], "extra": {}, "invalid": False, "sentences": []}
        cyc = self._cycle
        self._seen.add(key)
        cyc["sentences"].append(key)
        for name, value in values.items():
            if name == "flags":
                cyc["flags"].extend(f for f in value if f not in cyc["flags"])
            elif name == "extra":
                cyc["extra"].update({k: v for k, v in value.items() if v is not None})
            elif name == "invalid":
                cyc["invalid"] |= value
            elif value is not None:
                cyc[name] = value

    def _emit(self) -> list[AttitudeSample]:
        cyc = self._cycle
        if cyc is None:
            return []
        self._cycle = None
        self._seen = set()
        flags = cyc.pop("flags")
        extra = cyc.pop("extra")
        extra["sentences"] = cyc.pop("sentences")
        valid = not cyc.pop("invalid")
        sample = AttitudeSample(valid=valid, flags=tuple(flags), extra=extra, **cyc)
        self.counters["samples"] += 1
        if not valid:
            self.counters["invalid"] += 1
        return [sample]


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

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

from .framing import new_counters, nmea_checksum
from .samples import AttitudeSample

_TERM = re.compile(rb"[\r\n$]")
_NON_PRINTABLE = re.compile(rb"[^\x20-\x7e]")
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
        out: list[AttitudeSample] = []
        pos, n = 0, len(buf)
        while pos < n:
            start = buf.find(b"$", pos)
            if start < 0:
                self._skip(buf, pos, n)
                pos = n
                break
            if start > pos:
                self._skip(buf, pos, start)
            limit = min(n, start + 1 + self.max_line)
            m = _TERM.search(buf, start + 1, limit)
            if m is None:
                if limit - start - 1 >= self.max_line:
                    c["sentences"] += 1
                    c["framing_errors"] += 1
                    c["too_long"] += 1
                    self._drop(1)
                    pos = start + 1
                    continue
                pos = start
                break
            end = m.start()
            c["sentences"] += 1
            if buf[end] == 0x24:   # '$': the sentence was cut short by the next one
                c["framing_errors"] += 1
                c["truncated"] += 1
                self._drop(end - start)
            else:
                self._sentence(buf[start + 1:end], end - start, out)
            pos = end
        self._buf = buf[pos:]
        return out

    def flush(self) -> list[AttitudeSample]:
        """End of stream: a partial sentence is a framing error; emit the pending cycle."""
        if self._buf:
            if self._buf.startswith(b"$"):
                self.counters["sentences"] += 1
                self.counters["framing_errors"] += 1
                self.counters["truncated"] += 1
                self._drop(len(self._buf))
            else:
                self._skip(self._buf, 0, len(self._buf))
            self._buf = b""
        return self._emit()

    def _skip(self, buf: bytes, start: int, end: int) -> None:
        """Bytes between sentences: CR/LF are separators, anything else garbage."""
        seg = buf[start:end]
        sep = seg.count(b"\r") + seg.count(b"\n")
        self.counters["separator_bytes"] += sep
        if len(seg) > sep:
            self._drop(len(seg) - sep)

    def _drop(self, n: int) -> None:
        self.counters["discarded_bytes"] += n
        self._lost = True

    # -- sentences ---------------------------------------------------------------------------
    def _sentence(self, body: bytes, nbytes: int, out: list) -> None:
        c = self.counters
        if len(body) < 4 or body[-3] != 0x2A:   # '*'
            c["framing_errors"] += 1
            self._drop(nbytes)
            return
        try:
            sent = int(body[-2:], 16)
        except ValueError:
            sent = -1
        if sent < 0 or not body[-2:].isalnum() or nmea_checksum(body[:-3]) != sent:
            c["checksum_errors"] += 1
            self._drop(nbytes)
            return
        if _NON_PRINTABLE.search(body):
            c["framing_errors"] += 1
            c["non_printable"] += 1
            self._drop(nbytes)
            return
        fields = body[:-3].decode("ascii").split(",")
        key = sentence_key(fields)
        entry = SENTENCES.get(key)
        if entry is None:
            c["unknown"] += 1
            c["frame_bytes"] += nbytes
            return
        handler, min_fields = entry
        try:
            if len(fields) < min_fields:
                raise FieldError("too few fields")
            values = handler(fields, self.product)
        except RangeError:
            c["out_of_range"] += 1
            self._drop(nbytes)
            return
        except (FieldError, ValueError):
            c["field_errors"] += 1
            self._drop(nbytes)
            return
        c["frames"] += 1
        c["frame_bytes"] += nbytes
        if self._lost:
            c["resyncs"] += 1
            self._lost = False
        self._add(key, values, out)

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

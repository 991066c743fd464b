"""iXblue StdBin V2-V5 (OCTANS / PHINS binary output): streaming parser and encoder.

References: ixblue/ixblue_stdbin_decoder@17044896 (MIT, (c) 2020 iXblue SAS):
src/stdbin_decoder.cpp, include/ixblue_stdbin_decoder/memory_blocs_parsers/** and
data_models/** for the header and block layouts, as summarised in
../shared/research/protocols.md sections 2.1-2.3. Signs: ../shared/spec/conventions.md
(iXblue roll + port up = ours, iXblue pitch + bow down = -ours, heading true).

Frames: 'IX' navigation frames (V2 header 21 B, V3 25 B, V4/V5 27 B) and 'AN' answer frames
(5 B header), big-endian, trailed by a u32 sum of every byte before it. Blocks are packed in
ascending bit order: navigation, extended navigation (V3+), external data.

Deliberate differences from that decoder (its bugs, protocols.md 2.3): extended-navigation bit 4
(VehicleAttitudeHeadingDeviation, 12 B) is parsed; the logbook block is 40 B; the INS algorithm
status block is 4 words. On a bad checksum we drop one byte and rescan (the decoder drops the
whole claimed telegram, which can swallow good frames after a false 'IX' in garbage). A frame
whose telegram size disagrees with the sum of its block sizes is rejected before waiting for it.
"""
from __future__ import annotations

import math
import re
import struct
from collections import deque

from .framing import ByteFramer, NEED_MORE, REJECT, SequenceTracker
from .octans_nmea import status_flags
from .samples import AttitudeSample

_F3 = ">3f"
# (bit, name, struct format, field names)
NAVIGATION_BLOCKS = (
    (0, "attitude_heading", _F3, ("heading_deg", "roll_deg", "pitch_deg")),
    (1, "attitude_heading_deviation", _F3, ("heading_std_deg", "roll_std_deg", "pitch_std_deg")),
    (2, "realtime_heave_surge_sway", ">4f",
     ("heave_no_lever_arm_m", "heave_m", "surge_m", "sway_m")),
    (3, "smart_heave", ">If", ("validity_time_100us", "heave_m")),
    (4, "heading_roll_pitch_rate", _F3, ("heading_rate_dps", "roll_rate_dps", "pitch_rate_dps")),
    (5, "rotation_rate_vessel_frame", _F3, ("xv1_dps", "xv2_dps", "xv3_dps")),
    (6, "acceleration_vessel_frame", _F3, ("xv1_mps2", "xv2_mps2", "xv3_mps2")),
    (7, "position", ">ddBf", ("latitude_deg", "longitude_deg", "altitude_ref", "altitude_m")),
    (8, "position_deviation", ">4f",
     ("north_std_m", "east_std_m", "north_east_corr", "altitude_std_m")),
    (9, "speed_geographic_frame", _F3, ("north_mps", "east_mps", "up_mps")),
    (10, "speed_geographic_frame_deviation", _F3, ("north_std_mps", "east_std_mps", "up_std_mps")),
    (11, "current_geographic_frame", ">2f", ("north_mps", "east_mps")),
    (12, "current_geographic_frame_deviation", ">2f", ("north_std_mps", "east_std_mps")),
    (13, "system_date", ">BBH", ("day", "month", "year")),
    (14, "sensor_status", ">2I", ("status1", "status2")),
    (15, "ins_algorithm_status", ">4I", ("status1", "status2", "status3", "status4")),
    (16, "ins_system_status", ">3I", ("status1", "status2", "status3")),
    (17, "ins_user_status", ">I", ("status",)),
    (18, "ahrs_algorithm_status", ">I", ("status",)),
    (19, "ahrs_system_status", ">3I", ("status1", "status2", "status3")),
    (20, "ahrs_user_status", ">I", ("status",)),
    (21, "heave_surge_sway_speed", _F3, ("heave_speed_mps", "surge_speed_mps", "sway_speed_mps")),
    (22, "speed_vessel_frame", _F3, ("xv1_mps", "xv2_mps", "xv3_mps")),
    (23, "acceleration_geographic_frame", _F3, ("north_mps2", "east_mps2", "up_mps2")),
    (24, "course_speed_over_ground", ">2f", ("course_deg", "speed_mps")),
    (25, "temperatures", _F3, ("mean_fog_c", "mean_acc_c", "board_c")),
    (26, "attitude_quaternion", ">4f", ("q0", "q1", "q2", "q3")),
    (27, "attitude_quaternion_deviation", _F3, ("xi1_std_deg", "xi2_std_deg", "xi3_std_deg")),
    (28, "raw_acceleration_vessel_frame", _F3, ("xv1_mps2", "xv2_mps2", "xv3_mps2")),
    (29, "acceleration_vessel_frame_deviation", _F3,
     ("xv1_std_mps2", "xv2_std_mps2", "xv3_std_mps2")),
    (30, "rotation_rate_vessel_frame_deviation", _F3,
     ("xv1_std_dps", "xv2_std_dps", "xv3_std_dps")),
)
EXTENDED_NAVIGATION_BLOCKS = (
    (0, "rotation_acceleration_vessel_frame", _F3, ("xv1_dps2", "xv2_dps2", "xv3_dps2")),
    (1, "rotation_acceleration_vessel_frame_deviation", _F3,
     ("xv1_std_dps2", "xv2_std_dps2", "xv3_std_dps2")),
    (2, "raw_rotation_rate_vessel_frame", _F3, ("xv1_dps", "xv2_dps", "xv3_dps")),
    (3, "vehicle_attitude_heading", _F3, ("heading_deg", "roll_deg", "pitch_deg")),
    (4, "vehicle_attitude_heading_deviation", _F3,
     ("heading_std_deg", "roll_std_deg", "pitch_std_deg")),
    (5, "vehicle_position", ">ddBf", ("latitude_deg", "longitude_deg", "altitude_ref",
                                      "altitude_m")),
    (6, "vehicle_position_deviation", ">4f",
     ("north_std_m", "east_std_m", "north_east_corr", "altitude_std_m")),
)
_GNSS = (">iBBddffffff", ("validity_time_100us", "gnss_id", "quality", "latitude_deg",
                          "longitude_deg", "altitude_m", "latitude_std_m", "longitude_std_m",
                          "altitude_std_m", "lat_lon_cov_m2", "geoidal_separation_m"))
_EMLOG = (">iBff", ("validity_time_100us", "emlog_id", "xv1_water_speed_mps",
                    "xv1_speed_std_mps"))
_USBL = (">iB8sddfffff", ("validity_time_100us", "usbl_id", "beacon_id", "latitude_deg",
                          "longitude_deg", "altitude_m", "north_std_m", "east_std_m",
                          "lat_lon_cov_m2", "altitude_std_m"))
_DVL_GS = (">iBffffffff", ("validity_time_100us", "dvl_id", "xv1_mps", "xv2_mps", "xv3_mps",
                           "speed_of_sound_mps", "altitude_m", "xv1_std_mps", "xv2_std_mps",
                           "xv3_std_mps"))
_DVL_WS = (">iBfffffff", ("validity_time_100us", "dvl_id", "xv1_mps", "xv2_mps", "xv3_mps",
                          "speed_of_sound_mps", "xv1_std_mps", "xv2_std_mps", "xv3_std_mps"))
_LBL = (">iB8sddfff", ("validity_time_100us", "rfu", "beacon_id", "latitude_deg",
                       "longitude_deg", "altitude_m", "range_m", "range_std_m"))
_EVENT = (">iBI", ("validity_time_100us", "event_id", "event_count"))
_VTG = (">iBfff", ("validity_time_100us", "vtg_id", "true_course_deg", "magnetic_course_deg",
                   "speed_over_ground_mps"))
EXTERNAL_DATA_BLOCKS = (
    (0, "utc", ">IB", ("validity_time_100us", "source")),
    (1, "gnss1", *_GNSS), (2, "gnss2", *_GNSS), (3, "gnss_manual", *_GNSS),
    (4, "emlog1", *_EMLOG), (5, "emlog2", *_EMLOG),
    (6, "usbl1", *_USBL), (7, "usbl2", *_USBL), (8, "usbl3", *_USBL),
    (9, "depth", ">iff", ("validity_time_100us", "depth_m", "depth_std_m")),
    (10, "dvl_ground_speed1", *_DVL_GS), (11, "dvl_water_speed1", *_DVL_WS),
    (12, "sound_velocity", ">if", ("validity_time_100us", "speed_of_sound_mps")),
    (13, "dmi", ">ii", ("validity_time_100us", "pulse_count")),
    (14, "lbl1", *_LBL), (15, "lbl2", *_LBL), (16, "lbl3", *_LBL), (17, "lbl4", *_LBL),
    (18, "event_marker_a", *_EVENT), (19, "event_marker_b", *_EVENT),
    (20, "event_marker_c", *_EVENT),
    (21, "dvl_ground_speed2", *_DVL_GS), (22, "dvl_water_speed2", *_DVL_WS),
    (24, "turret_angles", ">ifff", ("validity_time_100us", "heading_bearing_drift_deg",
                                    "roll_deg", "elevation_pitch_deg")),
    (25, "vtg1", *_VTG), (26, "vtg2", *_VTG),
    (27, "logbook", ">iI32s", ("validity_time_100us", "log_id", "custom_text")),
)


def _table(blocks):
    return {bit: (name, struct.Struct(fmt), fields) for bit, name, fmt, fields in blocks}


NAV_TABLE = _table(NAVIGATION_BLOCKS)
EXT_NAV_TABLE = _table(EXTENDED_NAVIGATION_BLOCKS)
EXTERNAL_TABLE = _table(EXTERNAL_DATA_BLOCKS)
BLOCK_SIZES = {name: s.size for table in (NAV_TABLE, EXT_NAV_TABLE, EXTERNAL_TABLE)
               for name, s, _ in table.values()}

HEADER_LEN = {2: 21, 3: 25, 4: 27, 5: 27}
ANSWER_HEADER_LEN = 5
ANSWER_VERSIONS = (3, 4, 5)
MAX_TELEGRAM = 4096
_SYNC = re.compile(rb"IX|AN")


def _mask_size(mask: int, table: dict) -> int | None:
    """Bytes of the blocks in ``mask``; None when a bit has no known block."""
    total = 0
    for bit in range(32):
        if mask >> bit & 1:
            entry = table.get(bit)
            if entry is None:
                return None
            total += entry[1].size
    return total


def checksum(data: bytes) -> int:
    """StdBin checksum: u32 sum of the bytes."""
    return sum(data) & 0xFFFFFFFF


def parse_header(buf, pos: int = 0) -> dict | None:
    """Header fields of a navigation frame at ``pos`` (needs the header bytes), or None."""
    version = buf[pos + 2]
    if version not in HEADER_LEN or len(buf) - pos < HEADER_LEN[version]:
        return None
    p = pos + 3
    nav, = struct.unpack_from(">I", buf, p)
    ext_nav = 0
    if version >= 3:
        ext_nav, = struct.unpack_from(">I", buf, p + 4)
        p += 4
    external, = struct.unpack_from(">I", buf, p + 4)
    p += 8
    nav_size = None
    if version >= 4:
        nav_size, = struct.unpack_from(">H", buf, p)
        p += 2
    size, validity, counter = struct.unpack_from(">HII", buf, p)
    return {"version": version, "navigation_mask": nav, "extended_navigation_mask": ext_nav,
            "external_data_mask": external, "navigation_size": nav_size,
            "telegram_size": size, "validity_time_100us": validity, "counter": counter,
            "header_size": HEADER_LEN[version]}


def decode_blocks(buf, pos: int, header: dict) -> tuple[dict, bool]:
    """All blocks of a checked frame -> ({name: {field: value}}, complete)."""
    blocks: dict[str, dict] = {}
    p = pos + header["header_size"]
    for mask, table in ((header["navigation_mask"], NAV_TABLE),
                        (header["extended_navigation_mask"], EXT_NAV_TABLE),
                        (header["external_data_mask"], EXTERNAL_TABLE)):
        for bit in range(32):
            if not mask >> bit & 1:
                continue
            entry = table.get(bit)
            if entry is None:
                return blocks, False   # unknown block: later blocks cannot be located
            name, st, fields = entry
            values = st.unpack_from(buf, p)
            p += st.size
            blocks[name] = {f: (v.rstrip(b"\0").decode("latin-1") if isinstance(v, bytes) else v)
                            for f, v in zip(fields, values)}
    return blocks, True


def _finite(x):
    return x if x is not None and math.isfinite(x) else None


class OctansStdbinParser(ByteFramer):
    """Streaming parser of StdBin navigation and answer frames."""

    sync_keep = 1

    def __init__(self, product: str = "phins"):
        super().__init__("answers", "unknown_blocks", "bad_version", "bad_size")
        self.product = product
        self.answers: deque[bytes] = deque(maxlen=16)
        self._seq = SequenceTracker(1 << 32, self.counters)

    def _find_sync(self, buf: bytearray, start: int) -> int:
        m = _SYNC.search(buf, start)
        return m.start() if m else -1

    def _try_frame(self, buf: bytearray, pos: int, out: list):
        avail = len(buf) - pos
        if avail < 5:
            return NEED_MORE
        if buf[pos] == 0x41:   # 'A'
            return self._try_answer(buf, pos, avail)
        version = buf[pos + 2]
        if version not in HEADER_LEN:
            return self._reject("bad_version")
        if avail < HEADER_LEN[version]:
            return NEED_MORE
        header = parse_header(buf, pos)
        size = header["telegram_size"]
        expected = self._expected_size(header)
        if size > MAX_TELEGRAM or size < header["header_size"] + 4 or (
                expected is not None and expected != size):
            return self._reject("bad_size")
        if avail < size:
            return NEED_MORE
        if not self._checksum_ok(buf, pos, size):
            return REJECT
        blocks, complete = decode_blocks(buf, pos, header)
        if not complete:
            self.counters["unknown_blocks"] += 1
        out.append(self._sample(header, blocks))
        return size

    def _checksum_ok(self, buf, pos, size) -> bool:
        """The u32 byte sum before the last four bytes equals them; a mismatch is counted."""
        if checksum(buf[pos:pos + size - 4]) == int.from_bytes(buf[pos + size - 4:pos + size], "big"):
            return True
        self.counters["checksum_errors"] += 1
        return False

    def _try_answer(self, buf, pos, avail):
        if buf[pos + 2] not in ANSWER_VERSIONS:
            return self._reject("bad_version")
        size = int.from_bytes(buf[pos + 3:pos + 5], "big")
        if size < ANSWER_HEADER_LEN + 4 or size > MAX_TELEGRAM:
            return self._reject("bad_size")
        if avail < size:
            return NEED_MORE
        if not self._checksum_ok(buf, pos, size):
            return REJECT
        self.counters["answers"] += 1
        self.answers.append(bytes(buf[pos + ANSWER_HEADER_LEN:pos + size - 4]))
        return size

    def _reject(self, reason: str) -> int:
        self.counters["framing_errors"] += 1
        self.counters[reason] += 1
        return REJECT

    @staticmethod
    def _expected_size(header: dict) -> int | None:
        sizes = (_mask_size(header["navigation_mask"], NAV_TABLE),
                 _mask_size(header["extended_navigation_mask"], EXT_NAV_TABLE),
                 _mask_size(header["external_data_mask"], EXTERNAL_TABLE))
        if None in sizes:
            return None
        return header["header_size"] + sum(sizes) + 4

    def _sample(self, header: dict, blocks: dict) -> AttitudeSample:
        self._seq.update(header["counter"])
        sample = AttitudeSample(t_sensor=header["validity_time_100us"] * 1e-4,
                                extra={"header": header, **blocks})
        flags: list[str] = []
        att = blocks.get("attitude_heading")
        if att:
            heading = _finite(att["heading_deg"])
            roll = _finite(att["roll_deg"])
            pitch = _finite(att["pitch_deg"])
            if heading is not None and not 0.0 <= heading <= 360.0:
                heading = None
                flags.append("heading_out_of_range")
            if roll is not None and not -180.0 <= roll <= 180.0:
                roll = None
                flags.append("roll_out_of_range")
            if pitch is not None and not -90.0 <= pitch <= 90.0:
                pitch = None
                flags.append("pitch_out_of_range")
            if flags or None in (heading, roll, pitch):
                self.counters["out_of_range"] += 1
            sample.heading_true_deg = 0.0 if heading == 360.0 else heading
            sample.roll_deg = roll                                   # iXblue roll = ours
            sample.pitch_deg = None if pitch is None else -pitch     # iXblue pitch + bow down
        dev = blocks.get("attitude_heading_deviation")
        if dev:
            sample.heading_std_deg = _finite(dev["heading_std_deg"])
            sample.roll_std_deg = _finite(dev["roll_std_deg"])
            sample.pitch_std_deg = _finite(dev["pitch_std_deg"])
        hss = blocks.get("realtime_heave_surge_sway")
        if hss:
            sample.heave_m, sample.surge_m, sample.sway_m = (
                _finite(hss["heave_m"]), _finite(hss["surge_m"]), _finite(hss["sway_m"]))
        spd = blocks.get("heave_surge_sway_speed")
        if spd:
            sample.heave_speed_mps = _finite(spd["heave_speed_mps"])
            sample.surge_speed_mps = _finite(spd["surge_speed_mps"])
            sample.sway_speed_mps = _finite(spd["sway_speed_mps"])
        invalid = bool(flags)
        user = blocks.get("ins_user_status")
        if user:
            names, hrp_invalid = status_flags(user["status"], "phins")
            flags += names
            invalid |= hrp_invalid
        sample.flags = tuple(flags)
        sample.valid = not invalid and att is not None
        self.counters["samples"] += 1
        if not sample.valid:
            self.counters["invalid"] += 1
        return sample


# -- encoder --------------------------------------------------------------------------------

def encode_frame(blocks: dict[str, tuple], version: int = 3, validity_time_100us: int = 0,
                 counter: int = 0) -> bytes:
    """A navigation frame from {block name: field values tuple} (any known block)."""
    if version not in HEADER_LEN:
        raise ValueError(f"StdBin version must be 2..5, not {version}")
    masks = [0, 0, 0]
    payload = b""
    for i, table in enumerate((NAV_TABLE, EXT_NAV_TABLE, EXTERNAL_TABLE)):
        for bit in sorted(table):
            name, st, _ = table[bit]
            if name in blocks:
                if i == 1 and version < 3:
                    raise ValueError(f"{name} needs StdBin V3 or later")
                masks[i] |= 1 << bit
                payload += st.pack(*blocks[name])
    unknown = set(blocks) - set(BLOCK_SIZES)
    if unknown:
        raise ValueError(f"unknown blocks: {sorted(unknown)}")
    size = HEADER_LEN[version] + len(payload) + 4
    head = b"IX" + bytes([version]) + masks[0].to_bytes(4, "big")
    if version >= 3:
        head += masks[1].to_bytes(4, "big")
    head += masks[2].to_bytes(4, "big")
    if version >= 4:
        head += len(payload).to_bytes(2, "big")
    head += struct.pack(">HII", size, validity_time_100us & 0xFFFFFFFF, counter & 0xFFFFFFFF)
    body = head + payload
    return body + checksum(body).to_bytes(4, "big")


def encode_sample(sample: AttitudeSample, version: int = 3, counter: int = 0,
                  user_status: int = 0x20000000) -> bytes:
    """An attitude sample (our signs) -> a navigation frame (iXblue signs)."""
    blocks = {"attitude_heading": (sample.heading_true_deg or 0.0, sample.roll_deg or 0.0,
                                   -(sample.pitch_deg or 0.0))}
    if sample.heading_std_deg is not None:
        blocks["attitude_heading_deviation"] = (
            sample.heading_std_deg, sample.roll_std_deg or 0.0, sample.pitch_std_deg or 0.0)
    blocks["realtime_heave_surge_sway"] = (sample.heave_m or 0.0, sample.heave_m or 0.0,
                                           sample.surge_m or 0.0, sample.sway_m or 0.0)
    blocks["ins_user_status"] = (user_status,)
    blocks["heave_surge_sway_speed"] = (sample.heave_speed_mps or 0.0,
                                        sample.surge_speed_mps or 0.0,
                                        sample.sway_speed_mps or 0.0)
    validity = int(round((sample.t_sensor or 0.0) * 1e4))
    return encode_frame(blocks, version, validity, counter)


def encode_answer(payload: bytes, version: int = 3) -> bytes:
    """An 'AN' answer frame around ``payload``."""
    body = b"AN" + bytes([version]) + (ANSWER_HEADER_LEN + len(payload) + 4).to_bytes(2, "big")
    body += payload
    return body + checksum(body).to_bytes(4, "big")

"""Shared framing pieces: CRC-32/MPEG-2, NMEA checksum, sequence tracking."""
import binascii

import numpy as np

from drivers.framing import (SequenceTracker, crc32_mpeg2, crc32_mpeg2_rows, new_counters,
                             nmea_checksum)


def test_crc32_mpeg2_check_value():
    assert crc32_mpeg2(b"123456789") == 0x0376E6E7
    # Python's CRC-32 is the reflected variant: it must not be what we compute.
    assert binascii.crc32(b"123456789") != 0x0376E6E7


def test_crc32_mpeg2_stim300_datasheet_frame():
    # AF + 58 zero bytes + 1 dummy byte (protocols.md 3.1).
    assert crc32_mpeg2(b"\xaf" + bytes(59)) == 0xFDFEE62C


def test_crc32_running_and_vectorised_agree():
    rng = np.random.default_rng(1)
    rows = rng.integers(0, 256, (50, 37), dtype=np.uint8)
    vec = crc32_mpeg2_rows(rows)
    for row, crc in zip(rows, vec):
        data = row.tobytes()
        assert crc32_mpeg2(data) == int(crc)
        assert crc32_mpeg2(data[10:], crc32_mpeg2(data[:10])) == int(crc)


def test_nmea_checksum_matches_plain_xor():
    rng = np.random.default_rng(2)
    for n in (0, 1, 2, 3, 7, 8, 64, 129):
        body = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        x = 0
        for b in body:
            x ^= b
        assert nmea_checksum(body) == x
    assert nmea_checksum(b"HEHDT,5.021,T") == 0x29


def test_sequence_tracker_wrap_and_gaps():
    c = new_counters()
    seq = SequenceTracker(256, c)
    values = [254, 255, 0, 1, 5, 6]
    unwrapped = [seq.update(v) for v in values]
    assert unwrapped == [254, 255, 256, 257, 261, 262]
    assert c["sequence_gaps"] == 1 and c["missing_frames"] == 3

"""Shared framing pieces: CRC-32/MPEG-2, NMEA XOR checksum, driver counters, the byte framer.

References:
- CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, no reflection, no final XOR), used by the
  STIM300 (Safran TS1524 rev.31, section 5.5.7) and the KVH 1750 (TRECVT/ros_kvh1750 types.cpp);
  check value crc("123456789") = 0x0376E6E7.
- NMEA 0183 checksum: XOR of every byte strictly between '$' and '*'.
- The framer follows gpsd's packet layer and iXblue's StdBin decoder: scan for a sync pattern,
  validate one candidate, on failure drop one byte and scan again, count every kind of bad input.
"""
from __future__ import annotations

import numpy as np

CRC32_MPEG2_POLY = 0x04C11DB7


def _make_crc_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ poly) if crc & 0x80000000 else (crc << 1)
        table.append(crc & 0xFFFFFFFF)
    return tuple(table)


CRC32_MPEG2_TABLE = _make_crc_table(CRC32_MPEG2_POLY)
CRC32_MPEG2_TABLE_NP = np.array(CRC32_MPEG2_TABLE, dtype=np.uint32)


def crc32_mpeg2(data: bytes | bytearray | memoryview, crc: int = 0xFFFFFFFF) -> int:
    """CRC-32/MPEG-2 of ``data``, table driven; pass ``crc`` to continue a running CRC."""
    table = CRC32_MPEG2_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFFFFFF) ^ table[(crc >> 24) ^ byte]
    return crc


def crc32_mpeg2_rows(rows: np.ndarray) -> np.ndarray:
    """CRC-32/MPEG-2 of every row of a (N, L) uint8 array, vectorised over rows.

    The CRC is affine in the message bits: for a fixed length L it is the CRC of L zero bytes
    XOR, for each position j, a table entry T_j[byte]. One gather and one XOR reduction then
    check every row at once (instead of L table steps)."""
    rows = np.asarray(rows, dtype=np.uint8)
    if rows.shape[0] == 0:
        return np.zeros(0, np.uint32)
    zero_crc, tables = _position_tables(rows.shape[1])
    terms = tables[np.arange(rows.shape[1]), rows]            # (N, L)
    return np.bitwise_xor.reduce(terms, axis=1) ^ np.uint32(zero_crc)


_POSITION_TABLES: dict[int, tuple[int, np.ndarray]] = {}


def _position_tables(length: int) -> tuple[int, np.ndarray]:
    """(CRC of `length` zero bytes, T (length, 256)): T[j, b] is the CRC, from a zero
    register, of the message with b at position j and zeros elsewhere."""
    if length not in _POSITION_TABLES:
        table = CRC32_MPEG2_TABLE_NP
        tables = np.empty((length, 256), np.uint32)
        crc = table.copy()                                    # byte b last: table[b]
        for j in range(length - 1, -1, -1):
            tables[j] = crc
            crc = (crc << np.uint32(8)) ^ table[crc >> np.uint32(24)]   # one more zero byte after
        _POSITION_TABLES[length] = (crc32_mpeg2(bytes(length)), tables)
    return _POSITION_TABLES[length]


def nmea_checksum(body: bytes | bytearray) -> int:
    """XOR of all bytes of ``body`` (the text between '$' and '*')."""
    # Fold the bytes as one big integer: log2(n) C-level operations instead of n Python ones.
    x = int.from_bytes(body, "little")
    nbytes = len(body)
    while nbytes > 1:
        half = (nbytes + 1) // 2
        shift = 8 * half
        x = (x >> shift) ^ (x & ((1 << shift) - 1))
        nbytes = half
    return x


COMMON_COUNTERS = (
    "bytes",            # every byte fed
    "frames",           # frames that passed every check
    "samples",          # samples emitted
    "checksum_errors",  # CRC / checksum mismatch
    "framing_errors",   # bad structure: length, version, layout, truncated, non-printable
    "resyncs",          # times a good frame was found again after bytes had been discarded
    "sequence_gaps",    # counter jumps (events)
    "missing_frames",   # frames the counter says were lost
    "out_of_range",     # values outside the physical range of the device
    "invalid",          # samples emitted with valid=False
    "frame_bytes",      # bytes inside good frames
    "discarded_bytes",  # bytes thrown away (garbage, bad candidates)
    "separator_bytes",  # line terminators between text frames
)


def new_counters(*extra: str) -> dict[str, int]:
    """A counters dict with the common keys and the driver-specific ``extra`` keys, all 0."""
    return {name: 0 for name in (*COMMON_COUNTERS, *extra)}


def counters_balance(counters: dict[str, int], buffered: int) -> bool:
    """True when every byte fed is accounted for: in a frame, discarded, separator or buffered."""
    accounted = (counters["frame_bytes"] + counters["discarded_bytes"]
                 + counters["separator_bytes"] + buffered)
    return counters["bytes"] == accounted


class SequenceTracker:
    """Unwraps a modulo-``modulus`` device counter and counts gaps into a counters dict."""

    def __init__(self, modulus: int, counters: dict[str, int]):
        self.modulus = modulus
        self.counters = counters
        self.last: int | None = None
        self.unwrapped = 0

    def update(self, value: int) -> int:
        """Record one counter value; returns the unwrapped counter."""
        if self.last is None:
            self.unwrapped = value
        else:
            step = (value - self.last) % self.modulus
            if step == 0:
                # A repeat cannot be told from a full wrap; a full wrap of lost frames is the
                # only reading that keeps the timeline monotonic.
                step = self.modulus
            if step != 1:
                self.counters["sequence_gaps"] += 1
                self.counters["missing_frames"] += step - 1
            self.unwrapped += step
        self.last = value
        return self.unwrapped


NEED_MORE = 0   # candidate at the current position needs more bytes
REJECT = -1     # candidate at the current position is bad: drop one byte and rescan


class ByteFramer:
    """Base class of the binary parsers: buffering, sync scan, resync and byte accounting.

    Subclasses implement ``_find_sync(buf, start) -> int`` (index of the next possible frame
    start, or -1) and ``_try_frame(buf, pos, out) -> int`` (frame length consumed, or a
    tuple (bytes consumed, frames) for a run of frames, NEED_MORE, or REJECT after counting the
    reason). ``sync_keep`` is how many trailing bytes may be the start of a sync pattern and must
    be kept when no sync is found. ``_finish(out)`` turns what was collected into samples.
    """

    sync_keep = 0
    max_buffer = 1 << 16

    def __init__(self, *extra_counters: str):
        self.counters = new_counters(*extra_counters)
        self._buf = bytearray()
        self._lost = False

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes) -> list:
        """Parse ``data`` (any chunk of the stream); returns the samples it completed."""
        self.counters["bytes"] += len(data)
        buf = self._buf
        buf += data
        out: list = []
        pos = self._scan(buf, 0, out)
        del buf[:pos]
        return out

    def flush(self) -> list:
        """End of stream: a candidate that cannot complete is a framing error; the bytes after
        it are scanned again (they may hold whole frames that a false sync was waiting over)."""
        out: list = []
        self._scan(self._buf, 0, out, final=True)
        self._buf.clear()
        return self._finish(out)

    def _finish(self, out: list) -> list:
        """Hook: turn what ``_try_frame`` collected into samples (default: already samples)."""
        return out

    def _discard(self, n: int) -> None:
        self.counters["discarded_bytes"] += n
        self._lost = True

    def _accept(self, n: int, frames: int = 1) -> None:
        self.counters["frames"] += frames
        self.counters["frame_bytes"] += n
        if self._lost:
            self.counters["resyncs"] += 1
            self._lost = False

    def _scan(self, buf: bytearray, pos: int, out: list, final: bool = False) -> int:
        n = len(buf)
        while pos < n:
            start = self._find_sync(buf, pos)
            if start < 0:
                keep_from = n if final else max(pos, n - self.sync_keep)
                if keep_from > pos:
                    self._discard(keep_from - pos)
                return keep_from
            if start > pos:
                self._discard(start - pos)
                pos = start
            result = self._try_frame(buf, pos, out)
            if result == NEED_MORE:
                if final or n - pos > self.max_buffer:
                    self.counters["framing_errors"] += 1
                    self._discard(1)
                    pos += 1
                    continue
                return pos
            if result == REJECT:
                self._discard(1)
                pos += 1
                continue
            # A subclass may accept a run of frames at once: (bytes consumed, frame count).
            consumed, frames = result if isinstance(result, tuple) else (result, 1)
            self._accept(consumed, frames)
            pos += consumed
        return pos

"""Capture.record_arrays(): exactly the records of records(), in the same order, as arrays."""

import itertools
import random
import struct
import zlib

import numpy as np
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, MessageIndex
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType, IndexType, Writer

from gateway.capture import (
    CanFrame,
    CaptureWriter,
    RawArrays,
    pack_can,
    read_capture,
    rotated_paths,
)
from gateway.simulate import simulate

T0 = 1_765_640_000_000_000_000


def payload_bytes(record):
    return record.payload if record.kind == "serial" else pack_can(record.payload)


def assert_same(capture):
    """record_arrays() against records(), field by field; returns both."""
    records = list(capture.records())
    arrays = capture.record_arrays()
    assert isinstance(arrays, RawArrays)
    assert arrays.truncated == capture.truncated
    assert len(arrays) == len(records)
    assert arrays.log_time_ns.dtype == np.int64 and arrays.log_time_ns.shape == (len(records),)
    assert arrays.device.dtype == np.int16 and arrays.end.dtype == np.int64
    assert isinstance(arrays.data, bytes)
    got = [(t, arrays.devices[d], arrays.drivers[d], arrays.kinds[d])
           for t, d in zip(arrays.log_time_ns.tolist(), arrays.device.tolist())]
    assert got == [(r.log_time_ns, r.device, r.driver, r.kind) for r in records]
    payloads = [payload_bytes(r) for r in records]
    assert arrays.end.tolist() == list(itertools.accumulate(len(p) for p in payloads))
    assert arrays.data == b"".join(payloads)
    if records:
        assert arrays.payload(len(records) // 2) == payloads[len(records) // 2]
        assert arrays.payload(-1) == payloads[-1]
    return records, arrays


def devices_of(capture):
    return [(name, c.driver, c.kind) for name, c in capture.devices.items()]


def strip_summary(data: bytes) -> bytes:
    """Every chunk kept, summary and footer gone: read by the streaming path."""
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
    return data[:summary_start]


def chunk_ends(path):
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    return sorted(c.chunk_start_offset + c.chunk_length for c in chunks)


def write_mixed(path, items, chunk_bytes, **kw):
    with CaptureWriter(path, "", chunk_bytes=chunk_bytes, **kw) as writer:
        for kind, args in items:
            (writer.add_serial if kind == "serial" else writer.add_can)(**args)
    return writer


# --- simulated captures ---------------------------------------------------------------------

@pytest.mark.parametrize("faults", [{}, {"drop_prob": 0.02, "garbage_prob": 0.02}])
def test_simulated_capture(tmp_path, faults):
    path = tmp_path / "sim.mcap"
    summary = simulate(str(path), duration_s=20.0, seed=3, **faults)
    capture = read_capture(path)
    records, arrays = assert_same(capture)
    assert not arrays.truncated
    assert len(records) == summary["imu_datagrams"] + summary["reference_cycles"]
    assert list(zip(arrays.devices, arrays.drivers, arrays.kinds)) == devices_of(capture)
    times = arrays.log_time_ns
    # The NMEA reads are written ahead of later IMU reads: the order comes from the sort.
    assert (np.diff(times) >= 0).all()
    with open(path, "rb") as f:
        file_order = [m.log_time for _, c, m in make_reader(f).iter_messages(
            log_time_order=False) if c.topic.startswith("raw/")]
    assert file_order != sorted(file_order)
    # Without the summary: the streaming path, the same records.
    cut = tmp_path / "sim_cut.mcap"
    cut.write_bytes(strip_summary(path.read_bytes()))
    cut_records, cut_arrays = assert_same(read_capture(cut))
    assert cut_arrays.truncated and cut_records == records


# --- several devices, serial and CAN, ties and out-of-order times ----------------------------

def test_several_devices_interleaved_small_chunks(tmp_path, config_toml, mixed_records):
    path = tmp_path / "mixed.mcap"
    items = list(mixed_records)
    # Equal log times within and across devices, and a block logged earlier than what precedes
    # it (so later chunks hold earlier times).
    for i in range(90):
        t = T0 + 50_000_000 + (i // 9) * 1_000
        device = ("imu", "octans", "spare")[i % 3]
        items.append(("serial", dict(device=device, driver="d-" + device,
                                     data=bytes([i]) * (i % 7 + 1), log_time_ns=t)))
        if i % 4 == 0:
            items.append(("can", dict(device="canimu", driver="imu-can", arbitration_id=i,
                                      data=bytes([i]) * 3, log_time_ns=t)))
    for i in range(60):
        items.append(("serial", dict(device="octans", driver="octans-nmea", data=b"$late%d" % i,
                                     log_time_ns=T0 + 1_000 * i)))
    with CaptureWriter(path, config_toml, chunk_bytes=900) as writer:
        for kind, args in items:
            (writer.add_serial if kind == "serial" else writer.add_can)(**args)
    assert len(chunk_ends(path)) > 30
    capture = read_capture(path)
    records, arrays = assert_same(capture)
    assert {r.kind for r in records} == {"serial", "can"}
    assert len(records) == len(items)
    times = arrays.log_time_ns.tolist()
    assert len(set(times)) < len(times)  # there are ties
    assert [a["log_time_ns"] for _, a in items] != sorted(a["log_time_ns"] for _, a in items)
    # Devices: those of the configuration (driver of the first registration), in channel order.
    assert list(zip(arrays.devices, arrays.drivers, arrays.kinds)) == devices_of(capture)
    assert arrays.devices[:4] == ["imu", "octans", "canimu", "spare"]
    # Every CAN flag combination round-trips through the stored bytes.
    frames = [r.payload for r in records if r.kind == "can"]
    assert {(f.extended, f.remote, f.error, f.fd, f.brs) for f in frames} >= {
        (True, True, False, False, False), (True, False, True, True, True)}


def test_equal_times_keep_file_order_in_both_readers(tmp_path):
    """The tie order: records() sorts by log time and keeps file order among equal times, on a
    complete file (mcap's heap: log time, chunk offset, position in chunk) and on a truncated
    one (a stable sort of the streamed records); record_arrays() gives the same order."""
    path = tmp_path / "ties.mcap"
    written = []
    with CaptureWriter(path, "", chunk_bytes=700) as writer:
        for block in range(40):
            t = T0 + (block * 5 % 7) * 1_000  # the same 7 times again and again, out of order
            for i in range(12):
                device = ("imu", "octans", "bus")[i % 3]
                data = bytes([block, i]) * (1 + i % 4)
                if device == "bus":
                    writer.add_can(device, "imu-can", 0x100 + i, data[:8], t)
                    data = pack_can(CanFrame(0x100 + i, data[:8]))
                else:
                    writer.add_serial(device, "drv", data, t)
                written.append((t, device, data))
    assert len(chunk_ends(path)) > 15
    expected = sorted(written, key=lambda w: w[0])  # stable: write order among equal times
    assert expected != written
    cut = tmp_path / "ties_cut.mcap"
    cut.write_bytes(strip_summary(path.read_bytes()))
    for capture in (read_capture(path), read_capture(cut)):
        records, _ = assert_same(capture)
        assert [(r.log_time_ns, r.device, payload_bytes(r)) for r in records] == expected


def test_files_from_other_writers(tmp_path):
    """What CaptureWriter never writes: lz4 and uncompressed chunks, no message indexes (the
    offsets come from a walk of the chunk), no chunks at all (messages at top level), channels
    defined inside chunks after messages of other channels, a json channel in between."""
    rng = random.Random(9)

    def write(path, **kw):
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=2_000, **kw)
            w.start()
            imu = w.register_channel("raw/imu", "polar.raw.serial", 0, {"driver": "stim300"})
            js = w.register_channel("out/x", "json", 0, {})
            for i in range(400):
                t = T0 + rng.randrange(0, 50) * 1_000
                w.add_message(imu, t, rng.randbytes(rng.randrange(0, 60)), t, i)
                if i == 150:
                    bus = w.register_channel("raw/bus", "polar.raw.can", 0, {})
                if i > 150 and i % 5 == 0:
                    w.add_message(bus, t, pack_can(CanFrame(i, bytes([i % 256]) * (i % 9))), t, i)
                if i % 17 == 0:
                    w.add_message(js, t, b'{"a":1}', t, i)
            w.finish()

    variants = {
        "lz4": dict(compression=CompressionType.LZ4),
        "none": dict(compression=CompressionType.NONE),
        "no_message_index": dict(index_types=IndexType.CHUNK),
        "no_chunk_index": dict(index_types=IndexType.MESSAGE),
        "unchunked": dict(use_chunking=False),
    }
    for name, kw in variants.items():
        path = tmp_path / f"{name}.mcap"
        write(path, **kw)
        capture = read_capture(path)
        records, arrays = assert_same(capture)
        assert len(records) == 400 + len(range(155, 400, 5)), name
        assert ("bus", "", "can") in zip(arrays.devices, arrays.drivers, arrays.kinds)
        cut = tmp_path / f"{name}_cut.mcap"
        data = path.read_bytes()
        cut.write_bytes(data[:len(data) * 2 // 3])
        cut_records, cut_arrays = assert_same(read_capture(cut))
        assert cut_arrays.truncated and 0 < len(cut_records) < len(records), name


def test_wrong_message_index_still_gives_the_records(tmp_path, mixed_records):
    # records() never reads the message indexes; record_arrays() only takes them as candidates.
    path = tmp_path / "run.mcap"
    write_mixed(path, mixed_records, chunk_bytes=3_000)
    reference = list(read_capture(path).records())
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    for n, ci in enumerate(chunks[:6]):
        offset = min(ci.message_index_offsets.values())
        entries = offset + 1 + 8 + 2 + 4
        entry = entries + 16 * (n % 3) + 8  # an entry's offset field
        value = int.from_bytes(data[entry:entry + 8], "little")
        value = [value + 1, value + 31, 10**12][n % 3]  # inside a message, or out of the chunk
        data[entry:entry + 8] = value.to_bytes(8, "little")
    bad = tmp_path / "bad_index.mcap"
    bad.write_bytes(bytes(data))
    records, _ = assert_same(read_capture(bad))
    assert records == reference


def test_bad_can_message_raises_like_records(tmp_path):
    path = tmp_path / "badcan.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        bus = w.register_channel("raw/bus", "polar.raw.can", 0, {"driver": "imu-can"})
        w.add_message(bus, T0, pack_can(CanFrame(1, b"\x01\x02")), T0)
        w.add_message(bus, T0 + 1, b"\x01\x00\x00\x00\x00\x05\x01", T0 + 1)  # length 5, 1 byte
        w.finish()
    capture = read_capture(path)
    with pytest.raises(ValueError, match="length byte 5 but 1 data bytes"):
        list(capture.records())
    with pytest.raises(ValueError, match="length byte 5 but 1 data bytes"):
        capture.record_arrays()


# --- hand-made files: what no writer of ours produces ---------------------------------------

def encode(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def message(channel_id, log_time, data, length=None):
    body = struct.pack("<HIQQ", channel_id, 0, log_time, log_time) + data
    return struct.pack("<BQ", Opcode.MESSAGE, len(body) if length is None else length) + body


def handmade(path, chunks, channels, compression="zstd", stated_size=None, stated_starts=None):
    """A complete MCAP: `channels` at top level, then the chunks. Each chunk: a list of parts,
    ("msg", channel_id, log_time, data) (indexed in its message index) or raw bytes (not).
    `stated_size`: the uncompressed size the chunk (and index) records claim, if not the true
    one; `stated_starts`: the start time of each chunk index, if not the true one."""
    out = bytearray(b"\x89MCAP0\r\n" + encode(Header("", "handmade")))
    for channel in channels:
        out += encode(channel)
    indexes = []
    for parts in chunks:
        records, entries, times = bytearray(), {}, []
        for part in parts:
            if isinstance(part, tuple):
                _, cid, t, data = part
                entries.setdefault(cid, []).append((t, len(records)))
                times.append(t)
                part = message(cid, t, data)
            records += part
        records = bytes(records)
        start = len(out)
        size = len(records) if stated_size is None else stated_size
        out += encode(Chunk(compression=compression,
                            data=zstandard.compress(records) if compression else records,
                            message_start_time=min(times, default=0),
                            message_end_time=max(times, default=0),
                            uncompressed_crc=zlib.crc32(records), uncompressed_size=size))
        length, offsets = len(out) - start, {}
        for cid, entry in entries.items():
            offsets[cid] = len(out)
            out += encode(MessageIndex(cid, entry))
        indexes.append(ChunkIndex(
            message_start_time=min(times, default=0) if stated_starts is None
            else stated_starts[len(indexes)], message_end_time=max(times, default=0),
            chunk_start_offset=start, chunk_length=length, message_index_offsets=offsets,
            message_index_length=len(out) - start - length, compression=compression,
            compressed_size=0, uncompressed_size=size))
    out += encode(DataEnd(0))
    summary_start = len(out)
    for channel in channels:
        out += encode(channel)
    for index in indexes:
        out += encode(index)
    out += encode(Footer(summary_start, 0, 0)) + b"\x89MCAP0\r\n"
    path.write_bytes(bytes(out))
    return bytes(out)


IMU = Channel(id=1, topic="raw/imu", message_encoding="polar.raw.serial", schema_id=0,
              metadata={"driver": "stim300"})
BUS = Channel(id=2, topic="raw/bus", message_encoding="polar.raw.can", schema_id=0,
              metadata={"driver": "imu-can"})


def test_chunks_that_only_mcap_itself_reads_right(tmp_path):
    """Chunks whose message index and record lengths disagree with what breakup_chunk reads:
    a message hidden in a channel record's padding (breakup_chunk reads a channel record's
    fields, not its length), an unknown record between messages, a chunk without messages, a
    last message record longer than its chunk. record_arrays() must fall back to mcap's own
    reading for those chunks and still give exactly what records() gives."""
    hidden = message(1, T0 + 5, b"hidden")
    imu_record = encode(IMU)
    padded = bytearray(imu_record + hidden)
    padded[1:9] = struct.pack("<Q", len(imu_record) - 9 + len(hidden))
    rng = random.Random(3)
    chunks = [
        [bytes(padded)] + [("msg", 1, T0 + 10 * i, rng.randbytes(i % 50)) for i in range(30)],
        [("msg", 1, T0 + 7, b"a"), struct.pack("<BQ", 0x80, 3) + b"xyz", ("msg", 1, T0 + 7, b"b")],
        [encode(BUS)],
        [("msg", 2, T0 + 3, pack_can(CanFrame(5, b"\x01\x02"))), ("msg", 1, T0 + 8, b"c"),
         message(1, T0 + 9, b"cut", length=22 + 40)],
    ]
    path = tmp_path / "handmade.mcap"
    data = handmade(path, chunks, [IMU, BUS])
    capture = read_capture(path)
    assert not capture.truncated
    records, _ = assert_same(capture)
    assert b"hidden" in [r.payload for r in records]
    assert [r.payload for r in records if r.log_time_ns == T0 + 9] == [b"cut"]  # 3 bytes left
    assert [r.payload for r in records if r.log_time_ns == T0 + 7] == [b"a", b"b"]
    assert [r.kind for r in records].count("can") == 1
    cut = tmp_path / "handmade_cut.mcap"
    cut.write_bytes(strip_summary(data))
    cut_records, _ = assert_same(read_capture(cut))
    assert cut_records == records


def test_chunk_that_mcap_cannot_parse(tmp_path):
    # A channel record whose topic is not UTF-8, in the second of three chunks: records()
    # raises on the complete file and stops before that chunk on a truncated one.
    bad_channel = bytearray(encode(BUS))
    bad_channel[9 + 2 + 2 + 4] = 0xFF  # first byte of the topic
    chunks = [[("msg", 1, T0 + i, b"x%d" % i) for i in range(10)],
              [bytes(bad_channel), ("msg", 1, T0 + 20, b"y")],
              [("msg", 1, T0 + 30, b"z")]]
    path = tmp_path / "bad_channel.mcap"
    data = handmade(path, chunks, [IMU, BUS])
    capture = read_capture(path)
    with pytest.raises(UnicodeDecodeError):
        list(capture.records())
    with pytest.raises(UnicodeDecodeError):
        capture.record_arrays()
    cut = tmp_path / "bad_channel_cut.mcap"
    cut.write_bytes(strip_summary(data))
    records, arrays = assert_same(read_capture(cut))
    assert arrays.truncated and len(records) == 10


def test_message_of_an_unknown_channel(tmp_path):
    path = tmp_path / "unknown.mcap"
    data = handmade(path, [[("msg", 1, T0, b"a"), ("msg", 7, T0 + 1, b"b")]], [IMU])
    capture = read_capture(path)
    with pytest.raises(KeyError):  # mcap's SeekingReader: summary.channels[7]
        list(capture.records())
    with pytest.raises(McapError, match="no channel record found with id 7"):
        capture.record_arrays()
    cut = tmp_path / "unknown_cut.mcap"
    cut.write_bytes(strip_summary(data))
    records, _ = assert_same(read_capture(cut))  # the streaming scan skips it
    assert [r.payload for r in records] == [b"a"]


def test_uncompressed_chunks_with_wrong_stated_sizes(tmp_path):
    # Uncompressed chunks are read whatever size their record states.
    chunks = [[("msg", 1, T0 + 10 * k + i, bytes([k, i]) * 9) for i in range(10)] for k in range(4)]
    path = tmp_path / "sizes.mcap"
    data = handmade(path, chunks, [IMU], compression="", stated_size=3)
    records, _ = assert_same(read_capture(path))
    assert len(records) == 40
    cut = tmp_path / "sizes_cut.mcap"
    cut.write_bytes(strip_summary(data))
    assert assert_same(read_capture(cut))[0] == records


def test_chunk_index_with_a_late_start_time(tmp_path):
    # mcap's heap opens a chunk at the start time its index states: a wrong (late) one makes
    # records() yield that chunk's earlier messages late, out of log-time order.
    chunks = [[("msg", 1, T0 + 10 * i + k, bytes([k, i])) for i in range(8)] for k in range(4)]
    path = tmp_path / "late_start.mcap"
    handmade(path, chunks, [IMU], stated_starts=[T0, T0 + 45, T0 + 2, T0 + 3])
    records, _ = assert_same(read_capture(path))
    times = [r.log_time_ns for r in records]
    assert times != sorted(times) and len(times) == 32
    handmade(path, chunks, [IMU], stated_starts=[T0 - 5, T0, T0 + 1, T0 + 2])  # early: harmless
    records, _ = assert_same(read_capture(path))
    assert [r.log_time_ns for r in records] == sorted(r.log_time_ns for r in records)


def test_log_time_beyond_int64(tmp_path):
    path = tmp_path / "late.mcap"
    handmade(path, [[("msg", 1, T0, b"a"), ("msg", 1, 2**63 + 5, b"b")]], [IMU])
    capture = read_capture(path)
    assert [r.log_time_ns for r in capture.records()] == [T0, 2**63 + 5]
    with pytest.raises(OverflowError):
        capture.record_arrays()


def test_data_section_crc(tmp_path):
    # Without a chunk index the streaming path reads the file to its footer, checking the
    # data section CRC when there is one: a mismatch there makes the capture truncated.
    path = tmp_path / "crc.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=500, index_types=IndexType.MESSAGE, enable_data_crcs=True)
        w.start(library="abcdef")
        imu = w.register_channel("raw/imu", "polar.raw.serial", 0, {"driver": "stim300"})
        for i in range(100):
            w.add_message(imu, T0 + i, bytes([i]) * 20, T0 + i)
        w.finish()
    records, arrays = assert_same(read_capture(path))
    assert not arrays.truncated and len(records) == 100
    data = path.read_bytes()
    at = data.index(b"abcdef")
    path.write_bytes(data[:at] + b"abcdeF" + data[at + 6:])
    damaged, arrays = assert_same(read_capture(path))
    assert arrays.truncated and damaged == records


def test_corrupt_lz4_chunks_behave_like_records(tmp_path):
    # lz4 errors are not among the damage _scan stops at: records() raises them, and so must
    # record_arrays(); other flips give a CRC mismatch, a clean cut, in both.
    path = tmp_path / "lz4.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1_000, compression=CompressionType.LZ4)
        w.start()
        imu = w.register_channel("raw/imu", "polar.raw.serial", 0, {"driver": "stim300"})
        for i in range(300):
            w.add_message(imu, T0 + i, bytes([i % 7]) * (i % 30), T0 + i)
        w.finish()
    stripped = strip_summary(path.read_bytes())
    ends = chunk_ends(path)
    rng = random.Random(4)
    outcomes = set()
    cut = tmp_path / "lz4_cut.mcap"
    cut.write_bytes(stripped)
    # read_capture itself raises what records() raises: keep the Capture of the sound file.
    capture = read_capture(cut)
    for _ in range(25):
        damaged = bytearray(stripped)
        damaged[rng.randrange(ends[2] - 200, ends[2] - 1)] ^= 0xA5
        cut.write_bytes(bytes(damaged))
        try:
            expected = list(capture.records())
        except Exception as exc:  # noqa: BLE001
            with pytest.raises(type(exc)):
                capture.record_arrays()
            outcomes.add(type(exc).__name__)
        else:
            records, _ = assert_same(capture)
            assert records == expected
            outcomes.add("cut")
    assert "cut" in outcomes


# --- truncated files ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    """A complete capture in ~50 small chunks: serial, CAN and json, jittered log times."""
    path = tmp_path_factory.mktemp("arrays") / "run.mcap"
    rng = random.Random(2)
    with CaptureWriter(path, '[devices.imu]\ndriver = "stim300"\n', chunk_bytes=1_500) as w:
        for i in range(1_200):
            t = T0 + i * 1_000_000 + rng.randrange(-3_000_000, 3_000_000)
            w.add_serial("imu", "stim300", rng.randbytes(20 + i % 40), t)
            if i % 5 == 0:
                w.add_can("bus", "imu-can", 0x100 + i % 16, rng.randbytes(i % 9), t)
            if i % 50 == 0:
                w.add_out("state", {"i": i}, t)
    assert len(chunk_ends(path)) > 40
    return path, path.read_bytes()


def test_cuts_at_many_offsets(tmp_path, chunked):
    path, data = chunked
    complete = list(read_capture(path).records())
    offsets = set(range(0, len(data), 997))
    offsets |= {end + d for end in chunk_ends(path) for d in (-1, 0, 1, 20)}
    offsets |= set(range(len(data) - 30, len(data)))
    counts = []
    for offset in sorted(o for o in offsets if 0 <= o < len(data)):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:offset])
        capture = read_capture(cut)
        assert capture.truncated, offset
        records, _ = assert_same(capture)
        counts.append(len(records))
    assert counts == sorted(counts) and counts[0] == 0 and counts[-1] == len(complete)
    assert len(set(counts)) > 40  # the cuts fall in many different chunks


def test_cuts_with_zero_filled_tail_and_damaged_chunks(tmp_path, chunked):
    path, data = chunked
    rng = random.Random(5)
    ends = chunk_ends(path)
    cut = tmp_path / "cut.mcap"
    for _ in range(30):  # a power cut: the tail zero-filled
        offset = rng.randrange(len(data))
        cut.write_bytes(data[:offset] + b"\0" * rng.randrange(1, 5000))
        assert_same(read_capture(cut))
    stripped = strip_summary(data)
    for k in (3, 17, 30):  # a byte flipped inside chunk k: both readers stop before it
        damaged = bytearray(stripped)
        damaged[ends[k] - 40] ^= 0x55
        cut.write_bytes(bytes(damaged))
        capture = read_capture(cut)
        records, arrays = assert_same(capture)
        assert arrays.truncated
        assert 0 < len(records) < len(list(read_capture(path).records()))


def test_damaged_complete_file_is_never_silently_wrong(tmp_path, chunked):
    # records() on a complete file does not check chunk CRCs: a flipped byte can come out as
    # a different payload. record_arrays() checks them: it gives the records, or raises.
    path, data = chunked
    reference = read_capture(path).record_arrays()
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[5]
    rng = random.Random(8)
    raised = 0
    bad = tmp_path / "bad.mcap"
    for _ in range(40):
        damaged = bytearray(data)
        damaged[rng.randrange(chunk.chunk_start_offset + 60,
                              chunk.chunk_start_offset + chunk.chunk_length)] ^= 0x24
        bad.write_bytes(bytes(damaged))
        capture = read_capture(bad)
        assert not capture.truncated
        try:
            arrays = capture.record_arrays()
        except (CRCValidationError, zstandard.ZstdError):
            raised += 1
            continue
        assert arrays.data == reference.data
        assert (arrays.log_time_ns == reference.log_time_ns).all()
    assert raised > 30


# --- rotated pieces, empty captures ---------------------------------------------------------

def test_rotated_pieces(tmp_path, mixed_records):
    path = tmp_path / "run.mcap"
    writer = write_mixed(path, mixed_records * 4, chunk_bytes=2_000, rotate_bytes=20_000)
    pieces = rotated_paths(path)
    assert len(pieces) >= 3 and pieces == writer.paths
    total = 0
    for piece in pieces:
        capture = read_capture(piece)
        assert not capture.truncated
        records, arrays = assert_same(capture)
        assert list(zip(arrays.devices, arrays.drivers, arrays.kinds)) == devices_of(capture)
        total += len(records)
    assert total == len(mixed_records) * 4
    # The last piece of a crashed run: cut inside its data.
    last = pieces[-1].read_bytes()
    cut = tmp_path / "last_cut.mcap"
    cut.write_bytes(last[:len(last) // 2])
    records, arrays = assert_same(read_capture(cut))
    assert arrays.truncated and len(records) > 0


def test_empty_captures(tmp_path, config_toml):
    path = tmp_path / "empty.mcap"
    CaptureWriter(path, config_toml).close()
    capture = read_capture(path)
    records, arrays = assert_same(capture)
    assert records == [] and arrays.data == b"" and not arrays.truncated
    assert list(zip(arrays.devices, arrays.drivers, arrays.kinds)) == [
        ("imu", "stim300", "serial"), ("octans", "octans-nmea", "serial"),
        ("canimu", "imu-can", "can"), ("spare", "kvh1750", "serial")]
    for size in (0, 5, 8, 200):  # nothing, a cut magic, the magic, the header
        cut = tmp_path / f"empty_{size}.mcap"
        cut.write_bytes(path.read_bytes()[:size])
        records, arrays = assert_same(read_capture(cut))
        assert records == [] and arrays.truncated and arrays.devices == []
    # A file without any raw channel.
    only_json = tmp_path / "json.mcap"
    with CaptureWriter(only_json, "") as w:
        w.add_out("state", {"x": 1}, T0)
    records, arrays = assert_same(read_capture(only_json))
    assert records == [] and arrays.devices == []


def test_not_mcap_raises(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 100)
    capture = read_capture(path)  # a header record of garbage: an empty truncated capture
    assert_same(capture)
    path.write_bytes(b"\x89MCAP0\r\n")
    capture = read_capture(path)
    path.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        capture.record_arrays()

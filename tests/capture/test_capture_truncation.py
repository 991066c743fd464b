"""A capture cut at any byte (crash, power cut, file still open) reads cleanly up to the cut."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from gateway.capture import CaptureWriter, read_capture

T0 = 1_765_640_000_000_000_000
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def chunked_capture(tmp_path_factory):
    """A closed capture of 1500 records in ~60 small chunks, strictly increasing log times,
    with the records and, per chunk, (end offset, records in it and all before)."""
    path = tmp_path_factory.mktemp("trunc") / "run.mcap"
    with CaptureWriter(path, '[devices.imu]\ndriver = "stim300"\n', chunk_bytes=1500) as w:
        for i in range(1500):
            payload = bytes([i % 251]) * (20 + i % 40)
            w.add_serial("imu", "stim300", payload, T0 + i * 1_000_000)
            if i % 7 == 0:
                w.add_can("canimu", "imu-can", 0x100 + i % 16, payload[:8], T0 + i * 1_000_000 + 1)
    records = list(read_capture(path).records())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    ends = []
    for c in sorted(chunks, key=lambda c: c.chunk_start_offset):
        ends.append((c.chunk_start_offset + c.chunk_length,
                     sum(1 for r in records if r.log_time_ns <= c.message_end_time)))
    assert len(ends) > 40
    return Chunked((path, path.read_bytes(), records, ends))


class Chunked(tuple):
    """The fixture's value, with a short repr (hypothesis prints it on failure)."""

    def __repr__(self):
        return f"<capture of {len(self[2])} records, {len(self[1])} bytes>"


def expected_count(ends, offset):
    """Records a reader must recover from the first `offset` bytes: every complete chunk."""
    return max([n for end, n in ends if end <= offset], default=0)


def read_cut(tmp_path, data, offset, tail=b""):
    cut = tmp_path / f"cut_{offset}.mcap"
    cut.write_bytes(data[:offset] + tail)
    capture = read_capture(cut)
    records = list(capture.records())
    cut.unlink()
    return capture, records


def test_cuts_at_many_offsets_give_exactly_the_complete_chunks(tmp_path, chunked_capture):
    path, data, records, ends = chunked_capture
    offsets = set(range(0, len(data), 257))
    offsets |= {end + d for end, _ in ends for d in (-1, 0, 1)}
    offsets |= set(range(len(data) - 40, len(data)))
    last = -1
    for offset in sorted(o for o in offsets if 0 <= o < len(data)):
        capture, got = read_cut(tmp_path, data, offset)
        n = expected_count(ends, offset)
        assert capture.truncated, offset
        assert got == records[:n], offset
        assert len(got) >= last  # more bytes never give fewer records
        last = len(got)
        if offset > 4096:  # past the header, the metadata and the first chunk
            assert capture.config_toml.startswith("[devices.imu]")
            assert capture.devices["imu"].driver == "stim300"
    assert last == len(records)  # only the summary was cut


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(0.0, 1.0), zeros=st.integers(0, 5000))
def test_cut_followed_by_zero_filled_blocks_never_raises(tmp_path, chunked_capture, fraction,
                                                         zeros):
    # After a power cut a journaling filesystem can leave the file longer than its data,
    # zero-filled: the reader must treat that like a cut.
    path, data, records, ends = chunked_capture
    offset = int(fraction * (len(data) - 1))
    capture, got = read_cut(tmp_path, data, offset, b"\0" * zeros)
    assert capture.truncated
    assert got == records[:expected_count(ends, offset)]


def test_a_file_being_written_is_readable(tmp_path):
    path = tmp_path / "live.mcap"
    writer = CaptureWriter(path, "", flush_s=0.05)
    for i in range(100):
        writer.add_serial("imu", "stim300", b"\x93" * 40, T0 + i)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        capture = read_capture(path)
        if len(list(capture.records())) == 100:
            break
        time.sleep(0.05)
    assert capture.truncated
    assert len(list(capture.records())) == 100
    writer.close()
    assert not read_capture(path).truncated


CHILD = textwrap.dedent("""
    import sys, time
    from gateway.capture import CaptureWriter
    w = CaptureWriter(sys.argv[1], "")
    print("ready", flush=True)
    while True:  # a 1 kHz device, until killed
        w.add_serial("imu", "stim300", b"\\x93" * 40, time.time_ns())
        time.sleep(0.001)
""")


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], env=env,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        time.sleep(2.2)
        killed_at = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    finally:
        child.kill()
    capture = read_capture(path)
    times = [r.log_time_ns for r in capture.records()]
    assert capture.truncated
    assert capture.config_toml == ""
    assert len(times) > 1000
    assert times == sorted(times)
    assert killed_at - times[-1] < 1_000_000_000  # the loss is under one second
    assert max(b - a for a, b in zip(times, times[1:])) < 100_000_000  # and only at the end


def test_streaming_fallback_gives_what_the_indexed_reader_gives(tmp_path, mixed_records):
    # Jittered log times across devices: the fallback must sort like the indexed reader.
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, "", chunk_bytes=2000) as writer:
        for kind, args in mixed_records:
            (writer.add_serial if kind == "serial" else writer.add_can)(**args)
    indexed = list(read_capture(path).records())
    data = path.read_bytes()
    # Footer: opcode, length, summary_start (u64), summary_offset_start, crc; then the magic.
    footer_summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:footer_summary_start])  # every chunk kept, summary gone
    capture = read_capture(cut)
    assert capture.truncated
    assert list(capture.records()) == indexed
    assert [r.log_time_ns for r in indexed] != [a["log_time_ns"] for _, a in mixed_records]


def test_a_zeroed_last_byte_is_a_cut_not_a_complete_file(tmp_path, chunked_capture):
    """The footer and summary are intact but the closing magic is not (hypothesis found it:
    a cut at the last byte, then one zero byte): truncated, every record still read."""
    path, data, records, ends = chunked_capture
    capture, got = read_cut(tmp_path, data, len(data) - 1, b"\0")
    assert capture.truncated
    assert got == records

"""Rotation by size and by time: several files, each a complete capture on its own."""

import random
import time

from gateway.capture import CaptureWriter, read_capture, rotated_path, rotated_paths

T0 = 1_765_640_000_000_000_000
CONFIG = '[devices.imu]\ndriver = "stim300"\n[devices.bus]\ndriver = "imu-can"\ntransport = "can"\n'


def check_pieces(paths, n_written):
    """Every piece is complete and self-contained; together they hold every record once."""
    all_records = []
    for index, path in enumerate(paths):
        capture = read_capture(path)
        assert not capture.truncated, path
        assert capture.config_toml == CONFIG
        assert capture.format == "1"
        assert capture.metadata["file_index"] == str(index)
        assert {d: c.driver for d, c in capture.devices.items()} == {"imu": "stim300",
                                                                       "bus": "imu-can"}
        all_records.extend(capture.records())
    assert len(all_records) == n_written
    assert [r.log_time_ns for r in all_records] == sorted(r.log_time_ns for r in all_records)
    return all_records


def test_rotation_by_size(tmp_path):
    path = tmp_path / "run.mcap"
    rng = random.Random(1)
    payloads = [rng.randbytes(40) for _ in range(3000)]  # incompressible, like real frames
    with CaptureWriter(path, CONFIG, rotate_bytes=50_000, chunk_bytes=4_000) as writer:
        for i, payload in enumerate(payloads):
            writer.add_serial("imu", "stim300", payload, T0 + i * 500_000)
            if i % 10 == 0:
                writer.add_can("bus", "imu-can", 0x101, payload[:8], T0 + i * 500_000 + 1)
    assert len(writer.paths) >= 3
    assert writer.paths == [rotated_path(path, i) for i in range(len(writer.paths))]
    assert writer.paths[1].name == "run.0001.mcap"
    assert rotated_paths(path) == writer.paths
    assert not path.exists()
    records = check_pieces(writer.paths, 3300)
    assert [r.payload for r in records if r.kind == "serial"] == payloads
    # Documented bound: rotate_bytes + one chunk + one writer batch (256 records) + summary.
    bound = 50_000 + 4_000 + 256 * (40 + 31) + 4_000
    assert all(p.stat().st_size < bound for p in writer.paths)


def test_rotation_by_time(tmp_path):
    path = tmp_path / "run.mcap"
    n = 0
    with CaptureWriter(path, CONFIG, rotate_s=0.25) as writer:
        started = time.monotonic()
        while time.monotonic() - started < 1.0:
            writer.add_serial("imu", "stim300", b"\x93" * 40, T0 + n)
            n += 1
            time.sleep(0.002)
    assert 3 <= len(writer.paths) <= 6
    check_pieces(writer.paths, n)


def test_without_rotation_the_path_is_used_as_given(tmp_path):
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, CONFIG) as writer:
        writer.add_serial("imu", "stim300", b"x", T0)
    assert writer.paths == [path]
    assert rotated_paths(path) == [path]

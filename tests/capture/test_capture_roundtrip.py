"""Write every record kind, read it back byte-identical; metadata, channels, CAN layout, drops."""

import threading

import pytest
from mcap.reader import make_reader

from gateway.capture import (
    CanFrame,
    CaptureWriter,
    RawRecord,
    pack_can,
    read_capture,
    unpack_can,
)

T0 = 1_765_640_000_000_000_000  # an epoch time in 2025, ns


def expected_record(kind, args):
    if kind == "serial":
        return RawRecord(args["log_time_ns"], args["device"], args["driver"], "serial",
                         args["data"])
    remote = args["remote"]
    frame = CanFrame(args["arbitration_id"], args["data"], args["extended"], remote,
                     args["error"], args.get("fd", False), args.get("brs", False),
                     args["dlc"] if remote else len(args["data"]))
    return RawRecord(args["log_time_ns"], args["device"], args["driver"], "can", frame)


def write_all(writer, items):
    for kind, args in items:
        if kind == "serial":
            assert writer.add_serial(**args)
        else:
            assert writer.add_can(**args)


def test_every_raw_kind_reads_back_identical_in_log_time_order(tmp_path, config_toml,
                                                              mixed_records):
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, config_toml) as writer:
        write_all(writer, mixed_records)
    assert writer.stats()["written"] == len(mixed_records)
    assert writer.stats()["dropped"] == 0

    capture = read_capture(path)
    got = list(capture.records())
    want = sorted((expected_record(k, a) for k, a in mixed_records), key=lambda r: r[0])
    assert not capture.truncated
    assert got == want
    assert all(type(r.payload) is bytes for r in got if r.kind == "serial")


def test_metadata_and_channels_follow_the_interface(tmp_path, config_toml, mixed_records):
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, config_toml) as writer:
        write_all(writer, mixed_records)
    capture = read_capture(path)
    assert capture.config_toml == config_toml  # verbatim, comments included
    assert capture.format == "1"
    assert {d: (c.driver, c.kind) for d, c in capture.devices.items()} == {
        "imu": ("stim300", "serial"), "octans": ("octans-nmea", "serial"),
        "canimu": ("imu-can", "can"), "spare": ("kvh1750", "serial")}

    # The same facts straight from mcap's reader: names, encodings, no schema, driver metadata.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = [m for m in reader.iter_metadata() if m.name == "polar-gateway"]
    assert len(metadata) == 1
    assert metadata[0].metadata["format"] == "1"
    assert metadata[0].metadata["config"] == config_toml
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {"raw/imu", "raw/octans", "raw/canimu", "raw/spare"}
    assert channels["raw/canimu"].message_encoding == "polar.raw.can"
    assert channels["raw/imu"].message_encoding == "polar.raw.serial"
    assert all(c.schema_id == 0 for c in channels.values())
    assert channels["raw/octans"].metadata == {"driver": "octans-nmea"}


def test_can_byte_layout_is_the_interface_one():
    frame = CanFrame(0x12345678, b"\x01\x02", extended=True, fd=True, brs=True)
    # id u32 LE | flags (ext 0x01 | fd 0x08 | brs 0x10) | length | data
    assert pack_can(frame) == bytes.fromhex("78563412" "19" "02" "0102")
    remote = CanFrame(0x7E0, b"", remote=True, length=3)
    assert pack_can(remote) == bytes.fromhex("e0070000" "02" "03")
    error = CanFrame(0x20000004, b"\x00" * 8, error=True, extended=True)
    assert pack_can(error)[4] == 0x05
    for f in (frame, remote, error):
        assert unpack_can(pack_can(f)) == f


def test_unpack_can_rejects_a_length_byte_that_disagrees():
    with pytest.raises(ValueError):
        unpack_can(bytes.fromhex("01000000" "00" "08" "0102"))
    with pytest.raises(ValueError):
        unpack_can(b"\x01\x00")


def test_devices_seen_only_at_run_time_get_a_channel(tmp_path):
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, "") as writer:
        writer.add_serial("late", "kvh1750", b"\xfe\x81\xff\x55", T0)
        writer.add_can("bus", "imu-can", 0x101, b"\x01", T0 + 1)
    capture = read_capture(path)
    assert capture.devices["late"].driver == "kvh1750"
    assert capture.devices["bus"].kind == "can"
    assert [r.device for r in capture.records()] == ["late", "bus"]


def test_one_device_cannot_be_both_serial_and_can(tmp_path, config_toml):
    with CaptureWriter(tmp_path / "run.mcap", config_toml) as writer:
        with pytest.raises(ValueError):
            writer.add_can("imu", "stim300", 0x1, b"", T0)


def test_invalid_toml_is_refused(tmp_path):
    with pytest.raises(ValueError):
        CaptureWriter(tmp_path / "run.mcap", "[devices.imu\n")


def test_json_channels_round_trip(tmp_path):
    path = tmp_path / "run.mcap"
    states = [{"phase": "coarse", "roll_deg": 0.5 * i, "q_b_to_G": [1.0, 0.0, 0.0, 0.0]}
              for i in range(5)]
    with CaptureWriter(path, "") as writer:
        for i, s in enumerate(states):
            writer.add_out("align/state", s, T0 + i)
        writer.add_truth(T0 + 10, [1.0, 0.0, 0.0, 0.0], 85.0, 10.0)
    capture = read_capture(path)
    out = list(capture.json_messages("out/"))
    assert [m.payload for m in out] == states
    assert [m.topic for m in out] == ["out/align/state"] * 5
    truth = list(capture.json_messages("truth"))
    assert truth[0].payload == {"t_host_ns": T0 + 10, "q_b_to_e": [1.0, 0.0, 0.0, 0.0],
                                "lat_deg": 85.0, "lon_deg": 10.0}
    assert truth[0].log_time_ns == T0 + 10
    assert capture.topics["truth"] == "json"
    assert list(capture.records()) == []  # json channels are not raw records


def test_unencodable_payload_is_counted_and_skipped(tmp_path):
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, "") as writer:
        writer.add_out("health", {"bad": object()}, T0)
        writer.add_serial("imu", "stim300", b"ok", T0 + 1)
    assert writer.stats()["errors"] == 1
    assert [r.payload for r in read_capture(path).records()] == [b"ok"]


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    release = threading.Event()

    class StalledWriter(CaptureWriter):
        def _write(self, *item):  # the disk is "slow" until released
            release.wait()
            super()._write(*item)

    writer = StalledWriter(tmp_path / "run.mcap", "", queue_max=5)
    accepted = [writer.add_serial("imu", "stim300", bytes([i]), T0 + i) for i in range(50)]
    release.set()
    writer.close()
    stats = writer.stats()
    assert stats["dropped"] == accepted.count(False) > 0
    assert stats["written"] == accepted.count(True) == 50 - stats["dropped"]
    assert len(list(read_capture(tmp_path / "run.mcap").records())) == stats["written"]


def test_a_burst_at_normal_rates_drops_nothing(tmp_path):
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, "") as writer:
        for i in range(20_000):  # 10 s of a 2 kHz IMU, enqueued as fast as possible
            writer.add_serial("imu", "stim300", b"\x93" * 40, T0 + i * 500_000)
    assert writer.stats()["dropped"] == 0
    assert writer.stats()["written"] == 20_000


def test_add_after_close_raises(tmp_path):
    writer = CaptureWriter(tmp_path / "run.mcap", "")
    writer.close()
    with pytest.raises(RuntimeError):
        writer.add_serial("imu", "stim300", b"x", T0)


def test_unwritable_path_fails_in_the_constructor(tmp_path):
    with pytest.raises(OSError):
        CaptureWriter(tmp_path / "missing-dir" / "run.mcap", "")


def test_not_an_mcap_file_is_an_error(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"candump log, not mcap")
    with pytest.raises(ValueError):
        read_capture(path)


def test_an_empty_file_is_an_empty_truncated_capture(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"")
    capture = read_capture(path)
    assert capture.truncated
    assert capture.config_toml is None
    assert list(capture.records()) == []

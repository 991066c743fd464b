"""candump .log, .asc and .blf files written by python-can read back as raw CAN records."""

import can
import pytest

from gateway.capture import CanFrame, CaptureWriter, read_can_log, read_capture

EPOCH_S = 1_765_640_000.123456


def real_frames():
    """IMU-like traffic: standard and extended ids, CAN FD with bit-rate switch, a remote
    request and an error frame, at 200 Hz with microsecond timestamps."""
    msgs = []
    for i in range(200):
        t = EPOCH_S + i * 0.005 + (i % 7) * 1e-6
        if i % 50 == 10:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x7E0, is_remote_frame=True,
                                    dlc=8, is_extended_id=False, channel="can0"))
        elif i % 50 == 20:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x20000080, is_error_frame=True,
                                    data=bytes(8), channel="can0"))
        elif i % 4 == 3:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x18FF0100 + i % 4,
                                    is_extended_id=True, data=bytes([i % 256, 1, 2, 3, 4, 5]),
                                    channel="can0"))
        elif i % 9 == 0:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x123, is_fd=True,
                                    bitrate_switch=True, data=bytes(range(i % 5, i % 5 + 32)),
                                    is_extended_id=False, channel="can0"))
        else:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x101 + i % 2,
                                    is_extended_id=False, data=(i * 7919).to_bytes(8, "little"),
                                    channel="can0"))
    return msgs


def frame_of(msg, keep_remote_dlc=True):
    remote = msg.is_remote_frame
    return CanFrame(msg.arbitration_id, b"" if remote else bytes(msg.data), msg.is_extended_id,
                    remote, msg.is_error_frame, msg.is_fd, msg.bitrate_switch,
                    (msg.dlc if keep_remote_dlc else 0) if remote else len(msg.data))


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_can_log_round_trip(tmp_path, suffix):
    msgs = real_frames()
    path = tmp_path / f"imu{suffix}"
    with can.Logger(path) as logger:
        for m in msgs:
            logger(m)
    records = list(read_can_log(path, "canimu", "imu-can"))

    assert len(records) == len(msgs)
    assert {(r.device, r.driver, r.kind) for r in records} == {("canimu", "imu-can", "can")}
    # candump has no DLC for remote frames (python-can writes "R" and reads back 0).
    keep_remote_dlc = suffix != ".log"
    # Error frames keep only their flag through these formats (python-can drops or masks
    # their id and data); every other frame comes back exactly.
    assert [r.payload.error for r in records] == [m.is_error_frame for m in msgs]
    assert [r.payload for r in records if not r.payload.error] == [
        frame_of(m, keep_remote_dlc) for m in msgs if not m.is_error_frame]
    t_want = [round(m.timestamp * 1e9) for m in msgs]
    t_got = [r.log_time_ns for r in records]
    if suffix == ".asc":
        # Absolute times (not python-can's relative default), on a millisecond header base.
        assert all(abs(g - w) < 1_000_000 for g, w in zip(t_got, t_want))
        assert all(abs((g - t_got[0]) - (w - t_want[0])) <= 1_000
                   for g, w in zip(t_got, t_want))
    else:
        assert all(abs(g - w) <= 1_000 for g, w in zip(t_got, t_want))


def test_can_log_records_go_into_a_capture_unchanged(tmp_path):
    path = tmp_path / "imu.log"
    with can.Logger(path) as logger:
        for m in real_frames():
            logger(m)
    records = list(read_can_log(path, "canimu", "imu-can"))
    with CaptureWriter(tmp_path / "run.mcap", "") as writer:
        for r in records:
            f = r.payload
            writer.add_can(r.device, r.driver, f.arbitration_id, f.data, r.log_time_ns,
                           extended=f.extended, remote=f.remote, error=f.error, fd=f.fd,
                           brs=f.brs, dlc=f.length)
    assert list(read_capture(tmp_path / "run.mcap").records()) == records


def test_unknown_log_suffix_is_refused(tmp_path):
    with pytest.raises(ValueError):
        list(read_can_log(tmp_path / "imu.trc", "canimu", "imu-can"))

"""IMU over CAN: shipped DBCs, assembly by counter, incomplete sets, units, virtual buses."""
import math

import can
import pytest

from drivers.framing import counters_balance
from drivers.imu_can import (DEFAULT_DBC, ImuCanEncoder, ImuCanParser, encode_raw_record)

DTHETA = (1.25e-5, -2.5e-5, 3.0e-6)
DV = (0.0123, -0.0045, 0.04903)


@pytest.mark.parametrize("variant", ["classic", "fd"])
def test_shipped_dbc_shape(variant):
    parser = ImuCanParser(variant=variant)
    lengths = sorted(m.length for m in parser.parts.values())
    assert lengths == ([8, 8, 8, 8] if variant == "classic" else [64])
    assert all(m.is_fd == (variant == "fd") for m in parser.parts.values())
    assert parser.counter_modulus == (256 if variant == "classic" else 65536)
    assert DEFAULT_DBC[variant].is_file()


@pytest.mark.parametrize("variant", ["classic", "fd"])
def test_virtual_bus_round_trip(variant):
    protocol = can.CanProtocol.CAN_FD if variant == "fd" else can.CanProtocol.CAN_20
    channel = f"imu-test-{variant}"
    enc, parser = ImuCanEncoder(200.0, variant=variant), ImuCanParser(200.0, variant=variant)
    with can.Bus(interface="virtual", channel=channel, protocol=protocol) as tx, \
            can.Bus(interface="virtual", channel=channel, protocol=protocol) as rx:
        for k in range(50):
            for msg in enc.encode_messages(DTHETA, DV, counter=k, status=0):
                tx.send(msg)
        samples = []
        while (msg := rx.recv(timeout=0.5)) is not None:
            samples += parser.feed_message(msg)
    assert len(samples) == 50
    lsb_angle = 1e-9 if variant == "classic" else 1e-10
    for s in samples:
        assert s.dtheta_s == pytest.approx(DTHETA, abs=lsb_angle)
        assert s.dv_s == pytest.approx(DV, abs=1e-8)
        assert s.valid and not s.converted_from_rate
        assert s.temperature_c == pytest.approx(25.0)
    assert [s.counter for s in samples] == list(range(50))
    assert samples[-1].t_sensor == pytest.approx(49 / 200.0)
    assert parser.counters["incomplete_sets"] == 0 and parser.counters["sequence_gaps"] == 0


def test_incomplete_sets_gaps_unknown_ids_and_duplicates():
    enc, parser = ImuCanEncoder(), ImuCanParser(max_pending=2)
    msgs = []
    for k in range(10):
        parts = enc.encode(DTHETA, DV, counter=k)
        if k == 3:
            parts = parts[:2]          # two parts lost: set 3 never completes
        if k == 6:
            parts = []                 # whole sample lost
        msgs += parts
    msgs.insert(5, (0x7FF, b"\x00" * 8, False, 0.0))     # unknown id
    msgs.insert(9, msgs[8])                              # duplicated part
    out = parser.feed_messages(msgs) + parser.flush()
    assert [s.counter for s in out] == [0, 1, 2, 4, 5, 7, 8, 9]
    c = parser.counters
    assert c["incomplete_sets"] == 1 and c["unknown_ids"] == 1 and c["duplicate_parts"] == 1
    assert c["sequence_gaps"] == 2 and c["missing_frames"] == 2


def test_interleaved_parts_assemble_by_counter():
    enc, parser = ImuCanEncoder(), ImuCanParser()
    a, b = enc.encode(DTHETA, DV, 1), enc.encode((0, 0, 0), (0, 0, 0), 2)
    out = parser.feed_messages([a[0], b[0], a[1], b[1], b[2], b[3], a[2], a[3]])
    assert [s.counter for s in out] == [2, 1]
    assert out[1].dtheta_s == pytest.approx(DTHETA, abs=1e-9)
    assert out[0].dtheta_s == (0.0, 0.0, 0.0)


def test_status_flags_invalidate():
    enc, parser = ImuCanEncoder(), ImuCanParser()
    s, = parser.feed_messages(enc.encode(DTHETA, DV, 0, status=0b1_0100_0000))
    assert set(s.flags) == {"startup", "temperature_warning"} and not s.valid
    s, = parser.feed_messages(enc.encode(DTHETA, DV, 1, status=1 << 8))
    assert s.flags == ("temperature_warning",) and s.valid


def test_rate_units_from_signal_map(tmp_path):
    dbc = tmp_path / "rates.dbc"
    dbc.write_text('''VERSION ""
NS_ :
BS_:
BU_: IMU
BO_ 50 Gyro: 8 IMU
 SG_ Seq : 0|8@1+ (1,0) [0|255] "" IMU
 SG_ Gx : 8|16@1- (0.01,0) [-327.68|327.67] "deg/s" IMU
 SG_ Gy : 24|16@1- (0.01,0) [-327.68|327.67] "deg/s" IMU
 SG_ Gz : 40|16@1- (0.01,0) [-327.68|327.67] "deg/s" IMU
BO_ 52 Acc: 8 IMU
 SG_ Seq : 0|8@1+ (1,0) [0|255] "" IMU
 SG_ Ax : 8|16@1- (0.001,0) [-32.768|32.767] "g" IMU
 SG_ Ay : 24|16@1- (0.001,0) [-32.768|32.767] "g" IMU
 SG_ Az : 40|16@1- (0.001,0) [-32.768|32.767] "g" IMU
''')
    smap = {"gyro": ["Gx", "Gy", "Gz"], "accel": ["Ax", "Ay", "Az"], "counter": "Seq"}
    parser = ImuCanParser(100.0, dbc=dbc, signal_map=smap)
    gyro = parser.db.get_message_by_name("Gyro").encode({"Seq": 4, "Gx": 10.0, "Gy": 0, "Gz": 0})
    acc = parser.db.get_message_by_name("Acc").encode({"Seq": 4, "Ax": 0, "Ay": 0, "Az": 1.0})
    s, = parser.feed_messages([(50, gyro, False, 1.0), (52, acc, False, 1.0)])
    assert s.converted_from_rate
    assert s.dtheta_s[0] == pytest.approx(math.radians(10.0) / 100.0)
    assert s.dv_s[2] == pytest.approx(9.80665 / 100.0)
    with pytest.raises(ValueError):
        ImuCanParser(dbc=dbc, signal_map=dict(smap, gyro_unit="furlong"))
    with pytest.raises(ValueError):
        ImuCanParser(dbc=dbc, signal_map=dict(smap, gyro=["Gx", "Gy", "Nope"]))


def test_raw_records_bytes_interface():
    enc = ImuCanEncoder(variant="fd")
    data = b"".join(encode_raw_record(a, d, fd) for k in range(5)
                    for a, d, fd in enc.encode(DTHETA, DV, k))
    data = b"\xff\xff" + data[:70] + b"\x01" + data[70:]
    parser = ImuCanParser(variant="fd")
    out = parser.feed(data[:33]) + parser.feed(data[33:]) + parser.flush()
    assert [s.counter for s in out][-3:] == [2, 3, 4]
    assert parser.counters["framing_errors"] >= 1
    assert counters_balance(parser.counters, parser.buffered)


def test_error_frames_counted():
    parser = ImuCanParser()
    err = can.Message(is_error_frame=True, arbitration_id=0, data=b"")
    assert parser.feed_message(err) == []
    assert parser.counters["error_frames"] == 1

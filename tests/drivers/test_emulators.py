"""Emulated devices: truth in, encoded frames out on a real pty / a virtual CAN bus, with faults."""
import time
import types

import can
import numpy as np
import pytest
import serial

from drivers import registry
from drivers.emulators import (AttitudeArraySource, CanEmulator, FaultInjector, ImuArraySource,
                               PtyEmulator, make_frame_encoder, render)


def imu_truth(n, rate_hz, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(1, n + 1) / rate_hz
    return ImuArraySource(t, rng.normal(0, 1e-4, (n, 3)), rng.normal(0, 1e-3, (n, 3))
                          + [0, 0, 9.80665 / rate_hz])


def test_render_every_driver_round_trips():
    imu = imu_truth(50, 200.0)
    att = AttitudeArraySource(np.arange(1, 21) * 0.1, {
        "roll_deg": np.linspace(-5, 5, 20), "pitch_deg": np.linspace(2, -2, 20),
        "heading_true_deg": np.linspace(350, 359, 20)})
    for name in ("stim300", "kvh1750", "octans-nmea", "octans-stdbin"):
        cfg = {"rate_hz": 200.0, "cycle_leader": "HDT"} if name != "octans-stdbin" else {}
        source = att if registry.DRIVERS[name].role == "attitude_reference" else imu
        data = render(make_frame_encoder(name, cfg), source)
        parser = registry.create(name, cfg)
        out = parser.feed(data) + parser.flush()
        assert len(out) == len(source), name
        if source is imu:
            got = np.array([s.dtheta_s for s in out])
            assert np.abs(got - imu.dtheta_s).max() < 1e-8, name
        else:
            assert [s.roll_deg for s in out] == pytest.approx(att.columns["roll_deg"], abs=0.006)
            assert [s.heading_true_deg for s in out] == pytest.approx(
                att.columns["heading_true_deg"], abs=1e-3)


def test_faults_are_seen_by_the_parser():
    imu = imu_truth(400, 200.0)
    enc = make_frame_encoder("stim300", {"rate_hz": 200.0})
    drops = FaultInjector(seed=3, drop_prob=0.05)
    parser = registry.create("stim300", {"rate_hz": 200.0})
    out = parser.feed(render(enc, imu, drops)) + parser.flush()
    assert drops.counts["dropped"] > 5
    assert len(out) == 400 - drops.counts["dropped"]
    assert parser.counters["missing_frames"] <= drops.counts["dropped"]
    assert parser.counters["sequence_gaps"] >= 1
    flips = FaultInjector(seed=4, bitflip_prob=0.05, garbage_prob=0.05, truncate_prob=0.02)
    parser = registry.create("stim300", {"rate_hz": 200.0})
    out = parser.feed(render(enc, imu, flips)) + parser.flush()
    damaged = flips.counts["flipped"] + flips.counts["truncated"]
    assert damaged > 5 and len(out) >= 400 - damaged - 1
    assert parser.counters["checksum_errors"] >= flips.counts["flipped"]
    assert parser.counters["resyncs"] >= 1


def read_for(port, parser, seconds, ser=None):
    ser = ser or serial.Serial(port, timeout=0.02)
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        out += parser.feed(ser.read(4096))
    return out, ser


def test_pty_emulator_stall_and_disconnect():
    imu = imu_truth(100000, 500.0)
    parser = registry.create("kvh1750", {"rate_hz": 500.0})
    with PtyEmulator("kvh1750", imu, 500.0) as emu:
        out, ser = read_for(emu.port, parser, 0.3)
        assert len(out) > 50
        k = out[0].counter
        assert out[0].dtheta_s == pytest.approx(imu.dtheta_s[k], rel=1e-6)
        emu.stall(0.1)
        more, ser = read_for(emu.port, parser, 0.3, ser)
        assert emu.stalled_frames > 10
        assert parser.counters["sequence_gaps"] >= 1 and parser.counters["missing_frames"] > 10
        emu.disconnect()
        ser.close()
        assert emu.reconnects == 1 and emu.port is not None
        again, ser = read_for(emu.port, parser, 0.3)
        ser.close()
        assert len(again) > 50
    assert parser.counters["checksum_errors"] == 0 or parser.counters["resyncs"] >= 1


def test_can_emulator_on_virtual_bus_with_faults():
    imu = imu_truth(200, 1000.0)
    faults = FaultInjector(seed=5, drop_prob=0.02, garbage_prob=0.02)
    parser = registry.create("imu-can", {"rate_hz": 1000.0, "variant": "fd"})
    rx = can.Bus(interface="virtual", channel="emu-fd", protocol=can.CanProtocol.CAN_FD)
    with CanEmulator(imu, 1000.0, {"variant": "fd"}, faults=faults, channel="emu-fd") as emu:
        emu.done.wait(2.0)
    out = []
    while (msg := rx.recv(timeout=0.1)) is not None:
        out += parser.feed_message(msg)
    out += parser.flush()        # the stream ended: samples held behind a lost one come out
    rx.shutdown()
    assert len(out) == 200 - faults.counts["dropped"]
    assert [s.counter for s in out] == sorted(s.counter for s in out)
    assert parser.counters["unknown_ids"] == faults.counts["garbage_bursts"]
    got = {s.counter: s.dtheta_s for s in out}
    k = next(iter(got))
    assert got[k] == pytest.approx(imu.dtheta_s[k], abs=1e-10)


def test_attitude_source_from_reference_duck_typing():
    ref = types.SimpleNamespace(t_valid=np.array([0.1, 0.2]), roll_deg=np.array([1.0, 2.0]),
                                pitch_deg=np.array([0.5, 0.25]),
                                heading_true_deg=np.array([10.0, 20.0]), heave_m=None)
    src = AttitudeArraySource.from_reference(ref)
    items = list(src)
    assert [t for t, _ in items] == [0.1, 0.2]
    assert items[1][1].roll_deg == 2.0 and items[1][1].heave_m is None

"""The pipeline in one process: real ptys, real drivers, the real engine, real Zenoh loopback."""
import asyncio
import json
import os
import socket
import threading
import time

import pytest

from gateway.config import ConfigError, parse_config_text
from gateway.pipeline import Pipeline, build_parsers, make_engine
from gateway.zenoh_io import ZenohIO
from ptydevices import PtyDevices, config_text

STATE_KEYS = {"phase", "method", "imu_time_ns", "elapsed_s", "lat_deg", "lon_deg", "grid_angle_deg",
              "q_b_to_G", "q_b_to_e", "roll_deg", "pitch_deg", "heading_grid_deg", "heading_true_deg",
              "sigma_deg", "gyro_bias_dph", "accel_bias_ug", "converged"}


async def until(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return pred()


@pytest.fixture
def devices(tmp_path):
    devs = PtyDevices(tmp_path, seed=2, speed=10.0)
    yield devs
    devs.stop()


@pytest.fixture
def devices_5x(tmp_path):
    # An accelerated run multiplies host scheduling jitter on the data timeline by its speed:
    # at 10x, a CI machine short of CPU delayed OCTANS reads by tens of ms of wall time, i.e.
    # hundreds of ms of data on a rocking base; most references were then gated and the result
    # was 12 sigma off in roll (0.12 deg). 5x keeps the test about accuracy, not about the host.
    devs = PtyDevices(tmp_path, seed=2, speed=5.0)
    yield devs
    devs.stop()


async def test_accelerated_alignment_publishes_states_and_result(devices_5x, port, client):
    devices = devices_5x
    cfg = parse_config_text(config_text(devices, port, coarse_s=10, fine_s=300))
    with ZenohIO(cfg.zenoh) as zio:
        c = client(port)
        got, lock = [], threading.Lock()

        def on(s):
            with lock:
                got.append((str(s.key_expr), json.loads(s.payload.to_bytes())))
        sub = c.declare_subscriber("t/gw/**", on)
        pipe = Pipeline(cfg, zio, make_engine(cfg), time_scale=5.0)
        stop = asyncio.Event()
        runner = asyncio.create_task(pipe.run(stop))
        devices.start()
        try:
            assert await until(lambda: pipe.results, timeout=50.0), (
                pipe.last_state and (pipe.last_state["phase"], pipe.last_state["reason"],
                                     pipe.last_state["elapsed_s"], pipe.last_state["sigma_deg"]),
                pipe.engine.counters, pipe.devices["imu"].timeline.clock.stats())
        finally:
            stop.set()
            await asyncio.wait_for(runner, 10.0)
        sub.undeclare()
    with lock:
        keys = {k for k, _ in got}
        states = [p for k, p in got if k == "t/gw/align/state"]
        results = [p for k, p in got if k == "t/gw/align/result"]
    assert {"t/gw/align/state", "t/gw/health", "t/gw/sensors/imu", "t/gw/sensors/octans"} <= keys
    assert STATE_KEYS <= set(states[-1])
    phases = [s["phase"] for s in states]
    assert "coarse" in phases and "fine" in phases
    assert results and results[0]["phase"] == "aligned" and results[0]["converged"] is True
    # the result's imu_time_ns is on the accelerated timeline: back to wall time, then sim time
    r = results[0]
    wall = pipe.unscale_time(r["imu_time_ns"])
    truth = devices.truth(devices.sim_time(wall))
    errs = []
    for name, sigma in (("roll", "roll"), ("pitch", "pitch"), ("heading_true", "heading")):
        err = (r[f"{name}_deg"] - float(truth[f"{name}_deg"][0]) + 180) % 360 - 180
        print(f"{name} error vs truth {err:.4f} deg, 1-sigma {r['sigma_deg'][sigma]:.4f}")
        errs.append((name, err, r["sigma_deg"][sigma]))
    print("engine counters:", pipe.engine.counters)
    for name, err, sigma in errs:
        assert abs(err) < max(0.1, 6 * sigma), errs
    h = pipe.last_health
    assert h["devices"]["imu"]["link"]["state"] == "up"
    assert h["devices"]["imu"]["samples"]["samples"] > 1000
    assert h["devices"]["octans"]["stale"] is False
    assert h["pipeline"]["engine_queue_drops"] == 0
    assert h["engine"]["alive"] is True


async def test_unplugged_imu_is_reported_and_alignment_restarts_after_replug(devices, port):
    cfg = parse_config_text(config_text(devices, port, coarse_s=10))
    pipe = Pipeline(cfg, None, make_engine(cfg), time_scale=10.0)
    stop = asyncio.Event()
    runner = asyncio.create_task(pipe.run(stop))
    devices.start()
    try:
        assert await until(lambda: pipe.last_state and pipe.last_state["phase"] == "coarse")
        devices.imu.unplug()
        assert await until(lambda: pipe.devices["imu"].task.state in ("lost", "connecting"))
        assert await until(lambda: pipe.health()["devices"]["imu"]["link"]["open_failures"] >= 1)
        await asyncio.sleep(0.3)
        devices.imu.plug()
        assert await until(lambda: pipe.devices["imu"].task.state == "up"
                           and pipe.devices["imu"].task.counters["connects"] >= 2)
        fed = pipe.worker.counters["imu_fed"]
        assert await until(lambda: pipe.worker.counters["imu_fed"] > fed + 200)   # data flows again
        await asyncio.sleep(0.5)
        h = pipe.health()
        assert h["devices"]["imu"]["link"]["losses"] >= 1
        assert h["engine"]["counters"]["restarts"] >= 1       # the outage outlasted gap_bridge_s
        assert h["devices"]["imu"]["link"]["state"] == "up"
    finally:
        stop.set()
        await asyncio.wait_for(runner, 10.0)


async def test_full_engine_queue_drops_and_counts(devices, port):
    cfg = parse_config_text(config_text(devices, port, extra="[pipeline]\nengine_queue = 16\n"))
    pipe = Pipeline(cfg, None, make_engine(cfg))       # worker not started: nobody drains
    data = devices.enc.encode_batch([[1e-6, 0, 0]] * 100, [[0, 0, 0.049]] * 100)
    pipe.devices["imu"].on_data(data, time.time_ns())
    assert pipe.q.qsize() == 16
    assert pipe.counters["engine_queue_drops"] == 100 - 16
    assert pipe.health()["pipeline"]["engine_queue_high_water"] == 16


def test_bad_engine_option_is_a_config_error(devices, port):
    cfg = parse_config_text(config_text(devices, port, extra="[align.engine_options]\nwarp = 9\n"))
    with pytest.raises(ConfigError, match=r"^align\.engine_options\.warp: unknown engine setting"):
        make_engine(cfg)
    cfg = parse_config_text(config_text(devices, port, extra="[align.engine_options]\nstep_s = 99.0\n"))
    with pytest.raises(ConfigError, match=r"^align\.engine_options\.step_s: must be within"):
        make_engine(cfg)
    bad = config_text(devices, port).replace('rate_hz = 10\n', 'rate_hz = 10\ndriver_options = {product = "gyro"}\n')
    with pytest.raises(ConfigError, match=r"^devices\.octans\.driver_options:"):
        build_parsers(parse_config_text(bad))


async def test_sd_notify_ready_watchdog_stopping(devices, port, tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    cfg = parse_config_text(config_text(devices, port))
    pipe = Pipeline(cfg, None, make_engine(cfg))
    stop = asyncio.Event()
    runner = asyncio.create_task(pipe.run(stop))
    await asyncio.sleep(0.55)
    stop.set()
    await asyncio.wait_for(runner, 10.0)
    msgs = []
    while True:
        try:
            msgs.append(sock.recv(4096).decode())
        except BlockingIOError:
            break
    sock.close()
    assert msgs[0] == "STATUS=running\nREADY=1"
    assert 3 <= msgs.count("WATCHDOG=1") <= 7           # every 0.1 s for ~0.55 s
    assert msgs[-1] == "STOPPING=1"

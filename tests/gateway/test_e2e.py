"""Across processes: `polar-gateway run` in a subprocess against emulated devices on ptys;
Zenoh clients in this process and `listen`/`status` subprocesses talk to it over loopback."""
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from ptydevices import PtyDevices, config_text

REPO = Path(__file__).resolve().parents[2]
STATE_TYPES = {"phase": str, "method": str, "imu_time_ns": (int, type(None)), "elapsed_s": (int, float),
               "lat_deg": float, "lon_deg": float, "grid_angle_deg": float,
               "q_b_to_G": (list, type(None)), "q_b_to_e": (list, type(None)),
               "roll_deg": (float, type(None)), "pitch_deg": (float, type(None)),
               "heading_grid_deg": (float, type(None)), "heading_true_deg": (float, type(None)),
               "sigma_deg": dict, "gyro_bias_dph": (list, type(None)),
               "accel_bias_ug": (list, type(None)), "converged": bool}


def cli(*args, timeout=20):
    return subprocess.run([sys.executable, "-m", "gateway", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def wait_for(pred, timeout=8.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.fixture
def gateway(tmp_path, port):
    devs = PtyDevices(tmp_path, seed=3, speed=1.0)
    cfg = tmp_path / "gateway.toml"
    cfg.write_text(config_text(devs, port, prefix="e2e/gw", coarse_s=20))
    devs.start()
    proc = subprocess.Popen([sys.executable, "-m", "gateway", "run", "--config", str(cfg)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    yield proc, devs, port
    if proc.poll() is None:
        proc.kill()
        proc.wait(5)
    devs.stop()


def test_run_publishes_answers_reconnects_and_stops_on_sigterm(gateway, client):
    proc, devs, port = gateway
    c = client(port)
    live, states, lock = [], [], threading.Lock()
    tok = c.liveliness().declare_subscriber("e2e/gw/alive", lambda s: live.append(s.kind), history=True)
    sub = c.declare_subscriber("e2e/gw/align/state", lambda s: states.append(json.loads(s.payload.to_bytes())))
    try:
        assert wait_for(lambda: zenoh.SampleKind.PUT in live), proc.stderr.read() if proc.poll() is not None else "no token"
        assert wait_for(lambda: any(s["phase"] == "coarse" for s in states))
        last = states[-1]
        for key, typ in STATE_TYPES.items():
            assert isinstance(last[key], typ), (key, last[key])
        assert set(last["sigma_deg"]) == {"roll", "pitch", "heading"}
        assert last["method"] == "polar" and last["lat_deg"] == 85.0

        r = cli("listen", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", "e2e/gw", "--count", "3",
                "--duration", "10")
        assert r.returncode == 0, r.stderr
        lines = [json.loads(x) for x in r.stdout.splitlines()]
        assert len(lines) == 3 and all(x["key"].startswith("e2e/gw/") for x in lines)

        r = cli("status", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", "e2e/gw", "--compact")
        assert r.returncode == 0, r.stderr
        status = json.loads(r.stdout)
        assert status["state"]["phase"] in ("coarse", "fine")
        assert status["health"]["devices"]["imu"]["link"]["state"] == "up"

        devs.imu.unplug()                                    # the IMU disappears...
        time.sleep(1.0)
        devs.imu.plug()                                      # ...and comes back
        def imu_back():
            r = cli("status", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", "e2e/gw", "--compact")
            h = json.loads(r.stdout)["health"]["devices"]["imu"]["link"] if r.returncode == 0 else {}
            return h.get("losses", 0) >= 1 and h.get("state") == "up" and h.get("connects", 0) >= 2
        assert wait_for(imu_back, timeout=10.0)

        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(8) == 0, proc.stderr.read()
        assert time.monotonic() - t0 < 5.0
        assert wait_for(lambda: live[-1] == zenoh.SampleKind.DELETE)
    finally:
        sub.undeclare()
        tok.undeclare()


def test_status_without_gateway_fails_with_one_line(port):
    r = cli("status", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.5")
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "no gateway answered" in r.stderr


def test_bad_config_key_exits_2_naming_it(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[site]\nlatitude_deg = 85.0\nlongitude_deg = 10.0\n[devices.imu]\nrole = "imu"\n'
                   'driver = "stim300"\ntransport = "serial"\nport = "/dev/null"\nbaudrate = "fast"\nrate_hz = 200\n')
    r = cli("run", "--config", str(cfg))
    assert r.returncode == 2
    assert r.stderr == 'polar-gateway: devices.imu.baudrate: expected an integer, got "fast"\n'
    r = cli("run")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--config" in r.stderr


def test_emulate_serves_devices_on_ptys_until_sigterm(tmp_path, port):
    import serial

    from drivers.stim300 import Stim300Parser
    devs = PtyDevices(tmp_path, seed=1)
    cfg = tmp_path / "bench.toml"
    cfg.write_text(config_text(devs, port))          # the same device tables a gateway uses
    devs.stop()
    proc = subprocess.Popen([sys.executable, "-m", "gateway", "emulate", "--config", str(cfg)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline().split("\t") for _ in range(2)]
        served = {name: (driver, path.strip()) for name, driver, path in lines}
        assert served["imu"][0] == "stim300" and served["octans"][0] == "octans-nmea"
        parser, samples = Stim300Parser(rate_hz=200, datagram=0x93), []
        with serial.Serial(served["imu"][1], 921600, timeout=0.2) as port_:
            end = time.monotonic() + 3.0
            while len(samples) < 50 and time.monotonic() < end:
                samples += parser.feed(port_.read(4096))
        assert len(samples) >= 50 and parser.counters["crc_errors"] == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(8) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_run_on_a_busy_port_fails_with_one_line(tmp_path):
    import socket
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        devs = PtyDevices(tmp_path)
        cfg = tmp_path / "g.toml"
        cfg.write_text(config_text(devs, busy.getsockname()[1]))
        try:
            r = cli("run", "--config", str(cfg))
        finally:
            devs.stop()
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "address already in use" in r.stderr


def test_run_stops_cleanly_on_sigint(gateway, client):
    proc, devs, port = gateway
    c = client(port)
    live = []
    tok = c.liveliness().declare_subscriber("e2e/gw/alive", lambda s: live.append(s.kind), history=True)
    try:
        assert wait_for(lambda: zenoh.SampleKind.PUT in live)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(8) == 0, proc.stderr.read()
        assert wait_for(lambda: live[-1] == zenoh.SampleKind.DELETE)
    finally:
        tok.undeclare()

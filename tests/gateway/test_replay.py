"""simulate -> capture -> replay: the same drivers, timesync and engine as live, deterministic."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from align.simulator import Scenario, Simulator
from gateway.simulate import T0_NS, simulate

REPO = Path(__file__).resolve().parents[2]


def cli(*args):
    return subprocess.run([sys.executable, "-m", "gateway", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="module")
def capture_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "sim.mcap"
    summary = simulate(str(path), duration_s=70.0, seed=4, coarse_s=20.0, fine_s=200.0)
    assert summary["imu_datagrams"] == 14000 and summary["reference_cycles"] == 700
    return path


def test_replay_aligns_against_the_simulators_truth_and_is_deterministic(capture_file, tmp_path):
    outs = []
    for i in range(2):
        out = tmp_path / f"out{i}.jsonl"
        r = cli("replay", str(capture_file), "--output", str(out))
        assert r.returncode == 0, r.stderr
        outs.append(out.read_bytes())
    lines = [json.loads(x) for x in outs[0].splitlines()]
    # same capture, byte-identical output: every time in every payload (health included)
    # comes from the data timeline, none from the wall clock
    assert outs[0] == outs[1] and len(outs[0].splitlines()) > 14000
    keys = {x["key"] for x in lines}
    assert keys == {"uuv/uuv1/align/state", "uuv/uuv1/align/result", "uuv/uuv1/health",
                    "uuv/uuv1/sensors/imu", "uuv/uuv1/sensors/octans"}
    results = [x["payload"] for x in lines if x["key"].endswith("align/result")]
    assert len(results) == 1 and results[0]["phase"] == "aligned"
    states = [x["payload"] for x in lines if x["key"].endswith("align/state")]
    assert 600 <= len(states) <= 720                       # 10 Hz of data time over 70 s
    r = results[0]
    truth = Simulator(Scenario(), seed=4).truth((r["imu_time_ns"] - T0_NS) / 1e9)
    for name, sig in (("roll", "roll"), ("pitch", "pitch"), ("heading_true", "heading")):
        err = (r[f"{name}_deg"] - float(truth[f"{name}_deg"][0]) + 180) % 360 - 180
        assert abs(err) < max(0.02, 4 * r["sigma_deg"][sig]), (name, err, r["sigma_deg"])
    health = [x["payload"] for x in lines if x["key"].endswith("health")][-1]
    ts = health["devices"]["imu"]["timesync"]
    assert ts["missing_samples"] == 0 and ts["clock_jumps"] == 0
    summary = json.loads(r_last_line(cli("replay", str(capture_file))))
    assert summary["records"] == 14700 and summary["phase"] == "aligned"


def r_last_line(r):
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


def test_replay_bad_arguments_exit_2(capture_file, tmp_path):
    r = cli("replay", str(capture_file), "--speed", "0")
    assert r.returncode == 2 and r.stderr.startswith("polar-gateway: --speed:")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    r = cli("replay", str(junk))
    assert r.returncode == 2 and "not a readable capture" in r.stderr and r.stderr.count("\n") == 1

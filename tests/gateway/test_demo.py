"""`polar-gateway demo` end to end: emulated devices on ptys (or virtual CAN), the real
drivers, pipeline, engine and Zenoh; the final table against the simulator's truth."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("imu", ["serial", "can"])
def test_demo_aligns_and_prints_estimate_truth_sigma(imu, port):
    # 5x, not 10x: the speed multiplies host jitter on the data timeline (test_pipeline.py)
    r = subprocess.run([sys.executable, "-m", "gateway", "demo", "--coarse-s", "20", "--speed", "5",
                        "--imu", imu, "--listen", f"tcp/127.0.0.1:{port}"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr
    out = r.stdout
    assert "final state: aligned" in out
    assert re.search(r"^(coarse|fine|aligned)\s+t=", out, re.M)        # the live progress
    rows = {}
    for line in out.splitlines():
        m = re.match(r"^(roll|pitch|heading true) \[deg\]\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)$", line)
        if m:
            rows[m.group(1)] = [float(x) for x in m.groups()[1:]]
    assert set(rows) == {"roll", "pitch", "heading true"}
    for name, (est, truth, sigma, err) in rows.items():
        assert abs(((est - truth + 180) % 360 - 180) - err) < 1e-3
        assert 0 < sigma < 0.1 and abs(err) < 0.15, (name, est, truth, sigma, err)


def test_demo_rejects_a_bad_speed():
    r = subprocess.run([sys.executable, "-m", "gateway", "demo", "--speed", "0"], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.strip().endswith("--speed must be within (0, 100]")

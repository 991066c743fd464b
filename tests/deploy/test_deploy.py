"""deploy/: the example configuration is valid, and the systemd unit passes systemd-analyze."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.config import load_config
from gateway.pipeline import make_engine

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_example_configuration_loads_and_builds_an_engine():
    cfg = load_config(DEPLOY / "gateway.example.toml")
    assert cfg.site.latitude_deg == 85.0
    assert {d.role for d in cfg.devices.values()} == {"imu", "attitude_reference"}
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",) or list(cfg.zenoh.listen) == ["tcp/127.0.0.1:7447"]
    assert not cfg.zenoh.multicast_scouting and not cfg.zenoh.gossip_scouting
    engine = make_engine(cfg)
    assert engine.cfg.coarse_form == "position" and engine.cfg.fine.motion == "auto"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_unit_verifies(tmp_path):
    unit = (DEPLOY / "polar-gateway.service").read_text()
    # verify checks that ExecStart exists: point it at this interpreter.
    unit = unit.replace("/opt/polar-gateway/venv/bin/polar-gateway", f"{sys.executable} -m gateway")
    path = tmp_path / "polar-gateway.service"
    path.write_text(unit)
    proc = subprocess.run(["systemd-analyze", "verify", "--recursive-errors=no", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "Type=notify" in unit and "WatchdogSec=" in unit
    bad = [line for line in proc.stderr.splitlines() if str(path.name) in line]
    assert not bad, proc.stderr

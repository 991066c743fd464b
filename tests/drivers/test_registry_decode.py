"""Driver registry factories and the `decode` command."""
import json
import math

import can
import pytest

from drivers import decode, registry
from drivers.imu_can import ImuCanEncoder
from drivers.kvh1750 import Kvh1750Encoder, Kvh1750Parser
from drivers.octans_nmea import OctansNmeaParser
from drivers.octans_stdbin import OctansStdbinParser
from drivers.stim300 import Stim300Encoder, Stim300Parser
from drvhelp import DATA


def test_registry_names_and_factories():
    assert set(registry.DRIVERS) == {"stim300", "kvh1750", "imu-can", "octans-nmea",
                                     "octans-stdbin"}
    stim = registry.create("stim300", {"rate_hz": 250, "output": "rate", "accel_range_g": 30,
                                       "datagram": 0xA7, "driver": "stim300", "port": "/dev/x"})
    assert isinstance(stim, Stim300Parser)
    assert (stim.rate_hz, stim.output, stim.accel_range_g, stim.layout.ident) == (
        250.0, "rate", 30, 0xA7)
    assert registry.create("stim300", {"datagram": "0x91"}).layout.ident == 0x91
    assert isinstance(registry.create("kvh1750", {}), Kvh1750Parser)
    nmea = registry.create("octans-nmea", {"product": "phins", "cycle_leader": "HDT"})
    assert isinstance(nmea, OctansNmeaParser) and nmea.product == "phins"
    assert isinstance(registry.create("octans-stdbin", {}), OctansStdbinParser)
    assert registry.create("imu-can", {"variant": "fd", "rate_hz": 400}).rate_hz == 400.0


def test_registry_errors_name_the_problem():
    with pytest.raises(KeyError, match="nope"):
        registry.create("nope", {})
    with pytest.raises(ValueError, match="accel_range_g"):
        registry.create("stim300", {"accel_range_g": 7})
    with pytest.raises(ValueError, match="colour"):
        registry.create("stim300", {"colour": 1}, strict=True)
    registry.create("stim300", {"colour": 1})   # non-strict ignores it


def run(capsys, argv):
    code = decode.main(argv)
    out, err = capsys.readouterr()
    return code, [json.loads(line) for line in out.splitlines()], err


def test_decode_nmea_file(capsys):
    code, lines, _ = run(capsys, ["--driver", "octans-nmea", "--product", "phins",
                                  str(DATA / "nmea/mixed-with-bad.nmea")])
    assert code == 0
    *samples, summary = lines
    assert summary["type"] == "summary" and summary["counters"]["checksum_errors"] == 2
    assert len(samples) == summary["counters"]["samples"] == 3
    assert all(s["type"] == "attitude" for s in samples)
    assert samples[0]["t_sensor"] is None


def test_decode_kvh_and_stdbin(capsys):
    code, lines, _ = run(capsys, ["--driver", "kvh1750", str(DATA / "kvh1750/basic.bin")])
    assert code == 0 and lines[0]["counter"] == 104 and lines[0]["type"] == "imu"
    code, lines, _ = run(capsys, ["--driver", "octans-stdbin",
                                  str(DATA / "ixblue-stdbin/log_STDBIN_V3.log")])
    assert code == 0 and len(lines) == 18 and lines[-1]["counters"]["frames"] == 17


def test_decode_garbage_exit_0_and_no_nan(capsys, tmp_path):
    nan_frame = Kvh1750Encoder().encode((math.nan, 0, 0), (0, 0, 0), 1)
    path = tmp_path / "junk.bin"
    path.write_bytes(b"\x00\xff" * 500 + nan_frame + bytes(range(256)))
    for driver in registry.DRIVERS:
        code, lines, _ = run(capsys, ["--driver", driver, str(path)])
        assert code == 0 and lines[-1]["type"] == "summary", driver
        assert lines[-1]["counters"]["bytes"] in (0, path.stat().st_size)


def test_decode_stdin(capsys, monkeypatch):
    import io
    import sys
    data = Stim300Encoder(datagram=0x93).encode_batch([[0, 0, 0]] * 5, [[0, 0, 0]] * 5)

    class Stdin:
        buffer = io.BytesIO(data)
    monkeypatch.setattr(sys, "stdin", Stdin)
    code, lines, _ = run(capsys, ["--driver", "stim300", "-"])
    assert code == 0 and len(lines) == 6 and lines[0]["dtheta_s"] == [0.0, 0.0, 0.0]


def test_decode_candump_log(capsys, tmp_path):
    path = tmp_path / "imu.log"
    enc = ImuCanEncoder(variant="classic")
    with can.Logger(str(path)) as log:
        for k in range(4):
            for msg in enc.encode_messages((1e-6, 0, 0), (0, 0, 0.049), k, timestamp=100 + k):
                msg.channel = "can0"
                log(msg)
    with open(path, "a") as f:
        f.write("this is not a candump line\n")
    code, lines, _ = run(capsys, ["--driver", "imu-can", str(path)])
    assert code == 0
    *samples, summary = lines
    assert [s["counter"] for s in samples] == [0, 1, 2, 3]
    assert summary["counters"]["bad_log_lines"] == 1


@pytest.mark.parametrize("argv, word", [
    (["--driver", "nope", "x"], "--driver"),
    (["x"], "--driver"),
    (["--driver", "stim300", "/no/such/file"], "FILE"),
    (["--driver", "stim300", "--datagram", "0x11", "-"], "datagram"),
    (["--driver", "stim300", "--accel-range-g", "7", "-"], "accel-range-g"),
])
def test_decode_usage_errors(capsys, argv, word):
    code, lines, err = run(capsys, argv)
    assert code == 2 and lines == []
    assert len(err.strip().splitlines()) == 1 and word in err and "Traceback" not in err


def test_decode_damaged_blf_keeps_what_was_read(capsys, tmp_path):
    path = tmp_path / "imu.blf"
    enc = ImuCanEncoder(variant="classic")
    with can.Logger(str(path)) as log:
        for k in range(50):
            for msg in enc.encode_messages((1e-6, 0, 0), (0, 0, 0.049), k, timestamp=100 + k):
                log(msg)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] + b"\xff" * 64)
    code, lines, _ = run(capsys, ["--driver", "imu-can", str(path)])
    assert code == 0 and lines[-1]["type"] == "summary"
    assert lines[-1]["counters"]["samples"] == len(lines) - 1 > 0

"""Shared fixtures for the capture tests: a configuration and a set of records of every kind."""

import random

import pytest

CONFIG_TOML = """\
# a comment the capture must keep verbatim
[site]
latitude_deg = 85.0
longitude_deg = 10.0
altitude_m = 0.0

[devices.imu]
role = "imu"
driver = "stim300"
transport = "serial"
port = "/dev/ttyUSB0"
baudrate = 921600
rate_hz = 200

[devices.octans]
role = "attitude_reference"
driver = "octans-nmea"
transport = "serial"
port = "/dev/ttyUSB1"

[devices.canimu]
role = "imu"
driver = "imu-can"
transport = "can"
port = "can0"

[devices.spare]
role = "imu"
driver = "kvh1750"
transport = "serial"
port = "/dev/ttyUSB2"
"""

T0 = 1_765_640_000_000_000_000  # an epoch time in 2025, ns


@pytest.fixture
def config_toml():
    return CONFIG_TOML


def can_frame_kwargs(rng: random.Random, i: int) -> dict:
    """Arguments of CaptureWriter.add_can covering every flag combination in turn."""
    flags = i % 32
    ext, remote, error, fd, brs = (bool(flags & (1 << b)) for b in range(5))
    if remote:
        fd = brs = False  # CAN FD has no remote frames
        return dict(arbitration_id=rng.getrandbits(29 if ext else 11), data=b"",
                    extended=ext, remote=True, error=error, dlc=rng.randrange(9))
    size = rng.choice([0, 1, 8, 12, 32, 64]) if fd else rng.randrange(9)
    brs = brs and fd
    return dict(arbitration_id=rng.getrandbits(29 if ext else 11), data=rng.randbytes(size),
                extended=ext, remote=False, error=error, fd=fd, brs=brs)


@pytest.fixture
def mixed_records():
    """(kind, args) in a shuffled-time order: serial reads of 1..300 bytes on two devices,
    CAN frames with every flag combination. Neighbours are often out of time order."""
    rng = random.Random(4)
    items = []
    for i in range(600):
        t = T0 + i * 1_000_000 + rng.randrange(-1_500_000, 1_500_000)
        if i % 3 == 0:
            items.append(("can", dict(device="canimu", driver="imu-can", log_time_ns=t,
                                      **can_frame_kwargs(rng, i // 3))))
        else:
            device = "imu" if i % 3 == 1 else "octans"
            driver = "stim300" if device == "imu" else "octans-nmea"
            items.append(("serial", dict(device=device, driver=driver,
                                         data=rng.randbytes(rng.randrange(1, 301)),
                                         log_time_ns=t)))
    return items

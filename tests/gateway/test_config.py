"""Configuration validation: fixed keys, extensions, one-line errors naming the key."""
import pytest

from gateway.config import ConfigError, load_config, parse_config_text

GOOD = """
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
latency_s = 0.0
mounting_deg = [0.0, 0.0, 0.0]
output = "increment"
accel_range_g = 10
datagram = 0x93

[devices.octans]
role = "attitude_reference"
driver = "octans-nmea"
transport = "serial"
port = "/dev/ttyUSB1"
baudrate = 115200
rate_hz = 10
latency_s = 0.010
mounting_deg = [0.0, 0.0, 0.0]

[align]
method = "polar"
coarse_s = 120
fine_s = 480

[zenoh]
prefix = "uuv/uuv1"

[record]
path = ""
"""


def test_interfaces_example_parses_with_defaults():
    cfg = parse_config_text(GOOD)
    assert cfg.site.latitude_deg == 85.0
    assert cfg.imu.name == "imu" and cfg.imu.datagram == 0x93 and cfg.imu.baudrate == 921600
    assert cfg.reference.name == "octans" and cfg.reference.latency_s == 0.010
    assert cfg.reference.output is None           # stim300-only keys stay unset elsewhere
    assert cfg.zenoh.mode == "peer" and cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh.multicast_scouting is False and cfg.zenoh.gossip_scouting is False
    assert cfg.publish.state_rate_hz == 10.0
    assert cfg.imu.stall_s == 0.5 and cfg.reference.stall_s == 0.5
    d = cfg.imu.as_driver_dict()
    assert d["driver"] == "stim300" and d["accel_range_g"] == 10 and d["mounting_deg"] == [0, 0, 0]


def test_stim300_defaults_filled():
    text = GOOD.replace('output = "increment"\n', "").replace("datagram = 0x93\n", "")
    cfg = parse_config_text(text)
    assert cfg.imu.output == "increment" and cfg.imu.datagram == 0x93


@pytest.mark.parametrize("old,new,message", [
    ("baudrate = 921600", 'baudrate = "fast"', 'devices.imu.baudrate: expected an integer, got "fast"'),
    ("rate_hz = 200", "rate_hz = 0", "devices.imu.rate_hz: expected a value > 0.0, got 0.0"),
    ("rate_hz = 200", "rate_hz = 200\ncolour = 3", "devices.imu.colour: unknown key"),
    ('driver = "stim300"', 'driver = "stim3000"', "devices.imu.driver: expected one of"),
    ("accel_range_g = 10", "accel_range_g = 11", "devices.imu.accel_range_g: expected one of 5, 10, 30, 80"),
    ("latitude_deg = 85.0", "latitude_deg = 95.0", "site.latitude_deg: expected a value <= 90.0"),
    ("latitude_deg = 85.0\n", "", "site.latitude_deg: required key is missing"),
    ('method = "polar"', 'method = "magic"', "align.method: expected one of"),
    ('prefix = "uuv/uuv1"', 'prefix = "uuv/*"', "zenoh.prefix:"),
    ('prefix = "uuv/uuv1"', 'prefix = "uuv/uuv1"\nlisten = ["127.0.0.1:7447"]', "zenoh.listen[0]:"),
    ('prefix = "uuv/uuv1"', 'mode = "client"', "zenoh.connect: client mode"),
    ("[record]", "[recorder]", "recorder: unknown key"),
    ("mounting_deg = [0.0, 0.0, 0.0]\noutput", "mounting_deg = [0.0, 0.0]\noutput", "devices.imu.mounting_deg:"),
    ("baudrate = 115200\nrate_hz = 10", "rate_hz = 10", "devices.octans.baudrate: required key is missing"),
    ('role = "attitude_reference"\ndriver = "octans-nmea"', 'role = "imu"\ndriver = "kvh1750"',
     'devices: expected exactly one device with role "imu", got 2'),
])
def test_errors_name_the_key_on_one_line(old, new, message):
    assert old in GOOD
    with pytest.raises(ConfigError) as info:
        parse_config_text(GOOD.replace(old, new, 1))
    text = str(info.value)
    assert text.startswith(message), text
    assert "\n" not in text


def test_role_driver_mismatch_and_transport():
    bad = GOOD.replace('driver = "octans-nmea"\ntransport = "serial"', 'driver = "octans-nmea"\ntransport = "can"')
    with pytest.raises(ConfigError, match=r'^devices\.octans\.transport: driver "octans-nmea" works over'):
        parse_config_text(bad)
    bad = GOOD.replace('driver = "octans-nmea"', 'driver = "stim300"')
    with pytest.raises(ConfigError, match=r"^devices\.octans\.role:"):
        parse_config_text(bad)
    bad = GOOD.replace('port = "/dev/ttyUSB1"\nbaudrate = 115200', 'port = "/dev/ttyUSB1"\nbaudrate = 115200\ndatagram = 1')
    with pytest.raises(ConfigError, match=r"^devices\.octans\.datagram: only for the stim300 driver"):
        parse_config_text(bad)


def test_tcp_port_needs_host_and_port():
    bad = GOOD.replace('transport = "serial"\nport = "/dev/ttyUSB1"\nbaudrate = 115200',
                       'transport = "tcp"\nport = "localhost"')
    with pytest.raises(ConfigError, match=r'^devices\.octans\.port: expected "host:port"'):
        parse_config_text(bad)
    ok = GOOD.replace('transport = "serial"\nport = "/dev/ttyUSB1"\nbaudrate = 115200',
                      'transport = "tcp"\nport = "127.0.0.1:8110"')
    assert parse_config_text(ok).reference.transport == "tcp"


def test_extensions_and_tls():
    text = GOOD + """
[publish]
state_rate_hz = 200
[timesync]
window_s = 30
[zenoh.tls]
root_ca_certificate = "/etc/ca.pem"
"""
    text = text.replace('[zenoh]\nprefix = "uuv/uuv1"', '[zenoh]\nprefix = "/uuv/x/"\nconnect = ["tls/127.0.0.1:7448"]')
    cfg = parse_config_text(text)
    assert cfg.publish.state_rate_hz == 200 and cfg.timesync.window_s == 30
    assert cfg.zenoh.prefix == "uuv/x" and cfg.zenoh.tls.root_ca_certificate == "/etc/ca.pem"
    with pytest.raises(ConfigError, match=r"^zenoh\.tls\.ca: unknown key"):
        parse_config_text(GOOD + "[zenoh.tls]\nca = 1\n")


def test_syntax_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"^TOML syntax:"):
        parse_config_text("[site\n")
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")
    p = tmp_path / "g.toml"
    p.write_text(GOOD)
    assert load_config(p).source_text == GOOD

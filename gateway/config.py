"""Gateway configuration: load a TOML file, check every key, and return typed settings.

The fixed keys are those of ../shared/spec/interfaces.md; the extensions (all optional, with
defaults) are documented in docs/gateway.md. Any problem raises ConfigError with a one-line
message that starts with the dotted key, e.g.
``devices.imu.baudrate: expected an integer, got "fast"``.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

IMU_DRIVERS = ("stim300", "kvh1750", "imu-can")
REFERENCE_DRIVERS = ("octans-nmea", "octans-stdbin")
DRIVERS = IMU_DRIVERS + REFERENCE_DRIVERS
TRANSPORTS_BY_DRIVER = {
    "stim300": ("serial", "tcp", "udp"),
    "kvh1750": ("serial", "tcp", "udp"),
    "imu-can": ("can",),
    "octans-nmea": ("serial", "tcp", "udp"),
    "octans-stdbin": ("serial", "tcp", "udp"),
}
ROLE_BY_DRIVER = {d: "imu" for d in IMU_DRIVERS} | {d: "attitude_reference" for d in REFERENCE_DRIVERS}
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


class ConfigError(ValueError):
    """A configuration problem; str(error) is one line that names the key."""


# ---------------------------------------------------------------- typed settings

@dataclass(frozen=True)
class SiteConfig:
    latitude_deg: float
    longitude_deg: float
    altitude_m: float = 0.0


@dataclass(frozen=True)
class DeviceConfig:
    name: str
    role: str
    driver: str
    transport: str
    port: str
    rate_hz: float
    baudrate: int | None = None
    latency_s: float = 0.0
    mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # stim300 only (None for other drivers)
    output: str | None = None
    accel_range_g: int | None = None
    datagram: int | None = None
    # extensions
    can_interface: str = "socketcan"
    can_bitrate: int = 500000
    publish_every: int = 1
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 10.0
    stall_timeout_s: float | None = None
    driver_options: dict = field(default_factory=dict)

    @property
    def stall_s(self) -> float:
        """Silence after which the link counts as stalled: 5 periods, at least 0.5 s."""
        if self.stall_timeout_s is not None:
            return self.stall_timeout_s
        return max(5.0 / self.rate_hz, 0.5)

    def as_driver_dict(self) -> dict:
        """The device table as the driver factories take it (drivers.registry)."""
        d = {
            "name": self.name, "role": self.role, "driver": self.driver,
            "transport": self.transport, "port": self.port, "rate_hz": self.rate_hz,
            "baudrate": self.baudrate, "latency_s": self.latency_s,
            "mounting_deg": list(self.mounting_deg),
        }
        if self.driver == "stim300":
            d |= {"output": self.output, "accel_range_g": self.accel_range_g,
                  "datagram": self.datagram}
        return d | dict(self.driver_options)


@dataclass(frozen=True)
class AlignConfig:
    method: str = "polar"
    coarse_s: float = 120.0
    fine_s: float = 480.0
    # extensions
    imu_gap_restart_s: float = 0.5      # an IMU outage longer than this restarts the alignment
    reference_timeout_s: float = 2.0    # reference silent this long: health says "stale"
    restart_after_result: bool = False  # True: start a new alignment after each result
    engine_options: dict = field(default_factory=dict)  # extra EngineConfig fields


@dataclass(frozen=True)
class TlsConfig:
    root_ca_certificate: str = ""
    listen_certificate: str = ""
    listen_private_key: str = ""
    connect_certificate: str = ""
    connect_private_key: str = ""
    enable_mtls: bool = False


@dataclass(frozen=True)
class ZenohConfig:
    prefix: str = "uuv/uuv1"
    mode: str = "peer"
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    tls: TlsConfig = field(default_factory=TlsConfig)


@dataclass(frozen=True)
class PublishConfig:
    state_rate_hz: float = 10.0
    health_rate_hz: float = 1.0
    sensors: bool = True


@dataclass(frozen=True)
class TimesyncConfig:
    window_s: float = 20.0
    segment_s: float = 0.5
    jump_threshold_s: float = 0.05


@dataclass(frozen=True)
class PipelineConfig:
    engine_queue: int = 4096
    sensor_queue: int = 1024
    imu_batch: int = 20


@dataclass(frozen=True)
class RecordConfig:
    path: str = ""
    rotate_mb: float = 0.0        # start a new file at this size (MB = 10**6 bytes); 0: never
    rotate_s: float = 0.0         # start a new file this long after the last one opened; 0: never

    @property
    def rotate_bytes(self) -> int | None:
        return round(self.rotate_mb * 1e6) if self.rotate_mb > 0 else None


@dataclass(frozen=True)
class GatewayConfig:
    site: SiteConfig
    devices: dict[str, DeviceConfig]
    align: AlignConfig = field(default_factory=AlignConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    publish: PublishConfig = field(default_factory=PublishConfig)
    timesync: TimesyncConfig = field(default_factory=TimesyncConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    source_text: str = ""

    @property
    def imu(self) -> DeviceConfig:
        return next(d for d in self.devices.values() if d.role == "imu")

    @property
    def reference(self) -> DeviceConfig | None:
        return next((d for d in self.devices.values() if d.role == "attitude_reference"), None)


# ---------------------------------------------------------------- value checks

def _show(value: Any) -> str:
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return repr(value)


def _int(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{key}: expected an integer, got {_show(v)}")
    return v


def _float(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{key}: expected a number, got {_show(v)}")
    return float(v)


def _str(key: str, v: Any) -> str:
    if not isinstance(v, str):
        raise ConfigError(f"{key}: expected a string, got {_show(v)}")
    return v


def _bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{key}: expected true or false, got {_show(v)}")
    return v


def _table(key: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"{key}: expected a table, got {_show(v)}")
    return v


def _str_list(key: str, v: Any) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise ConfigError(f"{key}: expected an array of strings, got {_show(v)}")
    return tuple(v)


def _angles3(key: str, v: Any) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise ConfigError(f"{key}: expected [roll, pitch, heading] in degrees, got {_show(v)}")
    out = tuple(_float(f"{key}[{i}]", x) for i, x in enumerate(v))
    for i, a in enumerate(out):
        if not -360.0 <= a <= 360.0:
            raise ConfigError(f"{key}[{i}]: expected an angle in [-360, 360] degrees, got {a}")
    return out  # type: ignore[return-value]


def _choice(options: tuple) -> Callable[[str, Any], Any]:
    def check(key: str, v: Any) -> Any:
        if v not in options or isinstance(v, bool):
            shown = ", ".join(_show(o) for o in options)
            raise ConfigError(f"{key}: expected one of {shown}, got {_show(v)}")
        return v
    return check


def _range(conv: Callable, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False) -> Callable[[str, Any], Any]:
    def check(key: str, v: Any) -> Any:
        x = conv(key, v)
        if lo is not None and (x < lo or (lo_open and x == lo)):
            op = ">" if lo_open else ">="
            raise ConfigError(f"{key}: expected a value {op} {lo}, got {x}")
        if hi is not None and x > hi:
            raise ConfigError(f"{key}: expected a value <= {hi}, got {x}")
        return x
    return check


_REQUIRED = object()


def _section(key: str, raw: Any, spec: dict[str, tuple[Callable, Any]]) -> dict:
    """Check one table against spec {name: (check, default or _REQUIRED)}; unknown keys fail."""
    table = _table(key, raw)
    for name in table:
        if name not in spec:
            raise ConfigError(f"{key}.{name}: unknown key")
    out = {}
    for name, (check, default) in spec.items():
        if name in table:
            out[name] = check(f"{key}.{name}", table[name])
        elif default is _REQUIRED:
            raise ConfigError(f"{key}.{name}: required key is missing")
        else:
            out[name] = default
    return out


# ---------------------------------------------------------------- sections

_SITE = {
    "latitude_deg": (_range(_float, -90.0, 90.0), _REQUIRED),
    "longitude_deg": (_range(_float, -180.0, 360.0), _REQUIRED),
    "altitude_m": (_range(_float, -12000.0, 10000.0), 0.0),
}

_DEVICE = {
    "role": (_choice(("imu", "attitude_reference")), _REQUIRED),
    "driver": (_choice(DRIVERS), _REQUIRED),
    "transport": (_choice(("serial", "can", "udp", "tcp")), _REQUIRED),
    "port": (_str, _REQUIRED),
    "baudrate": (_range(_int, 1200, 20_000_000), None),
    "rate_hz": (_range(_float, 0.0, 100_000.0, lo_open=True), _REQUIRED),
    "latency_s": (_range(_float, -1.0, 10.0), 0.0),
    "mounting_deg": (_angles3, (0.0, 0.0, 0.0)),
    "output": (_choice(("increment", "rate")), None),
    "accel_range_g": (_choice((5, 10, 30, 80)), None),
    "datagram": (_range(_int, 0, 255), None),
    "can_interface": (_choice(("socketcan", "virtual", "slcan")), "socketcan"),
    "can_bitrate": (_range(_int, 10_000, 8_000_000), 500000),
    "publish_every": (_range(_int, 0), 1),
    "reconnect_min_s": (_range(_float, 0.01, 60.0), 0.5),
    "reconnect_max_s": (_range(_float, 0.01, 3600.0), 10.0),
    "stall_timeout_s": (_range(_float, 0.0, 3600.0, lo_open=True), None),
    "driver_options": (_table, {}),
}
_STIM300_ONLY = ("output", "accel_range_g", "datagram")
_STIM300_DEFAULTS = {"output": "increment", "accel_range_g": 10, "datagram": 0x93}


def _device(name: str, raw: Any) -> DeviceConfig:
    key = f"devices.{name}"
    v = _section(key, raw, _DEVICE)
    driver = v["driver"]
    if v["role"] != ROLE_BY_DRIVER[driver]:
        raise ConfigError(f'{key}.role: driver "{driver}" is an {ROLE_BY_DRIVER[driver]} '
                          f'driver, got role "{v["role"]}"')
    if v["transport"] not in TRANSPORTS_BY_DRIVER[driver]:
        allowed = ", ".join(f'"{t}"' for t in TRANSPORTS_BY_DRIVER[driver])
        raise ConfigError(f'{key}.transport: driver "{driver}" works over {allowed}, '
                          f'got "{v["transport"]}"')
    if v["transport"] == "serial" and v["baudrate"] is None:
        raise ConfigError(f"{key}.baudrate: required key is missing (serial transport)")
    if v["transport"] != "serial" and v["baudrate"] is not None:
        raise ConfigError(f"{key}.baudrate: only for the serial transport")
    if v["transport"] in ("udp", "tcp"):
        _host_port(f"{key}.port", v["port"])
    if not v["port"]:
        raise ConfigError(f"{key}.port: must not be empty")
    for k in _STIM300_ONLY:
        if driver == "stim300":
            v[k] = _STIM300_DEFAULTS[k] if v[k] is None else v[k]
        elif v[k] is not None:
            raise ConfigError(f"{key}.{k}: only for the stim300 driver")
    if v["reconnect_max_s"] < v["reconnect_min_s"]:
        raise ConfigError(f"{key}.reconnect_max_s: must be >= reconnect_min_s")
    v["driver_options"] = dict(v["driver_options"])
    return DeviceConfig(name=name, **v)


def _host_port(key: str, text: str) -> tuple[str, int]:
    """"host:port" for the udp/tcp transports."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f'{key}: expected "host:port" for udp/tcp, got "{text}"')
    return host.strip("[]"), int(port)


def host_port(text: str) -> tuple[str, int]:
    """Split a validated udp/tcp ``port`` value."""
    return _host_port("port", text)


def _devices(raw: Any) -> dict[str, DeviceConfig]:
    table = _table("devices", raw)
    devices = {name: _device(name, t) for name, t in table.items()}
    roles = [d.role for d in devices.values()]
    if roles.count("imu") != 1:
        raise ConfigError(f'devices: expected exactly one device with role "imu", '
                          f'got {roles.count("imu")}')
    if roles.count("attitude_reference") > 1:
        raise ConfigError('devices: expected at most one device with role "attitude_reference", '
                          f'got {roles.count("attitude_reference")}')
    for name in devices:
        if not name or "/" in name or any(c in name for c in "*$?#"):
            raise ConfigError(f"devices.{name}: a device name must be usable in a Zenoh key")
    return devices


_ALIGN = {
    "method": (_choice(("polar", "conventional", "transversal")), "polar"),
    "coarse_s": (_range(_float, 1.0, 86400.0), 120.0),
    "fine_s": (_range(_float, 0.0, 86400.0), 480.0),
    "imu_gap_restart_s": (_range(_float, 0.0, 3600.0, lo_open=True), 0.5),
    "reference_timeout_s": (_range(_float, 0.0, 3600.0, lo_open=True), 2.0),
    "restart_after_result": (_bool, False),
    "engine_options": (_table, {}),
}

_TLS = {
    "root_ca_certificate": (_str, ""),
    "listen_certificate": (_str, ""),
    "listen_private_key": (_str, ""),
    "connect_certificate": (_str, ""),
    "connect_private_key": (_str, ""),
    "enable_mtls": (_bool, False),
}

_ZENOH = {
    "prefix": (_str, "uuv/uuv1"),
    "mode": (_choice(("peer", "client", "router")), "peer"),
    "listen": (_str_list, (DEFAULT_LISTEN,)),
    "connect": (_str_list, ()),
    "multicast_scouting": (_bool, False),
    "gossip_scouting": (_bool, False),
    "tls": (lambda k, v: TlsConfig(**_section(k, v, _TLS)), TlsConfig()),
}

_PUBLISH = {
    "state_rate_hz": (_range(_float, 0.0, 10_000.0, lo_open=True), 10.0),
    "health_rate_hz": (_range(_float, 0.0, 100.0, lo_open=True), 1.0),
    "sensors": (_bool, True),
}

_TIMESYNC = {
    "window_s": (_range(_float, 1.0, 3600.0), 20.0),
    "segment_s": (_range(_float, 0.01, 60.0), 0.5),
    "jump_threshold_s": (_range(_float, 0.001, 60.0), 0.05),
}

_PIPELINE = {
    "engine_queue": (_range(_int, 16, 10_000_000), 4096),
    "sensor_queue": (_range(_int, 1, 10_000_000), 1024),
    "imu_batch": (_range(_int, 1, 100_000), 20),
}

_RECORD = {"path": (_str, ""),
           "rotate_mb": (_range(_float, 0.0, 1e6), 0.0),
           "rotate_s": (_range(_float, 0.0, 1e7), 0.0)}


def _zenoh(raw: Any) -> ZenohConfig:
    v = _section("zenoh", raw, _ZENOH)
    prefix = v["prefix"].strip("/")
    if not prefix or any(c in prefix for c in "*$?#") or "//" in prefix:
        raise ConfigError(f'zenoh.prefix: expected a key such as "uuv/uuv1", got "{v["prefix"]}"')
    v["prefix"] = prefix
    for k in ("listen", "connect"):
        for i, ep in enumerate(v[k]):
            proto, sep, rest = ep.partition("/")
            if not sep or not rest or proto not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws"):
                raise ConfigError(f'zenoh.{k}[{i}]: expected an endpoint such as '
                                  f'"tcp/127.0.0.1:7447", got "{ep}"')
    if v["mode"] == "client" and not v["connect"]:
        raise ConfigError("zenoh.connect: client mode needs at least one endpoint")
    return ZenohConfig(**v)


_TOP = ("site", "devices", "align", "zenoh", "publish", "timesync", "pipeline", "record")


def parse_config(data: dict, source_text: str = "") -> GatewayConfig:
    """Validate a parsed TOML document and build the settings."""
    for name in data:
        if name not in _TOP:
            raise ConfigError(f"{name}: unknown key")
    if "site" not in data:
        raise ConfigError("site: required table is missing")
    if "devices" not in data:
        raise ConfigError("devices: required table is missing")
    return GatewayConfig(
        site=SiteConfig(**_section("site", data["site"], _SITE)),
        devices=_devices(data["devices"]),
        align=AlignConfig(**_section("align", data.get("align", {}), _ALIGN)),
        zenoh=_zenoh(data.get("zenoh", {})),
        publish=PublishConfig(**_section("publish", data.get("publish", {}), _PUBLISH)),
        timesync=TimesyncConfig(**_section("timesync", data.get("timesync", {}), _TIMESYNC)),
        pipeline=PipelineConfig(**_section("pipeline", data.get("pipeline", {}), _PIPELINE)),
        record=RecordConfig(**_section("record", data.get("record", {}), _RECORD)),
        source_text=source_text,
    )


def parse_config_text(text: str) -> GatewayConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"TOML syntax: {exc}") from None
    return parse_config(data, text)


def load_config(path: str | Path) -> GatewayConfig:
    """Read and validate a configuration file."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the configuration ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    return parse_config_text(text)

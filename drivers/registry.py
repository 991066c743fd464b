"""Driver registry: maps the driver names of interfaces.md to parser factories.

Every factory takes the device's configuration table (a dict with the keys of
../shared/spec/interfaces.md, "Configuration: TOML") and returns a parser with
``feed(data: bytes) -> list[sample]``, ``flush()`` and ``counters``. Keys common to every device
(role, driver, transport, port, baudrate, latency_s, mounting_deg) are ignored here; the
driver-specific keys are listed in ``DRIVERS[name].keys``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from .imu_can import ImuCanParser
    from .kvh1750 import Kvh1750Parser
    from .octans_nmea import OctansNmeaParser
    from .octans_stdbin import OctansStdbinParser
    from .stim300 import Stim300Parser

# Each factory imports its driver when a parser is made: imu-can brings cantools and python-can,
# ~60 ms of start-up that a gateway or replay without a CAN device should not pay.

COMMON_DEVICE_KEYS = frozenset({"role", "driver", "transport", "port", "baudrate", "rate_hz",
                                "latency_s", "mounting_deg", "name", "channel", "interface",
                                "bitrate", "fd"})


@dataclass(frozen=True)
class Driver:
    """One registered driver."""

    name: str
    role: str                      # "imu" or "attitude_reference"
    input: str                     # "bytes" (serial/UDP/TCP stream) or "can" (CAN messages)
    keys: frozenset[str]           # driver-specific configuration keys
    make: Callable[[dict], object]


def _int(value) -> int:
    # TOML gives ints; a string such as "0x93" from a command line is accepted too.
    return int(value, 0) if isinstance(value, str) else int(value)


def _stim300(cfg: dict) -> Stim300Parser:
    from .stim300 import Stim300Parser
    return Stim300Parser(rate_hz=float(cfg.get("rate_hz", 2000.0)),
                         output=cfg.get("output", "increment"),
                         accel_range_g=_int(cfg.get("accel_range_g", 10)),
                         datagram=_int(cfg.get("datagram", 0x93)),
                         crlf=bool(cfg.get("crlf", False)))


def _kvh1750(cfg: dict) -> Kvh1750Parser:
    from .kvh1750 import Kvh1750Parser
    return Kvh1750Parser(rate_hz=float(cfg.get("rate_hz", 1000.0)),
                         output=cfg.get("output", "increment"),
                         temperature_unit=cfg.get("temperature_unit", "C"))


def _imu_can(cfg: dict) -> ImuCanParser:
    from .imu_can import ImuCanParser
    return ImuCanParser(rate_hz=float(cfg.get("rate_hz", 200.0)), dbc=cfg.get("dbc") or None,
                        variant=cfg.get("variant", "classic"),
                        signal_map=cfg.get("signal_map"),
                        max_pending=_int(cfg.get("max_pending", 8)))


def _octans_nmea(cfg: dict) -> OctansNmeaParser:
    from .octans_nmea import OctansNmeaParser
    return OctansNmeaParser(product=cfg.get("product", "octans"),
                            cycle_leader=cfg.get("cycle_leader") or None,
                            max_line=_int(cfg.get("max_line", 200)))


def _octans_stdbin(cfg: dict) -> OctansStdbinParser:
    from .octans_stdbin import OctansStdbinParser
    return OctansStdbinParser(product=cfg.get("product", "phins"))


DRIVERS: dict[str, Driver] = {d.name: d for d in (
    Driver("stim300", "imu", "bytes",
           frozenset({"output", "accel_range_g", "datagram", "crlf"}), _stim300),
    Driver("kvh1750", "imu", "bytes", frozenset({"output", "temperature_unit"}), _kvh1750),
    Driver("imu-can", "imu", "can",
           frozenset({"dbc", "variant", "signal_map", "max_pending"}), _imu_can),
    Driver("octans-nmea", "attitude_reference", "bytes",
           frozenset({"product", "cycle_leader", "max_line"}), _octans_nmea),
    Driver("octans-stdbin", "attitude_reference", "bytes", frozenset({"product"}),
           _octans_stdbin),
)}


def create(name: str, config: dict | None = None, strict: bool = False):
    """A parser for driver ``name`` configured by ``config``.

    Raises KeyError for an unknown driver name and ValueError for a bad value (the message names
    the key); with ``strict``, also for a key that is neither common nor the driver's own.
    """
    if name not in DRIVERS:
        raise KeyError(f"unknown driver {name!r}; known: {', '.join(DRIVERS)}")
    driver = DRIVERS[name]
    cfg = dict(config or {})
    if strict:
        unknown = set(cfg) - COMMON_DEVICE_KEYS - driver.keys
        if unknown:
            raise ValueError(f"unknown key(s) for driver {name}: {', '.join(sorted(unknown))}")
    return driver.make(cfg)

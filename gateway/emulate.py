"""`polar-gateway emulate --config FILE`: only the emulated devices, for bench tests.

One drivers.emulators device per configured device, fed by align.simulator at the configured
site, looping until SIGTERM/SIGINT. Serial devices get a real pty (the path is printed; point a
gateway's `port` at it); CAN devices open the configured python-can interface and channel
(socketcan or slcan on a bench; `virtual` only reaches this process).
"""
from __future__ import annotations

import signal
import sys
import threading

LOOP_S = 600.0    # the simulated stretch each emulator repeats


def _sources(cfg, seed: int):
    from align.simulator import Scenario, Simulator
    from drivers.emulators import AttitudeArraySource, ImuArraySource
    sim = Simulator(Scenario(lat_deg=cfg.site.latitude_deg, lon_deg=cfg.site.longitude_deg), seed)
    return (ImuArraySource.from_imu(sim.imu(0.0, LOOP_S)),
            AttitudeArraySource.from_reference(sim.reference(0.0, LOOP_S), "t_valid"))


def build(cfg, seed: int = 1, speed: float = 1.0) -> list[tuple[str, object]]:
    """(device name, emulator) for every device of the configuration, not started."""
    from drivers.emulators import CanEmulator, PtyEmulator
    imu_src, ref_src = _sources(cfg, seed)
    out = []
    for name, dev in cfg.devices.items():
        src = imu_src if dev.role == "imu" else ref_src
        # latency_s in the configuration is what the gateway adds; the device reports none
        opts = {k: v for k, v in dev.as_driver_dict().items() if k != "latency_s"}
        if dev.transport == "can":
            emu = CanEmulator(src, dev.rate_hz, opts, speed=speed, loop=True,
                              channel=dev.port, interface=dev.can_interface)
        elif dev.transport == "serial":
            if dev.driver == "octans-nmea":
                opts.setdefault("protocol", "octans_std1")
            emu = PtyEmulator(dev.driver, src, dev.rate_hz, opts, speed=speed, loop=True)
        else:
            raise ValueError(f"devices.{name}.transport: emulate serves serial and CAN devices, "
                             f"not {dev.transport}")
        out.append((name, emu))
    return out


def main(args) -> int:
    from gateway.config import ConfigError, load_config
    cfg = load_config(args.config)
    try:
        emus = build(cfg)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    started = []
    try:
        for name, emu in emus:
            try:
                emu.start()
            except Exception as exc:   # e.g. no socketcan on this machine
                print(f"polar-gateway: emulate: devices.{name}: cannot open ({exc})", file=sys.stderr)
                return 1
            started.append(emu)
            where = emu.port if hasattr(emu, "port") else f"{emu.interface}:{emu.channel}"
            print(f"{name}\t{cfg.devices[name].driver}\t{where}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        for emu in started:
            emu.stop()
    return 0

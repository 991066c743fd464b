"""`polar-gateway record --config FILE --out FILE.mcap`: capture only, for field data collection.

Every configured device's link (gateway.transports, the same reconnecting DeviceTask as `run`)
hands each read straight to a gateway.capture.CaptureWriter: no parser, no engine, no Zenoh, so
the recorder costs the reads plus one enqueue per read, and a driver or engine problem cannot
lose data. The capture is what `run` with `[record] path` writes minus the `out/` channels, and
`replay` reads it. Rotation comes from `[record] rotate_mb` / `rotate_s`.

SIGTERM or SIGINT (or `--duration`) stops the links, then closes the writer, so the file ends
with its summary and footer. Exit 0 on a clean stop, 2 on a configuration error, 1 when the
writer failed (e.g. a full disk; the records before the failure stay readable). Everything
that can raise a configuration error (parsers, engine, the device links) is built before the
writer creates the output, so exit 2 leaves no file.
"""
from __future__ import annotations

import asyncio
import json
import signal
import sys
import time

from gateway.config import ConfigError, load_config


class Recorder:
    """The links of a configuration feeding one CaptureWriter.

    The device tasks are built first, without a writer: building one checks the device's link
    configuration (e.g. CAN FD on slcan raises ConfigError), so a configuration error is known
    before the writer creates the output file. ``attach(writer)`` then connects the links to it
    (``writer`` given to the constructor does both at once)."""

    def __init__(self, cfg, writer=None, openers: dict | None = None):
        from gateway.transports import DeviceTask
        self.cfg, self.writer = cfg, None
        self.tasks = {name: DeviceTask(dev, self._unattached, opener=(openers or {}).get(name))
                      for name, dev in cfg.devices.items()}
        if writer is not None:
            self.attach(writer)

    @staticmethod
    def _unattached(data: bytes, arrival_ns: int) -> None:
        raise RuntimeError("Recorder: no writer attached")

    def attach(self, writer) -> None:
        self.writer = writer
        for name, dev in self.cfg.devices.items():
            self.tasks[name].on_data = (self._can_handler(dev) if dev.transport == "can"
                                        else self._serial_handler(dev))

    def _serial_handler(self, dev):
        add, name, driver = self.writer.add_serial, dev.name, dev.driver
        return lambda data, arrival_ns: add(name, driver, data, arrival_ns)

    def _can_handler(self, dev):
        from gateway.transports import parse_can_records
        add, name, driver = self.writer.add_can, dev.name, dev.driver

        def on_data(data: bytes, arrival_ns: int) -> None:
            # the CAN link delivers packed frames (gateway.transports); one record per frame
            for ident, flags, payload in parse_can_records(data):
                add(name, driver, ident, payload, arrival_ns, extended=bool(flags & 1),
                    remote=bool(flags & 2), error=bool(flags & 4), fd=bool(flags & 8),
                    brs=bool(flags & 16))
        return on_data

    async def run(self, stop: asyncio.Event) -> None:
        if self.writer is None:
            raise RuntimeError("Recorder.run: attach a writer first")
        tasks = [asyncio.create_task(t.run(), name=f"record-{n}") for n, t in self.tasks.items()]
        try:
            await stop.wait()
        finally:
            for t in self.tasks.values():
                t.stop()
            await asyncio.wait(tasks, timeout=3.0)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def summary(self) -> dict:
        return {"devices": {n: {k: t.counters[k] for k in ("reads", "bytes", "connects", "losses")}
                            for n, t in self.tasks.items()},
                "writer": self.writer.stats(), "files": [str(p) for p in self.writer.paths]}


async def _record(cfg, out: str, duration_s: float | None) -> dict:
    from gateway.capture import CaptureWriter
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):       # installed first: an early SIGTERM still
        loop.add_signal_handler(sig, stop.set)        # closes the file cleanly
    if duration_s is not None:
        loop.call_later(duration_s, stop.set)
    # Everything that can raise ConfigError (the device tasks check their links, e.g. CAN FD
    # on slcan) before the writer creates the file: a configuration error leaves no capture.
    rec = Recorder(cfg)
    try:
        writer = CaptureWriter(out, cfg.source_text, rotate_bytes=cfg.record.rotate_bytes,
                               rotate_s=cfg.record.rotate_s or None)
    except OSError as exc:
        raise ConfigError(f"--out: cannot write {out!r} ({exc.strerror})") from None
    rec.attach(writer)
    t0 = time.monotonic()
    try:
        await rec.run(stop)
    finally:
        writer.close()          # re-raises a writer failure: exit 1 through cli.main
    summary = rec.summary()
    summary["seconds"] = round(time.monotonic() - t0, 3)
    return summary


def main(args) -> int:
    from gateway.pipeline import build_parsers, make_engine
    cfg = load_config(args.config)
    build_parsers(cfg), make_engine(cfg)   # checked as `run` checks them: the capture must replay
    out = args.out or cfg.record.path
    if not out:
        raise ConfigError("--out: no output file (give --out or [record] path)")
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("--duration: expected a value > 0")
    summary = asyncio.run(_record(cfg, out, args.duration))
    print(json.dumps(summary), file=sys.stdout)
    return 0

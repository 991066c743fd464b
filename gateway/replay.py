"""`polar-gateway replay`: captured bytes through the same drivers, timesync and engine.

The records of a capture (gateway.capture, interfaces.md "Capture file") are handed to the same
DeviceRunner code as live reads, with their recorded arrival times, so timestamps, engine input
and results are those the gateway computed (or would have computed) live. The pipeline runs in
replay mode: synchronous, no queue to drop from, states at `state_rate_hz` of *data* time.

Outputs: `--output FILE.jsonl` gets every publication as {"key": ..., "payload": ...} in
publication order; with `--zenoh` the same messages are also published on the session of the
configuration's [zenoh] table (`--prefix` replaces its key prefix, so replays do not mix with a
live gateway). `--speed 1|N|max` paces the records (max: as fast as possible).

Determinism: every time in every payload comes from the data (the records' log_time), never
from the wall clock, so two replays at `--speed max` write byte-identical JSONL. A capture cut
short (crash, power cut) replays up to the cut; the summary says `"truncated": true`.
"""
from __future__ import annotations

import gc
import json
import sys
import time
from pathlib import Path

from gateway.config import ConfigError, load_config, parse_config_text
from gateway.replay_blocks import BlockReplay, arrays_from_records
from gateway.zenoh_io import dumps


class JsonlSink:
    """Stands in for ZenohIO: every publication becomes one JSONL line (and optionally a put)."""

    KINDS = {"state": ("align/state", "publish_state"), "result": ("align/result", "publish_result"),
             "health": ("health", "publish_health")}

    def __init__(self, prefix: str, out=None, zio=None):
        self.prefix, self.out, self.zio = prefix, out, zio
        self.counters = {"state": 0, "result": 0, "sensors": 0, "health": 0}

    @property
    def wants_payloads(self) -> bool:
        """False when nothing reads the publications (no --output, no --zenoh): only counted."""
        return self.out is not None or self.zio is not None

    def line(self, key: str, payload: dict) -> str:
        return '{"key":%s,"payload":%s}\n' % (json.dumps(f"{self.prefix}/{key}"), dumps(payload).decode())

    def write(self, kind: str, payload: dict, device: str | None = None, schema: str | None = None,
              text: str | None = None) -> None:
        """Hand one publication on (already counted): the JSONL line (``text`` if it was made
        already) and the Zenoh put."""
        if self.out is not None:
            key = f"sensors/{device}" if kind == "sensors" else self.KINDS[kind][0]
            self.out.write(text if text is not None else self.line(key, payload))
        if self.zio:
            if kind == "sensors":
                self.zio.publish_sample(device, payload, schema)
            else:
                getattr(self.zio, self.KINDS[kind][1])(payload)

    def publish_state(self, payload: dict) -> None:
        self.counters["state"] += 1
        self.write("state", payload)

    def publish_result(self, payload: dict) -> None:
        self.counters["result"] += 1
        self.write("result", payload)

    def publish_health(self, payload: dict) -> None:
        self.counters["health"] += 1
        self.write("health", payload)

    def publish_sample(self, device: str, payload: dict, schema: str) -> None:
        self.counters["sensors"] += 1
        self.write("sensors", payload, device, schema)

    def set_status(self, payload: dict) -> None:
        if self.zio:
            self.zio.set_status(payload)


def _speed(text: str) -> float | None:
    if text == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if value <= 0:
        raise ConfigError(f'--speed: expected 1, N > 0 or "max", got "{text}"')
    return value


def _records(path: Path, cfg_path: str | None):
    """(config, record iterator, truncated(), array pieces) of a capture or a python-can log;
    the pieces (gateway.capture.RawArrays, one per file, read when taken) are what the block
    replay reads instead of the iterator."""
    from gateway import capture
    if path.suffix.lower() in capture.CAN_LOG_SUFFIXES:
        if not cfg_path:
            raise ConfigError("--config: required to replay a CAN log (it names the devices)")
        cfg = load_config(cfg_path)
        can_devs = [d for d in cfg.devices.values() if d.transport == "can"]
        if len(can_devs) != 1:
            raise ConfigError("--config: a CAN log replay needs exactly one CAN device")
        records = capture.read_can_log(path, can_devs[0].name, can_devs[0].driver)
        return cfg, records, lambda: False, _lazy(lambda: arrays_from_records(records, capture.pack_can))
    # a rotated recording (run.mcap -> run.0000.mcap, run.0001.mcap, ...) replays as one stream
    pieces = [path] if path.exists() else capture.rotated_paths(path)
    if not pieces:
        raise ConfigError(f"{path}: no such capture (nor rotated pieces of it)")
    caps = []
    for piece in pieces:
        try:
            caps.append(capture.read_capture(piece))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{piece}: not a readable capture ({exc})") from None
    if cfg_path:
        cfg = load_config(cfg_path)
    elif caps[0].config_toml:
        cfg = parse_config_text(caps[0].config_toml)
    else:
        raise ConfigError(f"{path}: the capture holds no configuration; give --config")
    records = (rec for cap in caps for rec in cap.records())
    # truncation is known once the records have been read (the streaming fallback finds the cut)
    return cfg, records, lambda: any(cap.truncated for cap in caps), (cap.record_arrays() for cap in caps)


def _lazy(make):
    """One piece, made only if the block replay asks for it (a paced replay reads the record
    iterator itself, and both cannot consume it)."""
    yield make()


def replay(path: str, cfg_path: str | None = None, speed: float | None = None, out=None,
           zenoh_session: bool = False, prefix: str | None = None, paced_only: bool = False) -> dict:
    """Run a capture through the pipeline; returns a summary (last state, result, counters,
    truncation and, when paced, the lateness of the replayed reads). At speed max the records
    go in blocks (gateway.replay_blocks) unless ``paced_only``: then record by record, as a
    paced replay (the reference the block replay is tested against)."""
    import dataclasses

    from gateway import capture
    from gateway.pipeline import Pipeline, build_parsers, make_engine
    cfg, records, truncated, arrays = _records(Path(path), cfg_path)
    if prefix:
        cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, prefix=prefix.strip("/")))
    parsers, engine = build_parsers(cfg), make_engine(cfg)
    data_time = {"s": 0.0}
    zio = None
    if zenoh_session:
        from gateway.zenoh_io import ZenohIO
        zio = ZenohIO(cfg.zenoh).open()
    try:
        sink = JsonlSink(cfg.zenoh.prefix, out, zio)
        pipe = Pipeline(cfg, sink, engine, parsers, replay_clock=lambda: data_time["s"])
        if speed is None and not paced_only and BlockReplay.usable(pipe):
            blocks = BlockReplay(pipe, sink)
            n, lateness = sum(blocks.run(piece, data_time) for piece in arrays), []
        else:
            n, lateness = _play(pipe, records, data_time, speed, capture.pack_can)
        for runner in pipe.devices.values():
            runner.flush()
        engine.flush()
        pipe.worker._emit_state()          # the state after the last sample
        pipe.last_health = pipe.health()
        sink.publish_health(pipe.last_health)
    finally:
        if zio is not None:
            zio.close()
    return {"records": n, "truncated": truncated(), "state": pipe.last_state,
            "result": pipe.results[-1] if pipe.results else None,
            "publications": sink.counters, "engine": dict(engine.counters),
            "lateness_ms": _quantiles(lateness)}


def _quantiles(lateness: list[int]) -> dict | None:
    """p50/p99/max of how late each paced read was handed to its driver, in ms."""
    if not lateness:
        return None
    xs = sorted(lateness)
    q = lambda p: round(xs[min(len(xs) - 1, int(p * len(xs)))] / 1e6, 4)
    return {"n": len(xs), "p50": q(0.5), "p99": q(0.99), "max": round(xs[-1] / 1e6, 4)}


def _prefetched(records, ahead: int = 2_000):
    """The records, read on their own thread up to `ahead` in advance: a paced replay must not
    stop for the tens of milliseconds that decompressing and ordering one MCAP chunk takes
    (that was the 60-95 ms worst lateness of --speed 1 before). `ahead` = 10 s at 200 Hz, far
    more than one chunk takes to read."""
    import queue
    import threading
    q: queue.Queue = queue.Queue(maxsize=ahead)
    end = object()
    failure: list[BaseException] = []

    def read() -> None:
        try:
            for rec in records:
                q.put(rec)
        except BaseException as exc:   # handed to the consumer, raised there
            failure.append(exc)
        finally:
            q.put(end)
    threading.Thread(target=read, name="replay-reader", daemon=True).start()
    # the reader holds the GIL in switch-interval slices: keep them short, as live (pipeline)
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    try:
        while (rec := q.get()) is not end:
            yield rec
    finally:
        sys.setswitchinterval(old)
    if failure:
        raise failure[0]


def _play(pipe, records, data_time: dict, speed: float | None, pack_can) -> int:
    if speed is not None:
        records = _prefetched(records)
        # a full garbage collection walks every object of the process (tens of ms here): the
        # ones that exist before playback (modules, engine, parsers) are frozen out of it
        gc.freeze()
    health_period = 1.0 / pipe.cfg.publish.health_rate_hz
    next_health = None
    t_first = wall0 = None
    n = 0
    lateness: list[int] = []
    for rec in records:
        runner = pipe.devices.get(rec.device)
        if runner is None:
            continue                        # a channel the configuration does not use
        if t_first is None:
            t_first, wall0 = rec.log_time_ns, time.monotonic_ns()
            next_health = rec.log_time_ns / 1e9 + health_period
            pipe._started_mono = rec.log_time_ns / 1e9   # uptime on the data timeline
        data_time["s"] = rec.log_time_ns / 1e9
        if speed is not None:
            due = wall0 + round((rec.log_time_ns - t_first) / speed)
            _sleep_until(due)
            lateness.append(time.monotonic_ns() - due)
        data = rec.payload if rec.kind == "serial" else pack_can(rec.payload)
        runner.on_data(data, rec.log_time_ns)
        pipe.worker.maybe_emit_state()
        if data_time["s"] >= next_health:
            next_health += health_period
            pipe.last_health = pipe.health()
            pipe.zio.publish_health(pipe.last_health)
        n += 1
    return n, lateness


def _sleep_until(due_ns: int) -> None:
    """time.sleep overshoots by ~0.1 ms on Linux: sleep short of the target, then spin the
    last 0.3 ms, so a paced read is handed on within tens of microseconds of its time."""
    left = due_ns - time.monotonic_ns()
    if left > 300_000:
        time.sleep((left - 300_000) / 1e9)
    while time.monotonic_ns() < due_ns:
        pass


def main(args) -> int:
    speed = _speed(args.speed)
    out = open(args.output, "w", encoding="utf-8") if args.output else None
    try:
        summary = replay(args.capture, args.config, speed, out, zenoh_session=args.zenoh,
                         prefix=args.prefix)
    finally:
        if out is not None:
            out.close()
    st = summary["state"] or {}
    if summary["truncated"]:
        print(f"polar-gateway replay: {args.capture}: the capture is truncated (crash or power "
              f"cut?); replayed the {summary['records']} records before the cut", file=sys.stderr)
    print(json.dumps({"records": summary["records"], "truncated": summary["truncated"],
                      "phase": st.get("phase"), "result": summary["result"],
                      "publications": summary["publications"], "engine": summary["engine"],
                      "lateness_ms": summary["lateness_ms"]}), file=sys.stdout)
    return 0

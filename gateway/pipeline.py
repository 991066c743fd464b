"""The running gateway: device bytes -> drivers -> timesync -> engine -> Zenoh, with health.

Threads and queues (docs/gateway.md):
- the asyncio loop runs the device tasks (gateway.transports), the drivers' feed(), the time
  stamping, sensor publications, health, watchdog and the signal handlers;
- one engine thread owns the AlignmentEngine. The loop hands it samples through a bounded
  queue.Queue (put_nowait: a full queue drops the sample and counts it, the loop never waits);
  the thread hands back the latest state through a one-slot mailbox (older states are replaced,
  counted, never queued), so nothing grows without bound and the engine never waits on I/O;
- zenoh puts: DROP publications are made on the loop; the BLOCK result put runs in a worker
  thread (asyncio.to_thread) so a congested consumer cannot stall either side.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import queue
import sys
import threading
import time
from typing import Any, Callable

from gateway.config import ConfigError, DeviceConfig, GatewayConfig
from gateway.sdnotify import sd_notify, watchdog_interval_s
from gateway.timesync import ImuTimeline, ReferenceTimeline
from gateway.transports import DeviceTask, parse_can_records
from gateway.zenoh_io import SCHEMA_ATTITUDE, SCHEMA_IMU, ZenohIO

log = logging.getLogger(__name__)
SWITCH_INTERVAL_S = 0.0005


# ---------------------------------------------------------------- drivers and engine

def make_parser(dev: DeviceConfig):
    """A streaming parser for the device, from drivers.registry (strict: unknown option keys
    are errors)."""
    from drivers import registry
    return registry.create(dev.driver, dev.as_driver_dict(), strict=True)


def build_parsers(cfg: GatewayConfig) -> dict:
    """Every device's parser; a driver rejecting its options is a configuration error."""
    parsers = {}
    for name, dev in cfg.devices.items():
        try:
            parsers[name] = make_parser(dev)
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"devices.{name}.driver_options: {exc}".replace("\n", " ")) from None
    return parsers


_ENGINE_KEY = {"lat_deg": "site.latitude_deg", "lon_deg": "site.longitude_deg", "alt_m": "site.altitude_m",
               "method": "align.method", "coarse_s": "align.coarse_s", "fine_s": "align.fine_s",
               "gap_bridge_s": "align.imu_gap_restart_s", "imu_rate_hz": "devices.<imu>.rate_hz"}


def make_engine(cfg: GatewayConfig):
    """The AlignmentEngine for this configuration (align.engine), options checked."""
    from align.engine import AlignmentEngine, EngineConfig
    names = {f.name for f in dataclasses.fields(EngineConfig)}
    ref = cfg.reference
    kwargs: dict[str, Any] = dict(
        lat_deg=cfg.site.latitude_deg, lon_deg=cfg.site.longitude_deg, alt_m=cfg.site.altitude_m,
        method=cfg.align.method, coarse_s=cfg.align.coarse_s, fine_s=cfg.align.fine_s,
        imu_mounting_deg=cfg.imu.mounting_deg,
        ref_mounting_deg=ref.mounting_deg if ref else (0.0, 0.0, 0.0),
        imu_rate_hz=cfg.imu.rate_hz)
    if "gap_bridge_s" in names:
        kwargs["gap_bridge_s"] = cfg.align.imu_gap_restart_s
    for key, value in cfg.align.engine_options.items():
        if key not in names or key in kwargs:
            raise ConfigError(f"align.engine_options.{key}: unknown engine setting")
        kwargs[key] = _engine_option(key, value)
    try:
        return AlignmentEngine(EngineConfig(**kwargs))
    except (TypeError, ValueError) as exc:
        name, _, why = str(exc).partition(":")
        where = _ENGINE_KEY.get(name, f"align.engine_options.{name}")
        raise ConfigError(f"{where}:{why}" if why else f"align.engine_options: {exc}") from None


def _engine_option(key: str, value):
    if key == "fine" and isinstance(value, dict):
        from align.fine import FineConfig
        try:
            return FineConfig(**value)
        except TypeError as exc:
            raise ConfigError(f"align.engine_options.fine: {exc}") from None
    return tuple(value) if isinstance(value, list) else value


# ---------------------------------------------------------------- payloads

def imu_payload(device: str, s, t_ns: int | None) -> dict:
    return {"device": device, "t_ns": t_ns, "t_host_ns": s.t_host_ns, "t_sensor": s.t_sensor,
            "counter": s.counter, "dt": s.dt, "dtheta_s": list(s.dtheta_s),
            "dv_s": None if s.dv_s is None else list(s.dv_s), "latency_s": s.latency_s,
            "valid": s.valid, "converted_from_rate": s.converted_from_rate,
            "flags": list(s.flags), "temperature_c": s.temperature_c}


def attitude_payload(device: str, s, t_ns: int | None) -> dict:
    d = {f: getattr(s, f) for f in s.__dataclass_fields__}   # slots dataclass: no asdict copy
    d["flags"] = list(s.flags)
    d["extra"] = dict(s.extra)
    return {"device": device, "t_ns": t_ns, **d}


# ---------------------------------------------------------------- devices

class DeviceRunner:
    """One device: link task, parser, timeline; stamps samples and hands them on."""

    def __init__(self, dev: DeviceConfig, parser, pipeline: "Pipeline"):
        self.dev = dev
        self.parser = parser
        self.pipeline = pipeline
        ts = pipeline.cfg.timesync
        jump = ts.jump_threshold_s * pipeline.time_scale
        if dev.role == "imu":
            modulus = 256 if dev.driver == "stim300" else getattr(parser, "counter_modulus", None)
            self.timeline = ImuTimeline(dev.rate_hz, modulus, dev.latency_s, ts.window_s,
                                        ts.segment_s, jump)
        else:
            self.timeline = ReferenceTimeline(dev.rate_hz, dev.latency_s, jump_s=jump)
        self.counters = {"samples": 0, "invalid": 0, "no_time": 0, "published": 0,
                         "parser_errors": 0}
        self.last_sample_mono: float | None = None
        # a replay opens no link: its devices' interfaces need not exist (nor be checked)
        opener = pipeline.openers.get(dev.name) or (_no_link if pipeline.replay else None)
        self.task = DeviceTask(dev, self.on_data, opener=opener, on_state=self._on_link_state)
        self._n = 0
        # NMEA: the parser closes a cycle only when the next one starts, a period late; the
        # end of a burst (a quiet quarter period) closes it at the arrival of its last bytes
        self._idle_flush_s = 0.25 / dev.rate_hz / pipeline.time_scale if dev.driver == "octans-nmea" else None
        self._flush_handle: asyncio.TimerHandle | None = None
        self._last_arrival_ns: int | None = None

    def _on_link_state(self, state: str, why: str) -> None:
        """A reopened link may be a restarted device: its clock model starts again (for the
        IMU this restarts the alignment, see Pipeline._check_epoch)."""
        if state == "connecting":
            self.timeline.clock.reset()

    def on_data(self, data: bytes, arrival_ns: int) -> None:
        if self.pipeline.recorder is not None:
            self._record(data, arrival_ns)
        arrival_ns = self.pipeline.scale_time(arrival_ns)
        if self.pipeline.replay:
            self._replay_idle_flush(arrival_ns)
        self._run_parser(self.parser.feed, data, arrival_ns)
        self._last_arrival_ns = arrival_ns
        if self._idle_flush_s is not None and not self.pipeline.replay:
            if self._flush_handle is not None:
                self._flush_handle.cancel()
            loop = asyncio.get_running_loop()
            self._flush_handle = loop.call_later(self._idle_flush_s, self.flush, arrival_ns)

    def flush(self, arrival_ns: int | None = None) -> None:
        """Let the parser emit what it holds (end of a burst, end of a replay)."""
        t = self._last_arrival_ns if arrival_ns is None else arrival_ns
        if t is not None:
            self._run_parser(lambda _: self.parser.flush(), b"", t)

    def _replay_idle_flush(self, arrival_ns: int) -> None:
        """Replay: the quiet gap that closes a burst is read from the recorded times."""
        last = self._last_arrival_ns
        if self._idle_flush_s is not None and last is not None and \
                arrival_ns - last > self._idle_flush_s * 1e9:
            self.flush(last)

    def _record(self, data: bytes, arrival_ns: int) -> None:
        rec, name, driver = self.pipeline.recorder, self.dev.name, self.dev.driver
        if self.dev.transport != "can":
            rec.add_serial(name, driver, data, arrival_ns)
            return
        for ident, flags, payload in parse_can_records(data):
            rec.add_can(name, driver, ident, payload, arrival_ns, extended=bool(flags & 1),
                        remote=bool(flags & 2), error=bool(flags & 4), fd=bool(flags & 8),
                        brs=bool(flags & 16))

    def _run_parser(self, fn, data: bytes, arrival_ns: int) -> None:
        try:
            samples = fn(data)
        except Exception:   # drivers must not raise; if one does, count it and go on
            self.counters["parser_errors"] += 1
            log.exception("device %s: parser raised", self.dev.name)
            return
        for s in samples:
            self._sample(s, arrival_ns)

    def _sample(self, s, arrival_ns: int) -> None:
        self.counters["samples"] += 1
        self.last_sample_mono = self.pipeline.clock()
        if self.dev.role == "imu":
            t_ns = self.timeline.place(arrival_ns, s.counter, s.t_sensor, s.latency_s)
        else:
            t_ns = self.timeline.place(arrival_ns, s.t_sensor, s.latency_s)
        if t_ns is None:
            self.counters["no_time"] += 1
        else:
            if s.t_host_ns is None:
                s.t_host_ns = t_ns
            self.pipeline.to_engine(self.dev, s, t_ns)
        self._publish(s, t_ns)

    def _publish(self, s, t_ns) -> None:
        every = self.dev.publish_every
        if not self.pipeline.cfg.publish.sensors or every == 0:
            return
        self._n += 1
        if self._n % every:
            return
        zio = self.pipeline.zio
        if zio is None:
            return
        if getattr(zio, "counts_only", False):     # a replay nobody listens to: count only
            zio.counters["sensors"] += 1
            self.counters["published"] += 1
            return
        if self.dev.role == "imu":
            zio.publish_sample(self.dev.name, imu_payload(self.dev.name, s, t_ns), SCHEMA_IMU)
        else:
            zio.publish_sample(self.dev.name, attitude_payload(self.dev.name, s, t_ns), SCHEMA_ATTITUDE)
        self.counters["published"] += 1

    def health(self) -> dict:
        now = self.pipeline.clock()
        age = None if self.last_sample_mono is None else round(now - self.last_sample_mono, 3)
        link = self.task.health()
        if self.pipeline.replay:    # no link in a replay: its wall-clock ages mean nothing
            link["state"], link["state_for_s"], link["last_data_age_s"] = "replay", None, None
        h = {"role": self.dev.role, "driver": self.dev.driver, "link": link,
             "samples": self.counters, "last_sample_age_s": age,
             "parser": dict(getattr(self.parser, "counters", {})),
             "timesync": self.timeline.clock.stats()}
        if self.dev.role == "attitude_reference":
            timeout = self.pipeline.cfg.align.reference_timeout_s
            h["stale"] = age is None or age > timeout
        return h


# ---------------------------------------------------------------- engine thread

class EngineWorker:
    """Owns the engine on its own thread: drains the sample queue, produces states."""

    def __init__(self, engine, q: queue.Queue, state_period_s: float, batch: int,
                 on_state: Callable[[dict], None], on_result: Callable[[dict], None],
                 restart_after_result: bool = False, clock: Callable[[], float] = time.monotonic):
        self.clock = clock            # replay passes the data time: states at the data's rate
        self.engine, self.q = engine, q
        self.period = state_period_s
        self.batch = batch
        self.on_state, self.on_result = on_state, on_result
        self.restart_after_result = restart_after_result
        self.stop_flag = threading.Event()
        self.counters = {"imu_fed": 0, "ref_fed": 0, "restarts_requested": 0, "engine_errors": 0,
                         "results": 0, "states": 0}
        self.max_queue_delay_ms = 0.0       # worst sample wait in the queue since last health
        self.last_queue_delay_ms: float | None = None
        self.busy_s = 0.0
        self._phase = None
        self._restarts = None
        self._last_state = 0.0            # clock() of the last state
        self._last_state_imu_ns = None    # IMU time of the last state
        self._newest_imu_ns = None
        self.thread = threading.Thread(target=self._run, name="engine", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self.stop_flag.set()
        self.thread.join(5.0)

    def _run(self) -> None:
        _name_os_thread(b"polar-engine")
        while not self.stop_flag.is_set():
            items = self._take()
            t0 = time.perf_counter()
            try:
                self._feed(items)
                self.maybe_emit_state()
            except Exception:   # an engine bug: count, log, keep serving health and devices
                self.counters["engine_errors"] += 1
                log.exception("engine failed on a batch")
            self.busy_s += time.perf_counter() - t0

    def _take(self) -> list:
        """Up to `batch` items; waits at most until the next state is due."""
        timeout = max(0.0, 2.0 * self.period - (self.clock() - self._last_state))
        try:
            items = [self.q.get(timeout=min(timeout, 0.2) or 0.001)]
        except queue.Empty:
            return []
        while len(items) < self.batch:
            try:
                items.append(self.q.get_nowait())
            except queue.Empty:
                break
        return items

    def feed_now(self, item) -> None:
        """Replay: feed on the caller's thread, no queue (nothing is dropped)."""
        self._feed([item])

    def _feed(self, items: list) -> None:
        now = time.time_ns()
        eng = self.engine
        for item in items:
            kind = item[0]
            if kind == "imu":
                _, t_ns, th, dv, enq = item
                eng.add_imu(t_ns, th, dv)
                self._newest_imu_ns = t_ns
                self.counters["imu_fed"] += 1
            elif kind == "ref":
                _, t_ns, roll, pitch, heading, speed, enq = item
                eng.add_reference(t_ns, roll, pitch, heading, speed)
                self.counters["ref_fed"] += 1
            else:   # ("restart", reason, enq)
                enq = item[-1]
                self.counters["restarts_requested"] += 1
                eng.restart()
                self._newest_imu_ns = None
            delay = (now - enq) / 1e6
            self.last_queue_delay_ms = delay
            self.max_queue_delay_ms = max(self.max_queue_delay_ms, delay)

    def maybe_emit_state(self) -> None:
        """States follow the data: one as soon as the IMU time has advanced a period since
        the last (no waiting on a wall-clock tick, which would add up to a period of latency);
        without IMU data, one every two periods of wall time (waiting, lost device)."""
        t = self._newest_imu_ns
        if t is not None and t != self._last_state_imu_ns:
            last = self._last_state_imu_ns
            if last is None or t - last >= self.period * 0.999e9 or t < last:
                self._emit_state()
                return
        if self.clock() - self._last_state >= 2.0 * self.period:
            self._emit_state()

    def _emit_state(self) -> None:
        self._last_state = self.clock()
        self._last_state_imu_ns = self._newest_imu_ns
        st = self.engine.state().to_dict()
        self.counters["states"] += 1
        self.on_state(st)
        restarts = self.engine.counters.get("restarts")
        if restarts != self._restarts:
            self._restarts, self._phase = restarts, None   # a new alignment began
        if st["phase"] in ("aligned", "failed") and self._phase != st["phase"]:
            self.counters["results"] += 1
            self.on_result(st)
            if self.restart_after_result:
                self.engine.restart()
        self._phase = st["phase"]


# ---------------------------------------------------------------- the pipeline

class Pipeline:
    """Devices, engine thread, publications and health for one configuration."""

    def __init__(self, cfg: GatewayConfig, zio: ZenohIO | None, engine=None, parsers=None,
                 openers: dict | None = None, time_scale: float = 1.0, recorder=None,
                 replay_clock: Callable[[], float] | None = None):
        self.cfg = cfg
        self.zio = zio
        self.recorder = recorder      # gateway.capture.CaptureWriter or None (enqueue-only calls)
        self.replay = replay_clock is not None   # replay: synchronous, states on data time
        self._replay_clock = replay_clock
        # every time in a payload comes from here: the data's time in a replay (byte-identical
        # replays), the monotonic clock live
        self.clock: Callable[[], float] = replay_clock or time.monotonic
        self.time_scale = time_scale
        self.openers = openers or {}
        self._t_origin = time.time_ns()
        self.q: queue.Queue = queue.Queue(maxsize=cfg.pipeline.engine_queue)
        self.counters = {"engine_queue_drops": 0, "states_replaced": 0, "states_published": 0,
                         "results_published": 0, "health_published": 0, "watchdog_pings": 0}
        self.queue_high_water = 0
        parsers = parsers or build_parsers(cfg)
        self.devices = {n: DeviceRunner(d, parsers[n], self) for n, d in cfg.devices.items()}
        self.engine = engine
        self.worker = None if engine is None else EngineWorker(
            engine, self.q, 1.0 / cfg.publish.state_rate_hz, cfg.pipeline.imu_batch,
            self._state_from_worker, self._result_from_worker, cfg.align.restart_after_result,
            clock=replay_clock or time.monotonic)
        self.last_state: dict | None = None
        self.last_health: dict | None = None
        self._mailbox: dict | None = None
        self._mail_lock = threading.Lock()
        self._results: list[dict] = []
        self._epochs: dict[str, int] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started_mono: float | None = None if self.replay else time.monotonic()  # replay: set at the first record
        self._phase_notified = None
        self.stop_event: asyncio.Event | None = None
        self.collect: list | None = None     # gateway.replay_blocks gathers engine items here

    # ---- time
    def scale_time(self, arrival_ns: int) -> int:
        """Accelerated runs (demo): device time runs time_scale times faster than the host."""
        if self.time_scale == 1.0:
            return arrival_ns
        return self._t_origin + round((arrival_ns - self._t_origin) * self.time_scale)

    def unscale_time(self, t_ns: int) -> int:
        """The host (CLOCK_REALTIME) time of an accelerated timeline time."""
        if self.time_scale == 1.0:
            return t_ns
        return self._t_origin + round((t_ns - self._t_origin) / self.time_scale)

    # ---- loop -> engine
    def to_engine(self, dev: DeviceConfig, s, t_ns: int) -> None:
        if self.engine is None:
            return
        runner = self.devices[dev.name]
        if dev.role == "imu":
            if not s.valid or s.dv_s is None:
                runner.counters["invalid"] += 1
                return
            self._check_epoch(dev.name, runner.timeline.clock.epoch)
            item = ("imu", t_ns, s.dtheta_s, s.dv_s, time.time_ns())
        else:
            if not s.valid or s.roll_deg is None or s.pitch_deg is None:
                runner.counters["invalid"] += 1
                return
            speeds = (s.surge_speed_mps, s.sway_speed_mps, s.heave_speed_mps)
            speed = None if any(v is None for v in speeds) else speeds
            item = ("ref", t_ns, s.roll_deg, s.pitch_deg, s.heading_true_deg, speed, time.time_ns())
        self._put(item)

    def _check_epoch(self, name: str, epoch: int) -> None:
        """A clock jump re-anchored the IMU timeline: the alignment starts again."""
        if self._epochs.setdefault(name, epoch) != epoch:
            self._epochs[name] = epoch
            self._put(("restart", "clock jump", time.time_ns()))

    def _put(self, item) -> None:
        if self.collect is not None:       # block replay: the items go to the engine in blocks
            self.collect.append(item)
            return
        if self.replay:
            self.worker.feed_now(item)
            return
        try:
            self.q.put_nowait(item)
        except queue.Full:
            self.counters["engine_queue_drops"] += 1
            return
        self.queue_high_water = max(self.queue_high_water, self.q.qsize())

    # ---- engine -> loop (engine thread side)
    def _state_from_worker(self, st: dict) -> None:
        if self.replay:
            self._mailbox = st
            self._publish_state()
            return
        with self._mail_lock:
            pending = self._mailbox is not None
            if pending:
                self.counters["states_replaced"] += 1
            self._mailbox = st
        if not pending and self._loop is not None:
            self._loop.call_soon_threadsafe(self._publish_state)

    def _result_from_worker(self, st: dict) -> None:
        if self.replay:
            self._publish_result(st)
            return
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._publish_result, st)

    # ---- publications (loop)
    def _publish_state(self) -> None:
        with self._mail_lock:
            st, self._mailbox = self._mailbox, None
        if st is None:
            return
        self.last_state = st
        self._record_out("align/state", st)
        if self.zio is not None:
            self.zio.publish_state(st)
        self.counters["states_published"] += 1
        if st.get("phase") != self._phase_notified:
            self._phase_notified = st.get("phase")
            sd_notify(f"STATUS=alignment {st.get('phase')}")

    def _publish_result(self, st: dict) -> None:
        self._results.append(st)
        del self._results[:-8]     # bounded: the last few, for tests and the demo
        self.counters["results_published"] += 1
        self._record_out("align/result", st)
        if self.zio is None:
            return
        if self.replay:
            self.zio.publish_result(st)
        else:
            asyncio.ensure_future(asyncio.to_thread(self.zio.publish_result, st))

    def _record_out(self, key: str, payload: dict) -> None:
        if self.recorder is not None:
            self.recorder.add_out(f"{self.cfg.zenoh.prefix}/{key}", payload, time.time_ns())

    @property
    def results(self) -> list[dict]:
        return list(self._results)

    def health(self) -> dict:
        w = self.worker
        engine = None
        if w is not None:
            lag = None
            if self.last_state and self.last_state.get("imu_time_ns"):
                now_ns = round(self._replay_clock() * 1e9) if self.replay else self.scale_time(time.time_ns())
                lag = round((now_ns - self.last_state["imu_time_ns"]) / 1e9, 4)
            live = not self.replay      # replay: no queue, so no queue delay
            engine = {"alive": w.thread.is_alive(), "counters": dict(self.engine.counters),
                      "worker": dict(w.counters), "imu_lag_s": lag,
                      "queue_delay_ms": _r(w.last_queue_delay_ms) if live else None,
                      "queue_delay_max_ms": _r(w.max_queue_delay_ms) if live else None,
                      "busy_s": round(w.busy_s, 3)}
            w.max_queue_delay_ms = 0.0
        zio = None if self.zio is None else dict(self.zio.counters)
        return {
            # replay: the data's time (the wall clock of a replay says nothing about the data)
            "time_ns": round(self._replay_clock() * 1e9) if self.replay else time.time_ns(),
            "uptime_s": None if self._started_mono is None else round(self.clock() - self._started_mono, 3),
            "phase": None if self.last_state is None else self.last_state.get("phase"),
            "devices": {n: r.health() for n, r in self.devices.items()},
            "pipeline": {"engine_queue": self.q.qsize(), "engine_queue_max": self.q.maxsize,
                         "engine_queue_high_water": self.queue_high_water, **self.counters},
            "engine": engine,
            "zenoh": zio,
        }

    def status(self) -> dict:
        return {"state": self.last_state, "health": self.last_health,
                "result": self._results[-1] if self._results else None}

    async def _health_loop(self) -> None:
        period = 1.0 / self.cfg.publish.health_rate_hz
        while True:
            self.last_health = self.health()
            self._record_out("health", self.last_health)
            if self.zio is not None:
                self.zio.publish_health(self.last_health)
            self.counters["health_published"] += 1
            await asyncio.sleep(period)

    async def _watchdog_loop(self, interval: float) -> None:
        """Pings only while the loop turns and the engine thread lives."""
        while True:
            if self.worker is None or self.worker.thread.is_alive():
                sd_notify("WATCHDOG=1")
                self.counters["watchdog_pings"] += 1
            await asyncio.sleep(interval)

    # ---- run
    async def run(self, stop: asyncio.Event | None = None, install_signals: bool = False) -> None:
        """Run until `stop` is set (or SIGTERM/SIGINT with install_signals)."""
        self._loop = asyncio.get_running_loop()
        self.stop_event = stop = stop or asyncio.Event()
        # the loop thread gives the GIL away on every read and put; with the default 5 ms
        # switch interval the engine thread could keep it that long before the loop runs again
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        if install_signals:
            import signal
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._loop.add_signal_handler(sig, stop.set)
        if self.zio is not None and hasattr(self.zio, "set_status_provider"):
            self.zio.set_status_provider(self.status)
        if self.worker is not None:
            self.worker.start()
        tasks = [asyncio.create_task(r.task.run(), name=f"device-{n}") for n, r in self.devices.items()]
        tasks.append(asyncio.create_task(self._health_loop(), name="health"))
        wd = watchdog_interval_s()
        if wd:
            tasks.append(asyncio.create_task(self._watchdog_loop(wd), name="watchdog"))
        sd_notify("STATUS=running\nREADY=1")
        try:
            await stop.wait()
        finally:
            sd_notify("STOPPING=1")
            await self._shutdown(tasks)

    async def _shutdown(self, tasks: list) -> None:
        for r in self.devices.values():
            r.task.stop()
        device_tasks = tasks[:len(self.devices)]
        await asyncio.wait(device_tasks, timeout=3.0)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self.worker is not None:
            await asyncio.to_thread(self.worker.stop)


async def _no_link(dev: DeviceConfig):
    raise RuntimeError(f"device {dev.name}: a replay opens no link")


def _name_os_thread(name: bytes) -> None:
    """Name the OS thread (top -H, /proc/PID/task/*/comm): the engine's CPU is then visible."""
    try:
        import ctypes
        ctypes.CDLL(None).prctl(15, name[:15], 0, 0, 0)   # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _r(v):
    return None if v is None else round(v, 3)

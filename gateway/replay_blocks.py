"""Block replay: `replay --speed max` one health period of capture at a time, same results.

The paced replay (gateway.replay._play) hands every record to its DeviceRunner and every sample
to the engine as it comes, as live; at --speed max those Python calls cost ~80 us a record. Here
the same work is done per block of records between two health publications:
- an IMU whose parser has a located bulk decode (``feed_located``: STIM300) gets the block's
  bytes at once; each datagram belongs to the read that completed it, as live;
- its time stamps come from the timeline in one batch (ImuTimeline.place_batch when present);
- other devices (the OCTANS) go through their DeviceRunner read by read, as live, their engine
  items gathered (Pipeline.collect);
- the states are taken where the paced replay takes them (EngineWorker.maybe_emit_state's rule,
  on the records' data time), and the engine gets the block in one add_block call, which
  computes the states of a filter interval together;
- health is published after the block's last record, with every counter as the paced replay has
  it there.
Publications go out in the paced replay's order. A state's attitude is known only at the next
filter step (AlignmentEngine.add_block), so lines wait in a queue until their state is complete;
counters are counted when a publication is made, as live, so health shows the same numbers.

Equivalence with the paced replay (tests/gateway/test_replay_blocks.py): the same lines in the
same order, every payload equal except the attitude of the states (equal to ~1e-12 deg: the
vectorised propagation rounds differently). Two block replays are byte-identical.
"""
from __future__ import annotations

import gc
import json
import logging
import math
import os
import sys
from bisect import bisect_left
from collections import deque
from operator import itemgetter
from typing import NamedTuple

import numpy as np

from gateway.capture import RawArrays
from gateway.pipeline import SCHEMA_IMU, imu_payload
from gateway.sdnotify import sd_notify

log = logging.getLogger(__name__)


def arrays_from_records(records, pack_can) -> RawArrays:
    """gateway.capture.RawArrays of any record iterator (a python-can log)."""
    names: dict[str, int] = {}
    drivers, kinds, times, devs, chunks = [], [], [], [], []
    for rec in records:
        i = names.setdefault(rec.device, len(names))
        if i == len(drivers):
            drivers.append(rec.driver)
            kinds.append(rec.kind)
        times.append(rec.log_time_ns)
        devs.append(i)
        chunks.append(rec.payload if rec.kind == "serial" else pack_can(rec.payload))
    ends = np.cumsum([len(c) for c in chunks], dtype=np.int64) if chunks else np.zeros(0, np.int64)
    return RawArrays(list(names), drivers, kinds, np.array(times, dtype=np.int64),
                     np.array(devs, dtype=np.int16), b"".join(chunks), ends, False)


class _BulkDevice(NamedTuple):
    """An IMU with a located bulk decode: its reads' bytes in one buffer."""

    runner: object          # gateway.pipeline.DeviceRunner
    recs: np.ndarray        # its records (indices into the replay's records)
    data: bytes             # their bytes, concatenated
    ends: np.ndarray        # where each record ends in data
    offset: int             # the parser's stream offset where data starts


class _Queue:
    """Stands in for the sink while blocks run: counts each publication when it is made (health
    reports the counts), keeps the order, and writes a state or result line once its state has
    its attitude (add_block completes it at the next filter step)."""

    def __init__(self, sink):
        self.sink = sink
        self.counters = sink.counters           # health reports these: the same dict
        self.items: deque = deque()             # (kind, payload or AlignState, device, schema, text)

    def sample(self, device: str, payload: dict | None, schema: str, text: str | None = None) -> None:
        self.items.append(("sensors", payload, device, schema, text))

    def publish_health(self, payload: dict) -> None:
        self.counters["health"] += 1
        if not self.sink.wants_payloads:
            return
        # health holds live counter dicts: its line is made now, before they move on
        text = self.sink.line("health", payload)
        copy = json.loads(text)["payload"] if self.sink.zio else None
        self.items.append(("health", copy, None, None, text))

    def state(self, st, result: bool) -> None:
        kind = "result" if result else "state"
        self.counters[kind] += 1
        self.items.append((kind, st, None, None, None))

    def write_ready(self, waiting, as_dict) -> None:
        """Write the queued lines up to the state ``waiting`` (the first without its attitude
        yet; None: all)."""
        items, sink = self.items, self.sink
        while items:
            kind, payload, device, schema, text = items[0]
            if kind == "state" and payload is waiting:
                break
            items.popleft()
            if kind in ("state", "result"):
                payload = as_dict(kind, payload)
            if sink.wants_payloads:
                sink.write(kind, payload, device, schema, text)


class BlockReplay:
    """Runs a capture's records through a replay-mode Pipeline in blocks (module docstring)."""

    # records a block holds when nothing reads health (a short block's per-call costs of
    # decode, timeline and engine were a third of the replay), and whether the engine may then
    # run in a process of its own (_EngineProcess); class attributes, so tests can set them
    quiet_block = 5000
    engine_process = True

    def __init__(self, pipe, sink):
        self.pipe, self.sink = pipe, sink
        self.engine, self.worker = pipe.engine, pipe.worker
        self.queue = _Queue(sink)
        self.health_period = 1.0 / pipe.cfg.publish.health_rate_hz
        self._last_dict = (None, None)          # (the last state written, its payload)
        self._last_shell = None                 # the last state taken
        self.next_health: float | None = None   # data time of the next health publication
        self.remote: _EngineProcess | None = None

    @staticmethod
    def usable(pipe) -> bool:
        """Blocks need an engine and no restart after a result (it would act mid-block)."""
        return pipe.engine is not None and not pipe.cfg.align.restart_after_result

    # ---------------------------------------------------------------- the run
    def run(self, arr: RawArrays, data_time: dict) -> int:
        """Replay every record of ``arr`` whose device is configured; returns their number.
        Call again with the next piece of a rotated capture (it continues the stream); the
        caller ends the replay as the paced one does (flush, last state, health)."""
        pipe = self.pipe
        # one index per device name (a capture may list a device twice if its channel changed)
        first = {}
        remap = np.array([first.setdefault(name, i) for i, name in enumerate(arr.devices)] + [0])
        self.runners = [pipe.devices.get(name) for name in arr.devices]
        used = np.array([r is not None for r in self.runners] + [False], bool)
        keep = np.flatnonzero(used[arr.device]) if len(arr.device) else np.zeros(0, np.int64)
        if len(keep) == 0:
            return 0
        starts = np.concatenate([[0], arr.end[:-1]])
        self.log_ns, self.dev = arr.log_time_ns[keep], remap[arr.device[keep]]
        self.t_s = self.log_ns / 1e9
        self.start_at, self.end_at, self.data = starts[keep], arr.end[keep], arr.data
        self.start, self.end = self.start_at.tolist(), self.end_at.tolist()
        self.data_time = data_time
        self._prepare_bulk()
        if self.next_health is None:                     # the first record of the replay
            pipe._started_mono = float(self.t_s[0])      # uptime on the data timeline
            self.next_health = float(self.t_s[0]) + self.health_period
        w = self.worker
        self._last_state_s, self._last_state_imu = w._last_state, w._last_state_imu_ns
        self._newest, self._restarts, self._phase = w._newest_imu_ns, w._restarts, w._phase
        saved_zio, pipe.zio = pipe.zio, self.queue
        # nothing reads the states until the end: the engine can run on the second core
        self.remote = _EngineProcess.start(self.engine) if self._engine_apart() else None
        # a full collection walks every object of the process (modules, engine, parsers:
        # ~10 ms each time); those that exist now are left out of it until the end
        gc.freeze()
        self.deferred = []                # (events, sensor publications) of each block sent
        try:
            a = 0
            for b in self._health_marks():
                if self.sink.wants_payloads:
                    self._block(a, b + 1)
                    self._health(b)
                    a = b + 1
                elif b + 1 - a >= (self.quiet_block if self._last_clean() else 1):
                    self._block(a, b + 1)
                    a = b + 1
                # nothing reads health: it is counted, the blocks run long (the per-call
                # costs of decode, timeline and engine are most of a short block)
                self.queue.counters["health"] += not self.sink.wants_payloads
            if a < len(self.t_s):
                self._block(a, len(self.t_s))
            if self.remote is not None:
                self._publish_deferred()
            self.engine.resolve_states()
            self._write_ready()
            data_time["s"] = float(self.t_s[-1])       # the replay ends at its last record
        finally:
            gc.unfreeze()
            pipe.zio, pipe.collect = saved_zio, None
            if self.remote is not None:
                self.remote.close()
                self.remote = None
            self._hand_back()
        return len(self.t_s)

    def _engine_apart(self) -> bool:
        """Only with a second core to run on, and fork (the child starts as a copy: no imports)."""
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        return (not self.sink.wants_payloads and self.engine_process and hasattr(os, "fork")
                and (cores or 1) >= 2)

    def _last_clean(self) -> bool:
        """Was the engine's last block clean (its fast path)? Long blocks only then."""
        return self.remote.clean if self.remote is not None else self.engine.last_block_clean

    def _publish_deferred(self) -> None:
        """The engine process's states, published block by block as _block would have; the
        engine here takes over its state (the replay ends with it)."""
        all_pairs, engine = self.remote.finish()
        self.remote = None
        vars(self.engine).clear()
        vars(self.engine).update(vars(engine))
        for (ev, pub), pairs in zip(self.deferred, all_pairs):
            self.pending_pub = pub
            self._publish(ev, pairs)
        self.deferred = []

    def _health_marks(self):
        """The records after which the paced replay publishes health (data time >= next)."""
        t_s, i = self.t_s, 0
        while True:
            j = max(i, int(np.searchsorted(t_s, self.next_health, side="left")))
            if j >= len(t_s):
                return
            yield j
            self.next_health += self.health_period
            i = j + 1

    def _hand_back(self) -> None:
        """The worker's and the runners' view after the blocks: the replay ends as paced."""
        w = self.worker
        w._last_state, w._last_state_imu_ns = self._last_state_s, self._last_state_imu
        w._newest_imu_ns, w._restarts, w._phase = self._newest, self._restarts, self._phase
        for dev in self.bulk.values():
            dev.runner._last_arrival_ns = int(self.log_ns[dev.recs[-1]])

    # ---------------------------------------------------------------- bulk devices
    def _prepare_bulk(self) -> None:
        """Each bulk IMU's bytes in one buffer, and where each of its reads ends in it."""
        self.bulk = {}
        for i, runner in enumerate(self.runners):
            if runner is None or runner.dev.role != "imu" or not hasattr(runner.parser, "feed_located"):
                continue
            recs = np.flatnonzero(self.dev == i)
            if len(recs) == 0:
                continue
            data, ends = self._bytes_of(recs)
            offset = runner.parser.counters["bytes"] - runner.parser.buffered
            self.bulk[i] = _BulkDevice(runner, recs, data, ends, offset)

    def _bytes_of(self, recs: np.ndarray) -> tuple[bytes, np.ndarray]:
        """The bytes of the records ``recs`` back to back, and where each ends in them. A
        device's reads often lie back to back between the other devices' ones: one slice per
        such run."""
        start, end = self.start_at[recs], self.end_at[recs]
        cut = np.flatnonzero(start[1:] != end[:-1]) + 1
        runs = zip(start[np.concatenate([[0], cut])].tolist(), end[np.append(cut - 1, -1)].tolist())
        return b"".join([self.data[lo:hi] for lo, hi in runs]), np.cumsum(end - start, dtype=np.int64)

    def _bulk_imu(self, dev: _BulkDevice, a: int, b: int):
        """The bulk IMU's reads among records [a, b), decoded at once, each sample stamped with
        the read that completed it: (records, t_ns, dtheta, dv) of the samples for the engine
        and [(position, record)] of the restarts before them (as DeviceRunner per read)."""
        runner, recs, data, ends, offset = dev
        lo, hi = np.searchsorted(recs, [a, b])
        if lo == hi:
            return None
        byte0 = 0 if lo == 0 else int(ends[lo - 1])
        try:
            cols, stream_end = runner.parser.feed_located(data[byte0:int(ends[hi - 1])])
        except Exception:    # drivers must not raise; as DeviceRunner._run_parser: count, go on
            runner.counters["parser_errors"] += 1
            return None
        n = len(stream_end)
        if n == 0:
            return None
        rec = recs[np.searchsorted(ends, stream_end - offset, side="left")]
        runner.counters["samples"] += n
        runner.last_sample_mono = float(self.t_s[rec[-1]])
        t_ns, ok, epochs = self._stamp(runner, self.log_ns[rec], cols)
        runner.counters["no_time"] += int(n - ok.sum())
        self._bulk_publish(runner, cols, t_ns, ok, rec)
        good = ok & cols["valid"] if cols.get("dv_s") is not None else np.zeros(n, bool)
        runner.counters["invalid"] += int(ok.sum() - good.sum())
        restarts = self._bulk_epochs(runner, epochs, good, rec)
        sel = np.flatnonzero(good)
        return rec[sel], t_ns[sel], cols["dtheta_s"][sel], cols["dv_s"][sel], restarts

    def _stamp(self, runner, arrival, cols):
        """Sample times from the runner's timeline in one batch (ImuTimeline.place_batch,
        bit-identical to place per sample), and the epoch after each sample if it changed."""
        tl = runner.timeline
        epoch0 = tl.clock.epoch
        t_ns, ok, epochs = tl.place_batch(arrival, cols["counter"], cols["t_sensor"],
                                          cols["latency_s"], epochs=True)
        return t_ns, ok, (None if tl.clock.epoch == epoch0 else epochs)

    def _bulk_epochs(self, runner, epochs, good, rec) -> list:
        """Pipeline._check_epoch per good sample: a clock jump re-anchored the timeline, so the
        alignment restarts right before the first sample of the new epoch."""
        pipe, name = self.pipe, runner.dev.name
        if epochs is None:
            if good.any():
                pipe._epochs.setdefault(name, runner.timeline.clock.epoch)
            return []
        restarts = []
        for pos, j in enumerate(np.flatnonzero(good).tolist()):
            if pipe._epochs.setdefault(name, int(epochs[j])) != epochs[j]:
                pipe._epochs[name] = int(epochs[j])
                restarts.append((pos, int(rec[j])))
        return restarts

    def _bulk_publish(self, runner, cols, t_ns, ok, rec) -> None:
        """Sensor publications of the bulk samples (DeviceRunner._publish, per sample)."""
        every = runner.dev.publish_every
        if not self.pipe.cfg.publish.sensors or every == 0:
            return
        n = len(t_ns)
        first = runner._n + 1
        runner._n += n
        idx = np.flatnonzero(np.arange(first, first + n) % every == 0)
        runner.counters["published"] += len(idx)
        self.queue.counters["sensors"] += len(idx)
        if not self.sink.wants_payloads:
            return
        name = runner.dev.name
        texts = _imu_lines(self.sink, name, runner.parser, cols, t_ns, ok, idx) \
            if self.sink.zio is None else [None] * len(idx)
        slow = [j for j, text in zip(idx.tolist(), texts) if text is None]
        samples = iter(runner.parser.to_samples({k: v[slow] for k, v in cols.items() if v is not None})
                       if slow else ())
        for j, text in zip(idx.tolist(), texts):
            if text is not None:
                self.pending_pub.append((int(rec[j]), (name, None, SCHEMA_IMU, text)))
                continue
            s = next(samples)
            t = int(t_ns[j]) if ok[j] else None
            if t is not None and s.t_host_ns is None:
                s.t_host_ns = t
            self.pending_pub.append((int(rec[j]), (name, imu_payload(name, s, t), SCHEMA_IMU, None)))

    # ---------------------------------------------------------------- one block
    def _block(self, a: int, b: int) -> None:
        """Records [a, b): the devices, then the engine with the states the paced replay takes,
        then the publications in order."""
        self.pending_pub = []             # (record, sensor publication)
        imu = [self._bulk_imu(dev, a, b) for dev in self.bulk.values()]
        imu = [x for x in imu if x is not None]
        others = self._other_devices(a, b)
        imu_rec, imu_t, imu_th, imu_dv, events = self._engine_input(imu, others)
        ev = self._with_states(a, b, imu_rec, imu_t, events)
        w = self.worker
        w.counters["imu_fed"] += len(imu_t)
        w.counters["ref_fed"] += sum(1 for _k, _r, item in ev if item[0] == "ref")
        w.counters["restarts_requested"] += sum(1 for _k, _r, item in ev if item[0] == "restart")
        # nothing reads the states without --output or --zenoh: their attitude only where a
        # result may be (a phase change); the summary's last state is computed in full
        attitude = "all" if self.sink.wants_payloads else "phases"
        block = (imu_t, imu_th, imu_dv, [(k, item) for k, _r, item in ev], attitude)
        if self.remote is not None:       # its states come back at the end (run)
            self.remote.add_block(block)
            self.deferred.append((ev, self.pending_pub))
            return
        self._publish(ev, self.engine.add_block(*block))

    def _other_devices(self, a: int, b: int) -> list:
        """Records of devices without a bulk decode: a parser with ``feed_reads`` (the OCTANS
        NMEA driver) gets the block's reads at once, the others read by read through their
        runner, as live; returns their engine items as (record, item), in record order."""
        pipe = self.pipe
        dev = self.dev[a:b]
        recs = np.arange(a, b) if not self.bulk else np.flatnonzero(~np.isin(dev, list(self.bulk))) + a
        proxy = _RecordingProxy(self.queue, self.pending_pub, self.sink.wants_payloads)
        items: list = []
        pipe.zio = proxy
        try:
            # (not np.unique: it imports numpy.ma, 12 ms of start-up)
            present = np.flatnonzero(np.bincount(self.dev[recs])).tolist() if len(recs) else []
            at_once = [d for d in present if self._reads_at_once(d)]
            if at_once:
                mine = np.isin(self.dev[recs], at_once)
                for d in at_once:
                    self._feed_reads(self.runners[d], recs[self.dev[recs] == d], proxy, items)
                recs = recs[~mine]
            data, start, end, runners = self.data, self.start, self.end, self.runners
            for r, t, dev, ns in zip(recs.tolist(), self.t_s[recs].tolist(), self.dev[recs].tolist(),
                                     self.log_ns[recs].tolist()):
                self.data_time["s"] = t
                pipe.collect = collected = []
                proxy.record = r
                runners[dev].on_data(data[start[r]:end[r]], ns)
                for item in collected:
                    items.append((r, item))
        finally:
            pipe.collect = None
            pipe.zio = self.queue
        if at_once:
            items.sort(key=itemgetter(0))         # stable: a record's items keep their order
        return items

    def _reads_at_once(self, d: int) -> bool:
        """Whether device d's reads can go to its parser's feed_reads: DeviceRunner.on_data
        then does nothing else per read (a replay records nothing, its time is not scaled)."""
        pipe = self.pipe
        return (hasattr(self.runners[d].parser, "feed_reads") and pipe.recorder is None
                and pipe.time_scale == 1.0)

    def _feed_reads(self, runner, recs: np.ndarray, proxy, items: list) -> None:
        """DeviceRunner.on_data for each of the reads ``recs``, at once: the quiet gaps that
        flush the parser before a read (its _replay_idle_flush) from the recorded times, one
        feed_reads call, then each sample stamped as on_data stamps it (with the arrival of its
        read, for a flushed one the read before) and taken at the read it is emitted at."""
        pipe = self.pipe
        arrival = self.log_ns[recs]
        idle = runner._idle_flush_s
        last = runner._last_arrival_ns
        if idle is None:
            flush = np.zeros(len(recs), bool)
        else:
            before = np.concatenate([[arrival[0] if last is None else last], arrival[:-1]])
            flush = arrival - before > idle * 1e9
            if last is None:
                flush[0] = False
        data, ends = self._bytes_of(recs)
        try:
            samples, reads, flushed = runner.parser.feed_reads(data, ends, flush)
        except Exception:   # drivers must not raise; as DeviceRunner._run_parser: count, go on
            runner.counters["parser_errors"] += 1
            log.exception("device %s: parser raised", runner.dev.name)
            samples, reads, flushed = [], [], []
        arrival_l, recs_l, t_l = arrival.tolist(), recs.tolist(), self.t_s[recs].tolist()
        for s, i, by_flush in zip(samples, reads, flushed):
            at = i + 1 if by_flush else i             # the read being handed over
            self.data_time["s"] = t_l[at]
            pipe.collect = collected = []
            proxy.record = recs_l[at]
            runner._sample(s, arrival_l[i] if i >= 0 else last)
            for item in collected:
                items.append((recs_l[at], item))
        runner._last_arrival_ns = arrival_l[-1]

    def _engine_input(self, bulk: list, others: list):
        """IMU samples as arrays in record order, with their records, and the other engine items
        as (position among those samples, record, item)."""
        recs, ts, ths, dvs, events = [], [], [], [], []
        for rec, t, th, dv, restarts in bulk:
            recs.append(rec); ts.append(t); ths.append(th); dvs.append(dv)
            events += [(pos, r, ("restart",)) for pos, r in restarts]
        bulk_rec = np.concatenate(recs) if recs else np.zeros(0, np.int64)
        walked = 0                         # IMU samples of the per-read devices, so far
        for r, item in others:
            k = int(np.searchsorted(bulk_rec, r, side="right")) + walked if len(bulk_rec) else walked
            if item[0] == "imu":
                recs.append(np.array([r])); ts.append(np.array([item[1]], np.int64))
                ths.append(np.array([item[2]], float)); dvs.append(np.array([item[3]], float))
                walked += 1
            elif item[0] == "ref":
                events.append((k, r, ("ref", *item[1:6])))
            else:
                events.append((k, r, ("restart",)))
        if not recs:
            e = np.zeros(0, np.int64)
            return e, e, np.zeros((0, 3)), np.zeros((0, 3)), events
        rec = np.concatenate(recs)
        order = np.argsort(rec, kind="stable")      # one IMU device: already in order
        return (rec[order], np.concatenate(ts)[order], np.concatenate(ths)[order],
                np.concatenate(dvs)[order], events)

    def _with_states(self, a, b, imu_rec, imu_t, events):
        """The events with the states the paced replay takes (EngineWorker.maybe_emit_state
        after each record, on data time), in its order: a record's items, then its state.
        A restart is always followed by the IMU sample that caused it, so after a record the
        newest IMU time is that of its last sample."""
        last_of = np.searchsorted(imu_rec, np.arange(a, b), side="right")
        state = (self._newest, self._last_state_imu, self._last_state_s)
        t_s = self.t_s[a:b]
        fast = _state_marks_sorted(self.worker.period, t_s, imu_t, last_of, state)
        found, state = fast or _state_marks(self.worker.period, t_s.tolist(), imu_t.tolist(),
                                            last_of.tolist(), state)
        self._newest, self._last_state_imu, self._last_state_s = state
        marks = [(k, a + i, ("state",)) for k, i in found]
        # by record, stable: a record's items keep their order, and its state (the marks come
        # after the items in the list) follows them
        return sorted(events + marks, key=itemgetter(1))

    def _publish(self, ev, pairs) -> None:
        """The block's sensor publications and states in record order (a record's samples
        before its state), with the worker's result detection."""
        pub = self.pending_pub
        pub.sort(key=lambda p: p[0])                 # stable: per device in order already
        states = iter(pairs)
        pi = 0
        for _k, r, item in ev:
            if item[0] != "state":
                continue
            while pi < len(pub) and pub[pi][0] <= r:
                self.queue.sample(*pub[pi][1])
                pi += 1
            self._emit(*next(states))
        for _r, p in pub[pi:]:
            self.queue.sample(*p)
        self._write_ready()

    def _emit(self, st, restarts) -> None:
        """EngineWorker._emit_state and Pipeline._publish_state for one state (a str: a state
        nobody reads, as add_block(attitude="phases") gives it: only its phase)."""
        if isinstance(st, str):
            st = _Phase(st)
        w, pipe = self.worker, self.pipe
        w.counters["states"] += 1
        pipe.counters["states_published"] += 1
        self.queue.state(st, result=False)
        self._last_shell = st
        if st.phase != pipe._phase_notified:
            pipe._phase_notified = st.phase
            sd_notify(f"STATUS=alignment {st.phase}")
        if restarts != self._restarts:
            self._restarts, self._phase = restarts, None   # a new alignment began
        if st.phase in ("aligned", "failed") and self._phase != st.phase:
            w.counters["results"] += 1
            pipe.counters["results_published"] += 1
            self.queue.state(st, result=True)
        self._phase = st.phase

    def _write_ready(self) -> None:
        self.queue.write_ready(self.engine.first_unresolved, self._as_dict)

    def _as_dict(self, kind: str, st) -> dict | None:
        """A state's payload, made once (a result repeats the state just before it); none for
        a state nobody reads (no --output, no --zenoh: the summary's last state is made at
        the end)."""
        if kind == "state" and not self.sink.wants_payloads:
            return None
        if self._last_dict[0] is st:
            d = self._last_dict[1]
        else:
            d = st.to_dict()
            self._last_dict = (st, d)
        if kind == "state":
            self.pipe.last_state = d
        else:
            self.pipe._results.append(d)
            del self.pipe._results[:-8]
        return d

    # ---------------------------------------------------------------- health
    def _health(self, r: int) -> None:
        """Health after record r, as the paced replay publishes it: its last state is the last
        one taken, whose phase and IMU time are known before its attitude."""
        pipe = self.pipe
        self.data_time["s"] = float(self.t_s[r])
        shown = pipe.last_state
        if self._last_shell is not None:
            pipe.last_state = {"phase": self._last_shell.phase, "imu_time_ns": self._last_shell.imu_time_ns}
        pipe.last_health = pipe.health()
        pipe.last_state = shown
        self.queue.publish_health(pipe.last_health)


def _state_marks(period: float, t_s: list, imu_t: list, last_of: list, state: tuple):
    """EngineWorker.maybe_emit_state after each record: [(IMU samples before, record)] of the
    states taken, and the rule's state after them (newest IMU time, that of the last state,
    the last state's clock). Record i has clock t_s[i] and the first last_of[i] IMU samples."""
    newest, last_imu, last_s = state
    marks = []
    for i, clock in enumerate(t_s):
        k = last_of[i]
        if k:
            newest = imu_t[k - 1]
        if newest is not None and newest != last_imu and (
                last_imu is None or newest - last_imu >= period * 0.999e9 or newest < last_imu):
            marks.append((k, i))
            last_s, last_imu = clock, newest
        elif clock - last_s >= 2.0 * period:
            marks.append((k, i))
            last_s, last_imu = clock, newest
    return marks, (newest, last_imu, last_s)


def _state_marks_sorted(period: float, t_s: np.ndarray, imu_t: np.ndarray, last_of: np.ndarray,
                        state: tuple):
    """_state_marks when the newest IMU time never goes back and the records are in time order
    (None otherwise): from one state, the next is the first record whose newest IMU time is a
    period on (an exact integer threshold) or whose clock is two periods on (clock - last_s
    grows with the clock), both found by bisection: one step per state, not one per record."""
    newest0, last_imu, last_s = state
    n = len(t_s)
    have = last_of > 0
    known = 0 if newest0 is not None else (int(np.argmax(have)) if have.any() else n)
    newest_a = np.full(n, np.iinfo(np.int64).min if newest0 is None else newest0, np.int64)
    newest_a[have] = imu_t[last_of[have] - 1]
    seen = newest_a[known:]
    if len(seen) and ((np.diff(seen) < 0).any() or (last_imu is not None and seen[0] < last_imu)):
        return None
    if (np.diff(t_s) < 0).any():           # records out of time order (a CAN log may be)
        return None
    newest, clock, last_of = newest_a.tolist(), t_s.tolist(), last_of.tolist()
    step_ns = math.ceil(period * 0.999e9)  # d >= period * 0.999e9 <=> d >= this, d an integer
    gap = 2.0 * period
    marks, i = [], 0
    while i < n:
        j = max(i, known)
        if j < n and last_imu is not None:
            j = bisect_left(newest, last_imu + step_ns, j)
        j = min(j, _first_clock_after(clock, i, last_s, gap))
        if j >= n:
            break
        marks.append((last_of[j], j))
        last_s, last_imu = clock[j], (newest[j] if j >= known else None)
        i = j + 1
    return marks, (newest[-1] if known < n else newest0, last_imu, last_s)


def _first_clock_after(clock: list, i: int, last_s: float, gap: float) -> int:
    """The first record from i whose clock - last_s >= gap (len(clock) if none)."""
    n = len(clock)
    j = bisect_left(clock, last_s + gap, i)
    while j > i and clock[j - 1] - last_s >= gap:
        j -= 1
    while j < n and not clock[j] - last_s >= gap:
        j += 1
    return j


class _EngineProcess:
    """The engine in a forked process (--speed max, nothing reads the states before the end):
    the blocks go to it as they are made, so decoding and the filter run on two cores. It
    answers each block with whether it was clean (the block length depends on it) and at the
    end returns every block's states with the engine itself, in one pickle, so that the states
    the engine still refers to are the ones returned. A thread of ours does the sending: a
    block is larger than the pipe, and a send waits for the engine to finish the block before.
    """

    _STOP = object()

    def __init__(self, conn, proc):
        import queue
        import threading
        self.conn, self.proc = conn, proc
        self.clean = False
        self.finished = False
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()
        self.sender = threading.Thread(target=self._send_all, name="replay-engine-sender", daemon=True)
        self.sender.start()

    @classmethod
    def start(cls, engine) -> "_EngineProcess":
        import multiprocessing            # only for this (7 ms of start-up otherwise)
        ctx = multiprocessing.get_context("fork")
        ours, theirs = ctx.Pipe()
        sys.stdout.flush()                # the child must not write the parent's buffers again
        sys.stderr.flush()
        proc = ctx.Process(target=_engine_main, args=(engine, theirs), daemon=True,
                           name="polar-gateway-replay-engine")
        proc.start()
        theirs.close()
        return cls(ours, proc)

    def _send_all(self) -> None:
        while (item := self.outbox.get()) is not self._STOP:
            try:
                self.conn.send(item)
            except OSError:               # it ended: the replay's thread reads why
                return

    def add_block(self, block: tuple) -> None:
        self.outbox.put(block)
        while self.conn.poll():
            self.clean = self._recv()

    def finish(self) -> tuple[list, object]:
        self.outbox.put(None)             # the engine's end of input
        while isinstance(reply := self._recv(), bool):
            pass
        self.finished = True
        return reply

    def _recv(self):
        try:
            reply = self.conn.recv()
        except EOFError:
            raise RuntimeError(f"replay engine process ended (exit code {self.proc.exitcode})") from None
        if isinstance(reply, str):
            raise RuntimeError(f"replay engine process failed:\n{reply}")
        return reply

    def close(self) -> None:
        if not self.finished and self.proc.is_alive():
            self.proc.kill()              # a failure here: its sends must not wait for it
        self.outbox.put(self._STOP)
        self.sender.join()
        self.conn.close()
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


def _engine_main(engine, conn) -> None:
    """The engine process: add_block for each block until None, then everything back."""
    gc.freeze()                       # the parent's objects: never scanned (nor copied) here
    try:
        pairs = []
        while (block := conn.recv()) is not None:
            pairs.append(engine.add_block(*block))
            conn.send(engine.last_block_clean)
        engine.resolve_states()
        conn.send((_phases_only(pairs), engine))
    except BaseException:             # the parent raises it, with this text
        import traceback
        conn.send(traceback.format_exc())
    finally:
        conn.close()


class _Phase(NamedTuple):
    """A state nobody reads, as the replay's publication step sees it: its phase."""

    phase: str


def _phases_only(blocks: list) -> list:
    """The states of every block, each in full only where the worker may make a result of it
    (its phase or the restart count differs from the state before); the others as their phase
    (add_block(attitude="phases") makes most of them so already; a block on its general path
    does not). Pickling 6000 full states and reading them back cost 40 ms of a 0.6 s replay."""
    out, before = [], (None, None)
    for pairs in blocks:
        kept = []
        for st, restarts in pairs:
            now = (st if isinstance(st, str) else st.phase, restarts)
            kept.append((st if now != before else now[0], restarts))
            before = now
        out.append(kept)
    return out


class _RecordingProxy:
    """The sink as the per-read runners see it in a block: their sample publications are
    counted now and kept with their record, to go out in record order (or only counted when
    nothing reads them: ``counts_only``, DeviceRunner then makes no payload)."""

    def __init__(self, queue: _Queue, pending: list, keep: bool):
        self.counters, self.pending, self.keep, self.record = queue.counters, pending, keep, 0
        self.counts_only = not keep

    def publish_sample(self, device: str, payload: dict, schema: str) -> None:
        self.counters["sensors"] += 1
        if self.keep:
            self.pending.append((self.record, (device, payload, schema, None)))


def _imu_lines(sink, name: str, parser, cols: dict, t_ns, ok, idx) -> list:
    """The JSONL lines of the bulk samples idx as sink.line(imu_payload(...)) writes them,
    made straight from the columns; None for a sample that needs the general path (status
    flags, a temperature, a non-finite value). 120 000 of these are most of a replay's
    --output: this is ~10x cheaper than building the samples and their payloads."""
    n = len(idx)
    if n == 0 or any(k.startswith("temp_") for k in cols) or cols.get("dv_s") is None:
        return [None] * n
    status = [v[idx] for k, v in cols.items() if k.startswith("status_")]
    plain = ~cols["out_of_range"][idx]
    for col in status:
        plain &= col == 0
    th, dv = cols["dtheta_s"][idx], cols["dv_s"][idx]
    plain &= np.isfinite(th).all(axis=1) & np.isfinite(dv).all(axis=1)
    plain &= np.isfinite(cols["t_sensor"][idx]) & np.isfinite(cols["latency_s"][idx])
    head = '{"key":%s,"payload":{"device":%s,' % (json.dumps(f"{sink.prefix}/sensors/{name}"), json.dumps(name))
    row = (head + '"t_ns":%s,"t_host_ns":%s,"t_sensor":%r,"counter":%d,"dt":%r,"dtheta_s":[%r,%r,%r],'
           '"dv_s":[%r,%r,%r],"latency_s":%r,"valid":%s,"converted_from_rate":' +
           ("true" if parser.output == "rate" else "false") + ',"flags":[],"temperature_c":null}}\n')
    dt = parser.dt
    out = []
    for j, t, good, ts, c, (a, b, e), (f, g, h), lat, valid in zip(
            idx.tolist(), t_ns[idx].tolist(), plain.tolist(), cols["t_sensor"][idx].tolist(),
            cols["counter"][idx].tolist(), th.tolist(), dv.tolist(), cols["latency_s"][idx].tolist(),
            cols["valid"][idx].tolist()):
        if not good:
            out.append(None)
            continue
        t_text = str(t) if ok[j] else "null"
        out.append(row % (t_text, t_text, ts, c, dt, a, b, e, f, g, h, lat, "true" if valid else "false"))
    return out

"""Time synchronisation: device clock readings -> sample times on the host-anchored timeline.

Model (docs/timesync.md): a sample taken at device time u arrives at host time
h = h0 + (u - u0) * (1 + skew) + offset + delay, where delay >= 0 is transport plus scheduling
jitter. Jitter only ever delays arrivals, so the line under the points (the lower envelope,
i.e. the minimum-delay samples) is the clock map. ClockModel keeps the minimum-delay point of
each short segment of device time over a sliding window and fits a line through them.

- Counter wraps and gaps: the device-time step is taken modulo the wrap period and the number
  of lost wraps is chosen from the elapsed host time.
- Clock jumps (device reset, host clock step): an arrival far below the line, or far above it
  for longer than a burst after a stall could explain, re-anchors the model (``epoch`` + 1).
- Output times never run past the arrival time and increase strictly within an epoch.

Run ``python3 -m gateway.timesync`` to measure the error against truth (synthetic jitter and a
real pseudo-terminal).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

NS = 1_000_000_000


@dataclass
class _Segment:
    index: int
    u: float          # device time (s, since anchor) of the minimum-delay point
    d: float          # apparent delay (s) of that point: host - device, since anchor
    n: int = 1


class ClockModel:
    """Maps device seconds (possibly wrapping) to host nanoseconds; robust to jitter."""

    def __init__(self, nominal_dt_s: float | None = None, wrap_s: float | None = None,
                 window_s: float = 20.0, segment_s: float = 0.5, jump_s: float = 0.05):
        self.nominal_dt_s = nominal_dt_s
        self.wrap_s = wrap_s
        self.window_s = window_s
        self.segment_s = segment_s
        self.jump_s = jump_s
        self.epoch = 0
        # a completed segment with few points (cut by a gap) has an unreliable minimum
        self._min_points = max(2, int(0.25 * segment_s / nominal_dt_s)) if nominal_dt_s else 2
        self.counters = {"samples": 0, "duplicates": 0, "gaps": 0, "missing_samples": 0,
                         "wraps_recovered": 0, "clock_jumps": 0, "clamped": 0, "resets": 0}
        self._anchored = False
        self._fitted = False
        self._skew = 0.0
        self._last_out_ns: int | None = None
        self._last_residual_s: float | None = None
        self._jitter_s: float | None = None     # running mean of delay above the envelope

    # ------------------------------------------------------------ anchoring and fitting
    def _anchor(self, host_ns: int, device_s: float) -> None:
        self._h0 = host_ns
        self._raw_last = device_s
        self._u = 0.0                 # unwrapped device time since anchor (s)
        self._h_last = host_ns
        self._offset = 0.0            # s: model delay at u = 0 (relative to h0)
        self._segments: deque[_Segment] = deque()
        self._pending_since_ns: int | None = None   # first arrival of a suspected positive jump
        self._pending_low = 0
        self._anchored = True

    def _fit(self) -> None:
        """Skew from the lower convex hull of the minima of the completed segments: the hull
        edge above their mean device time (the line under all points that is closest to them
        on average, robust to any positive delay). The segment in progress and segments cut
        short by a gap are left out of the slope: their minimum is not a minimum yet."""
        segs = [s for s in list(self._segments)[:-1] if s.n >= self._min_points]
        if len(segs) >= 3:
            edge = _hull_edge(segs)
            if edge is not None:
                self._skew = edge
                self._fitted = True
        self._offset = min(s.d - self._skew * s.u for s in self._segments)

    def _add_point(self, u: float, d: float) -> None:
        index = math.floor(u / self.segment_s)
        segs = self._segments
        if segs and segs[-1].index == index:
            last = segs[-1]
            last.n += 1
            if d < last.d:
                last.u, last.d = u, d
            # the line stays under every point: a new lowest point lowers it at once
            self._offset = min(self._offset, d - self._skew * u)
            return
        segs.append(_Segment(index, u, d))
        keep = max(4, int(self.window_s / self.segment_s) + 1)
        while len(segs) > keep:
            segs.popleft()
        self._fit()

    def _predict_s(self, u: float) -> float:
        """Host time (s since anchor) of the minimum-delay arrival of device time u."""
        return u + self._offset + self._skew * u

    # ------------------------------------------------------------ unwrapping and jumps
    def _step(self, host_ns: int, device_s: float) -> float:
        """Device-time step since the last sample. A step of one period is taken as it is
        (a burst after a reader stall must not look like lost wraps); otherwise the number
        of whole wraps lost is how many fit into the arrival's lateness against the line."""
        du = device_s - self._raw_last
        if self.wrap_s is None:
            return du
        du %= self.wrap_s
        dt = self.nominal_dt_s
        if dt and abs(du - dt) < 0.5 * dt:
            return du
        late = (host_ns - self._h0) / NS - self._predict_s(self._u + du)
        wraps = max(0, round(late / (self.wrap_s * (1.0 + self._skew))))
        if wraps:
            self.counters["wraps_recovered"] += wraps
        return du + wraps * self.wrap_s

    def _is_jump(self, host_ns: int, residual: float) -> bool:
        """Far below the line: impossible without a clock change (3 samples confirm it).
        Far above: a stall delivers a burst whose host times barely advance, so a jump is
        only declared once host time has advanced by 0.5 s with every sample still late."""
        if residual < -self.jump_s:
            self._pending_low += 1
            return self._pending_low >= 3
        self._pending_low = 0
        if residual > self.jump_s:
            if self._pending_since_ns is None:
                self._pending_since_ns = host_ns
            return host_ns - self._pending_since_ns > max(0.5, 10 * self.jump_s) * NS
        self._pending_since_ns = None
        return False

    def reset(self) -> None:
        """Forget the model (the link was reopened: the device may have restarted); the next
        sample anchors a new epoch."""
        if self._anchored:
            self.counters["resets"] += 1
            self.epoch += 1
            self._last_out_ns = None
            self._anchored = False

    def _reanchor(self, host_ns: int, device_s: float) -> None:
        self.counters["clock_jumps"] += 1
        self.epoch += 1
        self._last_out_ns = None
        self._anchor(host_ns, device_s)

    # ------------------------------------------------------------ public
    def update(self, host_ns: int, device_s: float) -> int | None:
        """Sample time (host ns) of a reading of device time ``device_s`` that arrived at
        ``host_ns``; None for a duplicate (same device time again)."""
        self.counters["samples"] += 1
        if not self._anchored:
            self._anchor(host_ns, device_s)
            return self._emit(host_ns, host_ns)
        du = self._step(host_ns, device_s)
        if du <= 0.0 and (self.wrap_s is not None or du == 0.0):
            self.counters["duplicates"] += 1
            return None
        u = self._u + du
        residual = (host_ns - self._h0) / NS - self._predict_s(u)
        if du < 0.0 or self._is_jump(host_ns, residual):
            self._reanchor(host_ns, device_s)
            return self._emit(host_ns, host_ns)
        self._count_gap(du)
        self._u, self._raw_last, self._h_last = u, device_s, host_ns
        self._last_residual_s = residual
        if abs(residual) <= self.jump_s:
            self._add_point(u, (host_ns - self._h0) / NS - u)
            self._jitter_s = residual if self._jitter_s is None else \
                0.99 * self._jitter_s + 0.01 * residual
        return self._emit(self._h0 + round(self._predict_s(u) * NS), host_ns)

    def _count_gap(self, du: float) -> None:
        dt = self.nominal_dt_s
        if dt and du > 1.5 * dt:
            self.counters["gaps"] += 1
            self.counters["missing_samples"] += max(0, round(du / dt) - 1)

    def _emit(self, t_ns: int, host_ns: int) -> int:
        """Never after the arrival; strictly increasing within an epoch."""
        t_ns = min(t_ns, host_ns)
        if self._last_out_ns is not None and t_ns <= self._last_out_ns:
            self.counters["clamped"] += 1
            t_ns = self._last_out_ns + 1
        self._last_out_ns = t_ns
        return t_ns

    def stats(self) -> dict:
        """Counters and model state for health (null where not known yet)."""
        ms = lambda v: None if v is None else round(v * 1e3, 4)  # noqa: E731
        return self.counters | {
            "epoch": self.epoch,
            "skew_ppm": round(self._skew * 1e6, 3) if self._fitted else None,
            "last_delay_above_model_ms": ms(self._last_residual_s),
            "mean_delay_above_model_ms": ms(self._jitter_s),
        }


def _hull_edge(segs: list) -> float | None:
    """Slope of the lower-convex-hull edge of (u, d) points that spans their mean u."""
    pts = sorted((s.u, s.d) for s in segs)
    hull: list[tuple[float, float]] = []
    for p in pts:
        while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) <= 0.0:
            hull.pop()
        hull.append(p)
    if len(hull) < 2:
        return None
    mean_u = sum(p[0] for p in pts) / len(pts)
    for a, b in zip(hull, hull[1:]):
        if b[0] >= mean_u:
            break
    return (b[1] - a[1]) / (b[0] - a[0]) if b[0] > a[0] else None


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


class ImuTimeline:
    """IMU samples: device counter (or device clock) -> engine time ns, latency removed."""

    def __init__(self, rate_hz: float, counter_modulus: int | None = 256, latency_s: float = 0.0,
                 window_s: float = 20.0, segment_s: float = 0.5, jump_s: float = 0.05):
        self.dt = 1.0 / rate_hz
        self.modulus = counter_modulus
        self.latency_ns = round(latency_s * NS)
        wrap = None if counter_modulus is None else counter_modulus * self.dt
        self.clock = ClockModel(self.dt, wrap, window_s, segment_s, jump_s)

    def place(self, arrival_ns: int, counter: int | None, t_sensor: float | None,
              device_latency_s: float | None = None) -> int | None:
        """Time of one IMU sample; None for a duplicate. Without any device time, the
        arrival time is used as it is (no de-jittering possible)."""
        lat = self.latency_ns + round((device_latency_s or 0.0) * NS)
        if counter is not None and self.modulus is not None:
            device_s = (counter % self.modulus) * self.dt
        elif t_sensor is not None:
            device_s = t_sensor
        else:
            return arrival_ns - lat
        t = self.clock.update(arrival_ns, device_s)
        return None if t is None else t - lat


class ReferenceTimeline:
    """Attitude-reference samples: arrival minus latency, de-jittered by the device clock
    (UTC of day or validity time, wrapping at 24 h) when the device sends one."""

    def __init__(self, rate_hz: float, latency_s: float = 0.0, window_s: float = 60.0,
                 segment_s: float = 5.0, jump_s: float = 0.05, wrap_s: float | None = 86400.0):
        # a 10 Hz device gives few points per segment: longer segments and window than the IMU
        self.latency_ns = round(latency_s * NS)
        self.clock = ClockModel(1.0 / rate_hz, wrap_s, window_s, max(segment_s, 20.0 / rate_hz), jump_s)

    def place(self, arrival_ns: int, t_sensor: float | None,
              device_latency_s: float | None = None) -> int | None:
        lat = self.latency_ns + round((device_latency_s or 0.0) * NS)
        if t_sensor is None:
            return arrival_ns - lat
        t = self.clock.update(arrival_ns, t_sensor)
        return None if t is None else t - lat


# ---------------------------------------------------------------- measurement

def percentiles(errors_s: list[float]) -> dict:
    a = sorted(abs(e) for e in errors_s)
    if not a:
        return {"n": 0, "p50_us": None, "p99_us": None, "max_us": None}
    pick = lambda q: a[min(len(a) - 1, int(q * len(a)))] * 1e6  # noqa: E731
    return {"n": len(a), "p50_us": round(pick(0.5), 1), "p99_us": round(pick(0.99), 1),
            "max_us": round(a[-1] * 1e6, 1)}


def simulate_arrivals(duration_s: float = 60.0, rate_hz: float = 200.0, skew_ppm: float = 40.0,
                      latency_s: float = 0.0006, seed: int = 1, dropout=(30.0, 2.0),
                      host_step=(45.0, 0.5), usb_grid_s: float | None = 0.001):
    """Synthetic STIM300-like stream: (arrival_ns, counter, truth_ns) with realistic jitter.

    Jitter: exponential scheduling delay (mean 150 us), reads grouped on a 1 ms USB poll grid,
    and 1 % of the time the reader is descheduled for up to 20 ms, delivering a burst.
    dropout=(t, length) loses all samples for that long (longer than a counter wrap);
    host_step=(t, seconds) steps the host clock (truth follows the host clock)."""
    import random
    rng = random.Random(seed)
    dt_true = (1.0 / rate_hz) * (1.0 + skew_ppm * 1e-6)
    t0 = 1.7e9
    out = []
    stall_until = 0.0
    for k in range(int(duration_s * rate_hz)):
        t = k * dt_true
        if dropout and dropout[0] <= t < dropout[0] + dropout[1]:
            continue
        step = host_step[1] if host_step and t >= host_step[0] else 0.0
        truth = t0 + t + latency_s + step
        arrival = truth + rng.expovariate(1 / 150e-6)
        if usb_grid_s:                                          # USB poll grid
            arrival = math.ceil(arrival / usb_grid_s) * usb_grid_s
        if rng.random() < 0.01:
            stall_until = max(stall_until, arrival + rng.uniform(0.0, 0.020))
        arrival = max(arrival, stall_until)
        out.append((round(arrival * NS), k % 256, round(truth * NS), t))
    return out


def measure_synthetic(seed: int = 1, **kw) -> dict:
    """Error of ImuTimeline against truth, and the raw arrival error for comparison.
    "settled" leaves out the first 5 s and the host clock step (0.1 s before to 5 s after),
    when the model is (re)learning; "all" has every sample."""
    stream = simulate_arrivals(seed=seed, **kw)
    tl = ImuTimeline(kw.get("rate_hz", 200.0), 256)
    step_t = kw.get("host_step", (45.0, 0.5))
    settled, raw, all_err = [], [], []
    for arrival, counter, truth, t_dev in stream:
        t = tl.place(arrival, counter, None)
        if t is None:
            continue
        err = (t - truth) / NS
        all_err.append(err)
        raw.append((arrival - truth) / NS)
        learning = t_dev < 5.0 or (step_t and step_t[0] - 0.1 <= t_dev < step_t[0] + 5.0)
        if not learning:
            settled.append(err)
    med = sorted(settled)[len(settled) // 2] if settled else 0.0
    return {"settled": percentiles(settled),
            "settled_minus_median": percentiles([e - med for e in settled]),
            "median_bias_us": round(med * 1e6, 1),
            "all": percentiles(all_err), "raw_arrival": percentiles(raw),
            "counters": tl.clock.stats()}


def measure_pty(duration_s: float = 10.0, rate_hz: float = 200.0, settle_s: float = 5.0) -> dict:
    """Real pseudo-terminal: a thread writes 40-byte frames at rate_hz (truth = the write
    time), an asyncio serial reader timestamps arrivals, the timeline de-jitters them."""
    import asyncio
    import os
    import threading
    import time
    import tty

    import serial_asyncio_fast

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    truths: dict[int, int] = {}
    results = []

    def writer(stop: threading.Event) -> None:
        k, period, start = 0, 1.0 / rate_hz, time.monotonic()
        while not stop.is_set():
            target = start + k * period
            delay = target - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            truths[k] = time.time_ns()
            os.write(master, bytes([0x93, k % 256]) + b"\x00" * 38)
            k += 1

    async def read() -> None:
        reader, w = await serial_asyncio_fast.open_serial_connection(url=path, baudrate=921600)
        stop = threading.Event()
        th = threading.Thread(target=writer, args=(stop,), daemon=True)
        th.start()
        tl = ImuTimeline(rate_hz, 256)
        buf, k = b"", 0
        end = time.monotonic() + duration_s
        try:
            while time.monotonic() < end:
                buf += await reader.read(4096)
                arrival = time.time_ns()
                while len(buf) >= 40:
                    frame, buf = buf[:40], buf[40:]
                    t = tl.place(arrival, frame[1], None)
                    results.append((k, t, arrival))
                    k += 1
        finally:
            stop.set()
            th.join()
            w.close()
        results.append(tl.clock.stats())

    try:
        asyncio.run(read())
    finally:
        os.close(master)
        os.close(slave)
    stats = results.pop()
    first = results[0][2]
    late = lambda a: a - first > settle_s * NS  # noqa: E731
    settled = [(t - truths[k]) / NS for k, t, a in results if t is not None and late(a)]
    raw = [(a - truths[k]) / NS for k, t, a in results if late(a)]
    # truth = write time; the fixed part of the delay (the envelope's offset) is what latency_s
    # calibrates, so report the spread around the median as well
    med = sorted(settled)[len(settled) // 2] if settled else 0.0
    return {"settled": percentiles(settled), "settled_minus_median": percentiles([e - med for e in settled]),
            "raw_arrival": percentiles(raw), "counters": stats}


def main() -> int:
    import json
    print("synthetic (60 s at 200 Hz, 40 ppm skew, 2 s dropout, +0.5 s host clock step):")
    print(json.dumps(measure_synthetic(), indent=1))
    print("synthetic, same without the 1 ms USB poll grid:")
    print(json.dumps(measure_synthetic(usb_grid_s=None), indent=1))
    print("real pty (10 s at 200 Hz):")
    print(json.dumps(measure_pty(), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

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

Batch API (``ClockModel.update_batch``, ``ImuTimeline.place_batch``): the same results, bit
for bit, and the same final state as the per-sample calls in order, at about 0.2 us per sample
instead of about 1.7 (a fast replay places a whole capture at once). Runs of ordinary samples
are done with numpy; anything unusual goes through ``update`` (docs/timesync.md "Batch API").

Run ``python3 -m gateway.timesync`` to measure the error against truth (synthetic jitter and a
real pseudo-terminal).
"""
from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque
from dataclasses import dataclass
from itertools import islice

import numpy as np

NS = 1_000_000_000
# No device clock runs 0.1 % off the host's (crystals: tens of ppm). A steeper hull edge is not
# a clock rate but a burst: reads queued while the gateway was not reading (a device's bytes
# waiting in the serial buffer at open, a stall) arrive at one host time, and their minima lie
# on a line of slope -1. Taken as the skew, that broke the timeline for good (a 1 s burst at
# the start: skew -1, a clock jump every few segments, 174 in 100 s).
MAX_SKEW = 1e-3
_EXACT_NS = 2 ** 53      # |host_ns - h0| below this: int64 -> float64 is exact, / NS as Python's
_RUN_MIN = 256           # update_batch: samples per vectorised run (adapts between these)
_RUN_MAX = 8192
_NEAR = 0.5              # a run ends before a residual over _NEAR * jump_s against its start model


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
        # update_batch keeps its sliding hull of the completed segments between calls; any
        # change of the segments outside it (new, dropped, re-anchored) bumps the version
        self._seg_version = 0
        self._hull = None
        self._hull_version = -1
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
        self._seg_version += 1        # update_batch's cached hull is of the old segments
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
            if edge is not None and abs(edge) <= MAX_SKEW:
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
        self._seg_version += 1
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

    # ------------------------------------------------------------ batch
    def update_batch(self, host_ns, device_s, epochs: bool = False):
        """``update`` for many samples in order: (t_ns int64, ok bool). ok is False where
        ``update`` returns None (a duplicate); t_ns is 0 there. Bit-identical to calling
        ``update`` per sample, and leaves the model in the same state (counters, stats(),
        epoch, and what later calls return). Runs of ordinary samples (anchored, a step of
        one nominal period, within jump_s of the line) are vectorised; any other sample goes
        through ``update`` itself. With ``epochs``, a third array: the epoch after each
        sample (a re-anchoring only happens in ``update``)."""
        host = np.asarray(host_ns)
        if host.dtype.kind not in "iu":
            raise TypeError(f"host_ns must be integer nanoseconds, not {host.dtype}")
        host = host.astype(np.int64, copy=False)
        dev = np.asarray(device_s, dtype=np.float64)
        if host.ndim != 1 or dev.shape != host.shape:
            raise ValueError(f"host_ns and device_s must be 1-D of one length: {host.shape} {dev.shape}")
        n = host.size
        out = np.zeros(n, np.int64)
        ok = np.ones(n, np.bool_)
        vector = self.wrap_s is None or bool(self.nominal_dt_s)
        cap = _RUN_MIN
        i = 0
        changes = [(0, self.epoch)]                 # (first sample, epoch from there)
        while i < n:
            if vector and self._anchored and self._plain(int(host[i]), float(dev[i])):
                end = min(n, i + cap)
                done = self._run(host, dev, i, end, out)
                if done:
                    cap = min(_RUN_MAX, max(_RUN_MIN, 4 * done))
                    i += done
                    continue
            t = self.update(int(host[i]), float(dev[i]))
            if t is None:
                ok[i] = False
            else:
                out[i] = t
            if self.epoch != changes[-1][1]:
                changes.append((i, self.epoch))
            i += 1
        if not epochs:
            return out, ok
        starts = np.array([c[0] for c in changes] + [n])
        return out, ok, np.repeat([c[1] for c in changes], np.diff(starts))

    def _plain(self, host_ns: int, device_s: float) -> bool:
        """Whether ``update`` would take the ordinary path for this sample (scalar check, so
        an unusual sample does not cost a vectorised attempt)."""
        du = device_s - self._raw_last
        dt = self.nominal_dt_s
        if self.wrap_s is not None:
            du %= self.wrap_s
            if not abs(du - dt) < 0.5 * dt:
                return False
        elif not du > 0.0:
            return False
        if dt and du > 1.5 * dt:
            return False
        u = self._u + du
        return abs((host_ns - self._h0) / NS - self._predict_s(u)) <= self.jump_s

    def _run(self, host: np.ndarray, dev: np.ndarray, i: int, end: int, out: np.ndarray) -> int:
        """Vectorised ``update`` of samples i..end-1 for as long as they are ordinary; writes
        their times to out, commits the state, returns how many were done (0: none).

        Every float expression is the scalar one in the same operation order, elementwise
        (IEEE results identical); sequential quantities use sequential numpy forms (cumsum,
        minimum/maximum.accumulate) or a Python loop (the jitter mean). The fit at each new
        segment is the only sequential model step: phase A walks the segments (segment minima
        do not depend on the model as long as every point is added), phase B checks the
        residuals; if one is not ordinary, the state is rolled back and the run redone up to
        that sample."""
        m = end - i
        h = host[i:end]
        x = dev[i:end]
        dt = self.nominal_dt_s
        prev = np.empty(m)
        prev[0] = self._raw_last
        prev[1:] = x[:-1]
        du = x - prev                                   # _step (every sample is accepted)
        if self.wrap_s is not None:
            du = np.remainder(du, self.wrap_s)          # Python's float % (sign of the divisor)
            good = np.abs(du - dt) < 0.5 * dt           # else: wrap inference
        else:
            good = du > 0.0                             # else: duplicate or backwards
        if dt:
            good &= du <= 1.5 * dt                      # else: a gap is counted
        hrel = h - self._h0
        good &= (hrel < _EXACT_NS) & (hrel > -_EXACT_NS) & (h >= 0)
        if not good.all():
            m = int(good.argmin())
            if m == 0:
                return 0
            h, x, du, hrel = h[:m], x[:m], du[:m], hrel[:m]
        u = np.cumsum(np.concatenate(([self._u], du)))[1:]     # u = self._u + du, in turn
        hd = hrel / NS                                          # (host_ns - h0) / NS
        d = hd - u
        # the model moves little within a run: a residual far off against the model at the
        # start marks where a run should end, before the work (the exact check is phase B)
        near = np.abs(hd - (u + self._offset + self._skew * u)) <= _NEAR * self.jump_s
        if not near.all():
            cut = int(near.argmin())
            if cut:
                m = cut
                h, x, u, hd, d = h[:m], x[:m], u[:m], hd[:m], d[:m]
        sidx = np.floor(u / self.segment_s)                     # _add_point's segment index

        # blocks of one segment each; block 0 continues the current segment unless it is new
        segs = self._segments
        new_first = not segs or sidx[0] != segs[-1].index
        starts = [0] + (np.flatnonzero(sidx[1:] != sidx[:-1]) + 1).tolist()
        lengths = np.diff(np.array(starts + [m]))
        mins = np.minimum.reduceat(d, starts)
        at_min = np.flatnonzero(d == np.repeat(mins, lengths))
        first_min = at_min[np.searchsorted(at_min, starts)]    # first lowest point of a block
        idx_l = sidx[starts].astype(np.int64).tolist()
        u_s, d_s = u[starts].tolist(), d[starts].tolist()
        u_m, d_m = u[first_min].tolist(), d[first_min].tolist()
        mins_l, len_l = mins.tolist(), lengths.tolist()

        # ---- phase A: segments and fits, exactly as _add_point / _fit would do them
        seg_list = list(segs)
        last = segs[-1] if segs else None
        last_state = (last.u, last.d, last.n) if last is not None else None
        skew0, fitted0, off0 = self._skew, self._fitted, self._offset
        nb = len(starts)
        skews = [0.0] * nb
        seeds = [0.0] * nb
        keep = max(4, int(self.window_s / self.segment_s) + 1)
        mp = self._min_points
        hull = self._hull if self._hull_version == self._seg_version else None
        self._hull = None                 # mutated below: valid again only at the commit
        for b in range(nb):
            if b == 0 and not new_first:
                last.n += len_l[0]
                if mins_l[0] < last.d:
                    last.u, last.d = u_m[0], d_m[0]
                skews[0], seeds[0] = self._skew, self._offset
                continue
            seg = _Segment(idx_l[b], u_s[b], d_s[b])
            segs.append(seg)
            removed = []
            while len(segs) > keep:
                removed.append(segs.popleft())
            if hull is None:
                hull = _SlidingHull([s for s in list(segs)[:-1] if s.n >= mp])
            else:
                for r in removed:
                    if r.n >= mp:
                        hull.drop_first(r)
                completed = segs[-2]
                if completed.n >= mp:
                    hull.push(completed)
            if len(hull.win) >= 3:
                edge = hull.edge()
                if edge is not None and abs(edge) <= MAX_SKEW:     # as _fit
                    self._skew = edge
                    self._fitted = True
            sk = self._skew
            self._offset = min([s.d - sk * s.u for s in segs])   # as _fit
            skews[b], seeds[b] = self._skew, self._offset
            seg.n = len_l[b]
            if mins_l[b] < seg.d:
                seg.u, seg.d = u_m[b], d_m[b]

        # ---- phase B: offsets and residuals
        skew_a = np.repeat(np.array(skews), lengths)
        cand = d - skew_a * u                                   # d - skew * u
        key = np.empty(m, np.complex128)                        # running min per block:
        key.real = -np.repeat(np.arange(nb, dtype=np.float64), lengths)   # later block wins
        key.imag = cand
        off_a = np.minimum(np.minimum.accumulate(key).imag, np.repeat(np.array(seeds), lengths))
        off_b = np.concatenate(([off0], off_a[:-1]))            # offset before the point
        skew_b = np.concatenate(([skew0], skew_a[:-1]))
        res = hd - (u + off_b + skew_b * u)                     # residual as in update
        # np.minimum and min() differ only on a tie of 0.0 and -0.0, and no -0.0 occurs:
        # hd is never -0.0 ((h - h0) / NS), so d = hd - u is not, nor cand = d - skew * u
        # (x - y is -0.0 only for x = -0.0), nor the fit's s.d - skew * s.u
        bad = ~(np.abs(res) <= self.jump_s)
        if bad.any():
            segs.clear()                  # (the hull, mutated, was dropped above)
            segs.extend(seg_list)
            if last is not None:
                last.u, last.d, last.n = last_state
            self._skew, self._fitted, self._offset = skew0, fitted0, off0
            f = int(bad.argmax())
            return self._run(host, dev, i, i + f, out) if f else 0

        # ---- commit: emitted times (clamped as _emit), jitter mean, state
        t = np.rint((u + off_a + skew_a * u) * NS).astype(np.int64) + self._h0
        t = np.minimum(t, h)
        ramp = np.arange(m, dtype=np.int64)
        # t'[k] = max(t[k], t'[k-1] + 1)  <=>  t'[k] - k = running max of t[k] - k
        floor_ = np.maximum.accumulate(t - ramp)
        if self._last_out_ns is not None:
            floor_ = np.maximum(floor_, self._last_out_ns + 1)
        t_out = floor_ + ramp
        out[i:i + m] = t_out
        self.counters["samples"] += m
        self.counters["clamped"] += int(np.count_nonzero(t_out != t))
        self._last_out_ns = int(t_out[-1])
        jit = self._jitter_s
        scaled = (0.01 * res).tolist()                          # 0.01 * residual
        if jit is None:
            jit = float(res[0])
            scaled = scaled[1:]
        for c in scaled:
            jit = 0.99 * jit + c
        self._jitter_s = jit
        self._u = float(u[-1])
        self._raw_last = float(x[-1])
        self._h_last = int(h[-1])
        self._last_residual_s = float(res[-1])
        self._offset = float(off_a[-1])
        self._pending_low = 0
        self._pending_since_ns = None
        if hull is not None:
            self._hull, self._hull_version = hull, self._seg_version
        return m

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


class _SlidingHull:
    """``_hull_edge`` over a window of segment minima that slides (oldest dropped, newest
    added), kept up to date instead of rebuilt, for update_batch: the identical result, with
    the same cross products decided in the same cases (docs/timesync.md "Batch API").

    The window is in increasing u (the segments of one epoch have increasing device time), so
    ``sorted`` is the identity and the chain is Andrew's monotone chain over the window.
    Dropping the first point p0: let h1 be the chain's second vertex (never popped) and S the
    chain of the points after p0 up to h1 (a short run from scratch, ending at h1). From h1 on,
    the chain without p0 is S plus the old chain above h1, step for step, provided that every
    time the old run tested (p0, h1, p) (and kept h1) the new one keeps h1 too: the run logs,
    for each chain vertex, the points tested against it and its predecessor, and those tests
    are repeated against (S[-2], h1). If one would pop h1, the chain is rebuilt from scratch."""

    __slots__ = ("base", "hd", "hs", "hu", "logs", "pts", "win", "win_u")

    def __init__(self, segs: list) -> None:
        self.win = deque(segs)
        self.pts = deque((s.u, s.d) for s in segs)
        self.win_u = deque(s.u for s in segs)
        self.base = 0                       # serial number of win[0]
        self._rebuild()

    @staticmethod
    def _chain(points, serial: int) -> tuple[list, list, list, list]:
        """The monotone chain of (u, d) points, with each vertex's serial number and log."""
        chain: tuple[list, list, list, list] = ([], [], [], [])
        for p in points:
            _chain_add(chain, p, serial)
            serial += 1
        return chain

    def _rebuild(self) -> None:
        self.hu, self.hd, self.hs, self.logs = self._chain(self.pts, self.base)

    def push(self, seg: _Segment) -> None:
        p = (seg.u, seg.d)
        self.win.append(seg)
        self.pts.append(p)
        self.win_u.append(seg.u)
        _chain_add((self.hu, self.hd, self.hs, self.logs), p, self.base + len(self.win) - 1)

    def drop_first(self, seg: _Segment) -> None:
        if self.win[0] is not seg:
            raise AssertionError("sliding hull out of step with the segments")
        self.win.popleft()
        self.pts.popleft()
        self.win_u.popleft()
        self.base += 1
        hu, hd, hs, logs = self.hu, self.hd, self.hs, self.logs
        if len(hu) < 2:
            self._rebuild()
            return
        j1 = hs[1] - self.base                              # h1's place in the new window
        su, sd, ss, slogs = self._chain(islice(self.pts, j1 + 1), self.base)
        if len(su) >= 2:
            ox, oy, ax, ay = su[-2], sd[-2], su[-1], sd[-1]
            for x, y in logs[1]:
                if (ax - ox) * (y - oy) - (ay - oy) * (x - ox) <= 0.0:
                    self._rebuild()
                    return
            slogs[-1] = logs[1]
        else:
            slogs[-1] = []
        self.hu = su + hu[2:]
        self.hd = sd + hd[2:]
        self.hs = ss + hs[2:]
        self.logs = slogs + logs[2:]

    def edge(self) -> float | None:
        hu, hd = self.hu, self.hd
        if len(hu) < 2:
            return None
        mean_u = sum(self.win_u) / len(self.win_u)
        j = min(bisect_left(hu, mean_u, 1), len(hu) - 1)
        return (hd[j] - hd[j - 1]) / (hu[j] - hu[j - 1]) if hu[j] > hu[j - 1] else None


def _chain_add(chain: tuple[list, list, list, list], p: tuple[float, float], serial: int) -> None:
    """One step of Andrew's monotone chain: pop the vertices p makes non-convex, log p against
    the vertex that stays, append p."""
    hu, hd, hs, logs = chain
    x, y = p
    while len(hu) >= 2:
        ox, oy = hu[-2], hd[-2]
        if (hu[-1] - ox) * (y - oy) - (hd[-1] - oy) * (x - ox) <= 0.0:       # _cross <= 0
            del hu[-1], hd[-1], hs[-1], logs[-1]
        else:
            logs[-1].append(p)
            break
    hu.append(x)
    hd.append(y)
    hs.append(serial)
    logs.append([])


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


    def place_batch(self, arrival_ns, counter=None, t_sensor=None,
                    device_latency_s=None, epochs: bool = False):
        """``place`` for many samples in order: (t_ns int64, ok bool), bit-identical to the
        per-sample calls and leaving the same clock state. ok is False where ``place`` returns
        None (a duplicate); t_ns is 0 there.

        Each of counter, t_sensor, device_latency_s is None (None for every sample), a scalar
        (the same for every sample) or an array of one per sample, where a per-sample None is
        written as: counter < 0 (e.g. -1; an integer array), t_sensor NaN, device_latency_s
        NaN. Like ``place``, the counter is used when there is one and the timeline has a
        modulus, else t_sensor; with neither the sample is its arrival minus latency and does
        not touch the clock. A non-finite latency (other than NaN) raises OverflowError before
        any sample is placed. With ``epochs``, a third array: the clock epoch after each
        sample (replay restarts the alignment where it changes, Pipeline._check_epoch)."""
        arrival = np.asarray(arrival_ns)
        if arrival.dtype.kind not in "iu":
            raise TypeError(f"arrival_ns must be integer nanoseconds, not {arrival.dtype}")
        arrival = arrival.astype(np.int64, copy=False)
        if arrival.ndim != 1:
            raise ValueError("arrival_ns must be 1-D")
        n = arrival.size
        lat = np.full(n, self.latency_ns, np.int64)
        if device_latency_s is not None:
            dl = np.broadcast_to(np.asarray(device_latency_s, dtype=np.float64), (n,))
            dl = np.where(np.isnan(dl), 0.0, dl)                # None (and 0.0, -0.0) -> 0.0
            if not np.isfinite(dl).all():
                raise OverflowError("device_latency_s is infinite")
            lat += np.rint(dl * NS).astype(np.int64)            # round((lat or 0.0) * NS)
        has = np.zeros(n, np.bool_)
        device_s = np.zeros(n, np.float64)
        if counter is not None and self.modulus is not None:
            c = np.asarray(counter)
            if c.dtype.kind not in "iu":
                raise TypeError(f"counter must be integers (negative: none), not {c.dtype}")
            c = np.broadcast_to(c.astype(np.int64, copy=False), (n,))
            has = c >= 0
            device_s = np.where(has, (c % self.modulus) * self.dt, 0.0)
        if t_sensor is not None:
            ts = np.broadcast_to(np.asarray(t_sensor, dtype=np.float64), (n,))
            use = ~has & ~np.isnan(ts)
            device_s = np.where(use, ts, device_s)
            has = has | use
        t = arrival - lat
        ok = np.ones(n, np.bool_)
        ep = np.full(n, self.clock.epoch, np.int64)
        if has.any():
            tc, okc, epc = self.clock.update_batch(arrival[has], device_s[has], epochs=True)
            t[has] = np.where(okc, tc - lat[has], 0)
            ok[has] = okc
            # a sample without device time keeps the epoch of the clocked sample before it
            idx = np.flatnonzero(has)
            before = np.searchsorted(idx, np.arange(n), side="right") - 1
            ep = np.where(before >= 0, epc[np.maximum(before, 0)], ep)
        return (t, ok, ep) if epochs else (t, ok)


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

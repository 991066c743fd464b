"""Timesync cost: ``ImuTimeline.place`` per sample against ``place_batch``, in us/sample.

Streams (``gateway.timesync.simulate_arrivals``: 200 Hz STIM300-like counter wrapping at 256,
40 ppm skew, exponential scheduling delay, 1 % reader stalls of up to 20 ms):
- clean: --minutes (default 10) without dropout or host clock step, arrivals on the 1 ms USB
  poll grid (the default) and without it;
- defaults: simulate_arrivals' own faults (a 2 s dropout, longer than a counter wrap, and a
  +0.5 s host clock step);
- faulty: every 20 s one of: 2 s dropout, 0.3 s dropout, +0.5 s host clock step, -0.3 s host
  clock step, device reset (counter restarts), 0.3 s reader stall (a burst), 5 duplicates;
- t_sensor: the clean stream as device time (no counter, no wrap).
Each row checks that the batch result is identical to the per-sample one (times, mask, stats)
and reports how many samples the batch handed to the per-sample ``update``.
Best of --repeat runs each (default 5; per-sample: 3).

Run: python3 benchmarks/timesync.py [--minutes 10] [--repeat 5]
Record the numbers with the command in docs/timesync.md ("Batch API").
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from gateway.timesync import ImuTimeline, simulate_arrivals  # noqa: E402

RATE = 200.0
DT = 1.0 / RATE


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def arrays(stream) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """arrival_ns, counter, device time (s) of a simulate_arrivals stream."""
    arrival = np.array([s[0] for s in stream], np.int64)
    counter = np.array([s[1] for s in stream], np.int64)
    dt_true = DT * (1.0 + 40e-6)
    k = np.rint(np.array([s[3] for s in stream]) / dt_true)
    return arrival, counter, k * DT


def faulty(minutes: float) -> tuple[np.ndarray, np.ndarray]:
    arrival, counter, _ = arrays(simulate_arrivals(duration_s=minutes * 60.0, dropout=None,
                                                   host_step=None))
    keep = np.ones(arrival.size, bool)
    a = arrival.copy()
    c = counter.copy()
    dup = []
    for j, t in enumerate(np.arange(10.0, minutes * 60.0 - 5.0, 20.0)):
        k = int(t * RATE)
        kind = j % 7
        if kind == 0:
            keep[k:k + 400] = False                       # 2 s dropout (> one wrap)
        elif kind == 1:
            keep[k:k + 60] = False                        # 0.3 s dropout
        elif kind == 2:
            a[k:] += 500_000_000                          # host clock +0.5 s
        elif kind == 3:
            a[k:] -= 300_000_000                          # host clock -0.3 s
        elif kind == 4:
            c[k:] = (c[k:] - c[k] + 77) % 256             # device reset: counter restarts
        elif kind == 5:
            a[k:k + 60] = np.maximum(a[k:k + 60], a[k + 60])   # 0.3 s stall: a burst
        else:
            dup.extend(range(k, k + 5))                   # the same datagram twice
    idx = np.flatnonzero(keep)
    idx = np.sort(np.concatenate([idx, np.array(dup, np.int64)]), kind="stable")
    return a[idx], c[idx]


def per_sample(tl: ImuTimeline, arrival, counter, t_sensor) -> list:
    place = tl.place
    if counter is not None:
        return [place(a, k, None) for a, k in zip(arrival.tolist(), counter.tolist())]
    return [place(a, None, t) for a, t in zip(arrival.tolist(), t_sensor.tolist())]


def row(name: str, arrival, counter=None, t_sensor=None, repeat: int = 5) -> None:
    modulus = 256 if counter is not None else None
    ref_tl = ImuTimeline(RATE, modulus)
    ref = per_sample(ref_tl, arrival, counter, t_sensor)
    tl = ImuTimeline(RATE, modulus)
    fallbacks = [0]
    update = tl.clock.update

    def counting(h, d):
        fallbacks[0] += 1
        return update(h, d)

    tl.clock.update = counting
    t, ok = tl.place_batch(arrival, counter, t_sensor)
    same = (ok.tolist() == [r is not None for r in ref]
            and t[ok].tolist() == [r for r in ref if r is not None]
            and tl.clock.stats() == ref_tl.clock.stats())
    if not same:
        raise SystemExit(f"{name}: batch differs from per-sample")
    n = arrival.size
    t_one = best(lambda: per_sample(ImuTimeline(RATE, modulus), arrival, counter, t_sensor),
                 max(1, min(3, repeat)))
    t_batch = best(lambda: ImuTimeline(RATE, modulus).place_batch(arrival, counter, t_sensor), repeat)
    st = ref_tl.clock.stats()
    faults = ", ".join(f"{k} {st[k]}" for k in ("duplicates", "missing_samples", "wraps_recovered",
                                                 "clock_jumps", "clamped") if st[k])
    print(f"{name:<34} {n:>7d} {t_one / n * 1e6:>9.3f} {t_batch / n * 1e6:>9.3f} "
          f"{t_one / t_batch:>6.1f}x {t_batch * 1e3:>8.1f} ms {fallbacks[0]:>6d}  {faults or '-'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    dur = args.minutes * 60.0
    print(f"{'stream':<34} {'samples':>7} {'us/s 1by1':>9} {'us/s batch':>9} {'speed':>7} "
          f"{'batch':>11} {'update':>6}  faults")
    clean = simulate_arrivals(duration_s=dur, dropout=None, host_step=None)
    arrival, counter, t_dev = arrays(clean)
    row("clean, 1 ms USB grid", arrival, counter, repeat=args.repeat)
    a2, c2, _ = arrays(simulate_arrivals(duration_s=dur, dropout=None, host_step=None,
                                         usb_grid_s=None))
    row("clean, no USB grid", a2, c2, repeat=args.repeat)
    a3, c3, _ = arrays(simulate_arrivals(duration_s=dur))
    row("defaults: 2 s dropout, +0.5 s step", a3, c3, repeat=args.repeat)
    a4, c4 = faulty(args.minutes)
    row("faulty: an event every 20 s", a4, c4, repeat=args.repeat)
    row("clean, t_sensor (no counter)", arrival, None, t_dev, repeat=args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

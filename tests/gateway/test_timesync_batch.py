"""Batch timesync (update_batch / place_batch) is the per-sample model, bit for bit: the same
times and duplicate mask, the same counters, stats() and epoch, the same internal state (so
per-sample calls continue identically), on clean and faulty streams split at any point."""
import itertools
import math
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gateway.timesync as ts
from gateway.timesync import (
    NS,
    ClockModel,
    ImuTimeline,
    _Segment,
    _SlidingHull,
    simulate_arrivals,
)

RATE = 200.0
DT = 1.0 / RATE
STATE = ("_anchored", "_fitted", "_skew", "_last_out_ns", "_last_residual_s", "_jitter_s", "_h0",
         "_raw_last", "_u", "_h_last", "_offset", "_pending_since_ns", "_pending_low")


# ------------------------------------------------------------------ helpers
def state(cm: ClockModel) -> str:
    """Everything the model keeps, as repr: exact floats, and types (float vs np.float64)."""
    segs = [(s.index, s.u, s.d, s.n) for s in getattr(cm, "_segments", ())]
    return repr((cm.epoch, cm.counters, cm.stats(), [getattr(cm, k, "unset") for k in STATE], segs))


def place_each(tl: ImuTimeline, arrival, counter=None, t_sensor=None, lat=None) -> list:
    """Per-sample reference, with the batch conventions: counter < 0, NaN t_sensor or latency
    are None."""
    out = []
    for k, a in enumerate(arrival):
        c = None if counter is None or counter[k] < 0 else int(counter[k])
        t = None if t_sensor is None or math.isnan(t_sensor[k]) else float(t_sensor[k])
        lk = None if lat is None or math.isnan(lat[k]) else float(lat[k])
        out.append(tl.place(int(a), c, t, lk))
    return out


def cut(v, lo: int, hi: int):
    return None if v is None else v[lo:hi]


def as_lists(t: np.ndarray, ok: np.ndarray) -> list:
    assert t.dtype == np.int64 and ok.dtype == np.bool_
    assert (t[~ok] == 0).all()
    return [int(v) if k else None for v, k in zip(t.tolist(), ok.tolist())]


def stream(n, seed=3, skew_ppm=30.0, jitter_s=200e-6, stall_p=0.01, grid_s=None, t0=1.7e9):
    """(arrival_ns, counter, t_sensor) of a 200 Hz device, jittered, with reader stalls."""
    rng = random.Random(seed)
    arrival, stall_until = [], 0.0
    for k in range(n):
        a = t0 + k * DT * (1 + skew_ppm * 1e-6) + rng.expovariate(1 / jitter_s)
        if grid_s:
            a = math.ceil(a / grid_s) * grid_s
        if rng.random() < stall_p:
            stall_until = max(stall_until, a + rng.uniform(0.0, 0.020))
        arrival.append(round(max(a, stall_until) * NS))
    k = np.arange(n)
    return np.array(arrival, np.int64), k % 256, 1000.0 + k * DT


def continuation(tl_a: ImuTimeline, tl_b: ImuTimeline, arrival, counter, t_sensor=None) -> None:
    """Both timelines go on per sample: the same outputs and the same final state."""
    n = len(arrival)
    last = int(max(arrival[-1] if n else 0, tl_a.clock._last_out_ns or 0, 17 * 10 ** 17))
    more_a, more_c, more_t = stream(400, seed=99)
    more_a = more_a - more_a[0] + last + 5_000_000
    if counter is not None:
        more_c = (more_c + (int(counter[-1]) + 1 if n else 0)) % 256
    else:
        more_c = None
    if t_sensor is not None:
        start = float(t_sensor[-1]) + DT if n and not math.isnan(t_sensor[-1]) else 0.0
        more_t = more_t - more_t[0] + start
    else:
        more_t = None
    assert place_each(tl_a, more_a, more_c, more_t) == place_each(tl_b, more_a, more_c, more_t)
    assert state(tl_a.clock) == state(tl_b.clock)


def check(arrival, counter=None, t_sensor=None, lat=None, modulus=256, splits=(), **kw):
    """Per sample vs batch (split at `splits`): identical times, mask, state, continuation.
    Returns stats() at the end of the stream (what the stream exercised)."""
    ref = ImuTimeline(RATE, modulus, **kw)
    want = place_each(ref, arrival, counter, t_sensor, lat)
    tl = ImuTimeline(RATE, modulus, **kw)
    got = []
    bounds = [0, *sorted(splits), len(arrival)]
    for lo, hi in itertools.pairwise(bounds):
        got += as_lists(*tl.place_batch(arrival[lo:hi], cut(counter, lo, hi), cut(t_sensor, lo, hi),
                                        cut(lat, lo, hi)))
    assert got == want
    assert tl.clock.counters == ref.clock.counters and tl.clock.stats() == ref.clock.stats()
    assert tl.clock.epoch == ref.clock.epoch
    assert state(tl.clock) == state(ref.clock)
    stats = ref.clock.stats()
    continuation(ref, tl, arrival, counter, t_sensor)
    return stats


@pytest.fixture
def update_calls(monkeypatch):
    """How many samples the batch handed to the per-sample ClockModel.update."""
    calls = []
    real = ClockModel.update

    def counting(self, host_ns, device_s):
        calls.append(host_ns)
        return real(self, host_ns, device_s)

    monkeypatch.setattr(ClockModel, "update", counting)
    return calls


def sim_arrays(**kw):
    s = simulate_arrivals(**kw)
    return np.array([x[0] for x in s], np.int64), np.array([x[1] for x in s], np.int64)


# ------------------------------------------------------------------ streams
@pytest.mark.parametrize("grid_s", [None, 0.001])
@pytest.mark.parametrize("seed", [1, 2])
def test_clean_jittered_stream(grid_s, seed):
    arrival, counter, _ = stream(6000, seed=seed, grid_s=grid_s, jitter_s=300e-6)
    st_ = check(arrival, counter)
    c = st_
    assert c["samples"] == 6000 and c["clock_jumps"] == 0 and c["duplicates"] == 0
    assert st_["skew_ppm"] is not None      # the fit ran (many segments)


def test_clean_stream_is_vectorised(update_calls):
    arrival, counter, _ = stream(6000, seed=4)
    _, ok = ImuTimeline(RATE, 256).place_batch(arrival, counter)
    assert ok.all()
    assert len(update_calls) == 1                          # only the anchoring sample


def test_simulate_arrivals_defaults(update_calls):
    arrival, counter = sim_arrays()                        # 2 s dropout, +0.5 s host step
    st_ = check(arrival, counter)
    c = st_
    assert c["missing_samples"] == 400 and c["wraps_recovered"] >= 1 and c["clock_jumps"] == 1
    update_calls.clear()
    ImuTimeline(RATE, 256).place_batch(arrival, counter)
    # per sample: the anchor, the sample after the dropout, the 0.5 s of late samples before
    # the host step is confirmed; everything else vectorised
    assert 100 <= len(update_calls) <= 110


def test_simulate_arrivals_without_grid_split_in_blocks():
    arrival, counter = sim_arrays(usb_grid_s=None, seed=5)
    st_ = check(arrival, counter, splits=range(1000, len(arrival), 1000))
    assert st_["clock_jumps"] == 1


def test_bursts_after_reader_stalls():
    arrival, counter, _ = stream(4000, seed=6)
    for k0, length in ((1500, 60), (2500, 3), (3000, 150)):   # 0.3 s, 15 ms, 0.75 s stalls
        arrival[k0:k0 + length] = np.maximum(arrival[k0:k0 + length], arrival[k0 + length])
    st_ = check(arrival, counter, splits=(1530, 3050))
    # the burst samples are up to 0.75 s late (per-sample path) but host time does not advance
    # over them: not a jump
    assert st_["clock_jumps"] == 0
    assert st_["skew_ppm"] is not None


def test_duplicates():
    arrival, counter, _ = stream(3000, seed=7)
    idx = np.sort(np.concatenate([np.arange(3000), [10, 700, 700, 1800, 2999]]), kind="stable")
    arrival, counter = arrival[idx] + np.r_[0, np.diff(idx) == 0] * 1000, counter[idx]
    st_ = check(arrival, counter)
    assert st_["duplicates"] == 5
    _, ok = ImuTimeline(RATE, 256).place_batch(arrival, counter)
    assert np.flatnonzero(~ok).tolist() == [11, 702, 703, 1804, 3004]


@pytest.mark.parametrize("lost, expect", [
    (1, {"missing_samples": 1, "wraps_recovered": 0, "clock_jumps": 0}),
    (100, {"missing_samples": 100, "wraps_recovered": 0, "clock_jumps": 0}),
    (254, {"missing_samples": 254, "wraps_recovered": 0, "clock_jumps": 0}),
    (255, {"missing_samples": 255, "wraps_recovered": 1, "duplicates": 0}),  # same counter again
    (256, {"duplicates": 0, "clock_jumps": 1}),              # one step on: late, then re-anchor
    (300, {"missing_samples": 300, "wraps_recovered": 1, "clock_jumps": 0}),
    (600, {"missing_samples": 600, "wraps_recovered": 2, "clock_jumps": 0})])
def test_counter_wraps_and_gaps(lost, expect):
    arrival, counter, _ = stream(4000, seed=8)
    keep = np.r_[0:2000, 2000 + lost:4000]
    st_ = check(arrival[keep], counter[keep], splits=(1990, 2001))
    assert {k: st_[k] for k in expect} == expect


def test_device_reset_between_batches():
    arrival, counter, _ = stream(3000, seed=9)
    counter = counter.copy()
    counter[2000:] = (np.arange(1000) + 77) % 256            # the device restarted
    ref = ImuTimeline(RATE, 256)
    want = place_each(ref, arrival[:2000], counter[:2000])
    ref.clock.reset()
    want += place_each(ref, arrival[2000:], counter[2000:])
    tl = ImuTimeline(RATE, 256)
    got = as_lists(*tl.place_batch(arrival[:2000], counter[:2000]))
    tl.clock.reset()
    got += as_lists(*tl.place_batch(arrival[2000:], counter[2000:]))
    assert got == want and state(tl.clock) == state(ref.clock)
    assert tl.clock.epoch == 1 and tl.clock.counters["resets"] == 1
    continuation(ref, tl, arrival, counter)


def test_device_reset_within_a_batch():
    arrival, counter, _ = stream(3000, seed=10)
    counter = counter.copy()
    counter[2000:] = (np.arange(1000) + 77) % 256
    assert check(arrival, counter)["clock_jumps"] == 1


@pytest.mark.parametrize("step_s", [-0.3, -0.06, 0.5, 2.0])
def test_host_clock_steps(step_s):
    arrival, counter, _ = stream(4000, seed=11)
    arrival[2500:] += round(step_s * NS)
    st_ = check(arrival, counter, splits=(2400, 2501, 2600))
    assert st_["clock_jumps"] == 1 and st_["epoch"] == 1


def test_t_sensor_timeline():
    arrival, _, t_sensor = stream(4000, seed=12)
    t_sensor = t_sensor.copy()
    t_sensor[3000:] -= 990.0                                 # device clock went backwards
    keep = np.r_[0:1000, 1100:4000]                          # a gap (counted, no wraps)
    idx = np.sort(np.concatenate([keep, [500, 2500]]), kind="stable")     # and duplicates
    st_ = check(arrival[idx], None, t_sensor[idx], modulus=None)
    c = st_
    assert c["missing_samples"] == 100 and c["duplicates"] == 2 and c["clock_jumps"] == 1


def test_t_sensor_used_where_counter_is_missing_and_neither():
    arrival, counter, t_sensor = stream(2000, seed=13)
    counter = counter.copy()
    t_sensor = t_sensor.copy()
    t_sensor[:] = np.nan
    counter[700:720] = -1                                    # no counter ...
    t_sensor[700:710] = (np.arange(700, 710)) * DT           # ... device time for some
    lat = np.random.default_rng(13).uniform(0.0, 0.002, 2000)    # device latency, rounded to ns
    lat[::7] = np.nan                                        # no device latency
    check(arrival, counter, t_sensor, lat, latency_s=0.001)
    tl = ImuTimeline(RATE, 256, latency_s=0.001)
    t, _ = tl.place_batch(arrival, counter, t_sensor, lat)
    # neither counter nor t_sensor: arrival minus latency (1 ms, + the device's where given)
    assert t[710:720].tolist() == [int(a) - 1_000_000 - (0 if k % 7 == 0 else round(lat[k] * NS))
                                   for k, a in zip(range(710, 720), arrival[710:720])]
    assert tl.clock.counters["samples"] == 1990


def test_no_device_time_is_arrival_minus_latency_and_leaves_the_clock():
    tl = ImuTimeline(RATE, 256, latency_s=0.001)
    arrival = np.array([10 * NS, 11 * NS, 12 * NS], np.int64)
    t, ok = tl.place_batch(arrival, np.array([-1, -1, -1]), np.full(3, np.nan), [0.0005, np.nan, 0.0])
    assert ok.all() and t.tolist() == [10 * NS - 1_500_000, 11 * NS - 1_000_000, 12 * NS - 1_000_000]
    assert tl.clock.counters["samples"] == 0 and not tl.clock._anchored


def test_counter_ignored_without_modulus_and_scalar_arguments():
    arrival, counter, t_sensor = stream(1500, seed=14)
    ref = ImuTimeline(RATE, None)
    want = [ref.place(int(a), int(c), float(t), 0.0002) for a, c, t in zip(arrival, counter, t_sensor)]
    tl = ImuTimeline(RATE, None)
    assert as_lists(*tl.place_batch(arrival, counter, t_sensor, 0.0002)) == want
    assert state(tl.clock) == state(ref.clock)


def test_reference_style_clock_wraps_at_midnight():
    # 10 Hz time of day, wrapping at 24 h, through ClockModel.update_batch directly
    rng = random.Random(15)
    n = 3000
    host = np.array([round((1.7e9 + k * 0.1 + rng.uniform(0, 0.004)) * NS) for k in range(n)], np.int64)
    dev = (86400.0 - 150.0 + np.arange(n) * 0.1) % 86400.0
    ref, cm = (ClockModel(0.1, 86400.0, 60.0, 5.0, 0.05) for _ in range(2))
    want = [ref.update(int(h), float(d)) for h, d in zip(host, dev)]
    assert as_lists(*cm.update_batch(host, dev)) == want
    assert state(cm) == state(ref) and ref.stats()["skew_ppm"] is not None


def test_empty_batch_and_errors():
    tl = ImuTimeline(RATE, 256)
    before = state(tl.clock)
    t, ok = tl.place_batch(np.array([], np.int64), np.array([], np.int64))
    assert t.size == 0 and ok.size == 0 and state(tl.clock) == before
    with pytest.raises(TypeError):
        tl.place_batch(np.array([1.0e18]), np.array([1]))
    with pytest.raises(ValueError):
        tl.clock.update_batch(np.array([1, 2], np.int64), np.array([0.0]))
    with pytest.raises(OverflowError):
        tl.place_batch(np.array([NS], np.int64), None, None, [np.inf])
    assert state(tl.clock) == before


def test_rollback_when_the_prescreen_misses(monkeypatch):
    """With the pre-screen off, out-of-line samples are found by the exact residual check in
    the middle of a run: the run is rolled back and redone up to them."""
    monkeypatch.setattr(ts, "_NEAR", 1e9)
    runs = []
    real = ClockModel._run

    def logging_run(self, host, dev, i, end, out):
        done = real(self, host, dev, i, end, out)
        runs.append((i, end, done))
        return done

    monkeypatch.setattr(ClockModel, "_run", logging_run)
    arrival, counter = sim_arrays()
    check(arrival, counter)
    redone = [(i, end, done) for i, end, done in runs
              if 0 < done < end - i and (i, i + done, done) in runs]
    assert redone                                   # the outer run returned the inner one's count


# ------------------------------------------------------------------ random streams
def perturbed(n, seed, kinds, t_sensor_mode):
    rng = np.random.default_rng(seed)
    arrival, counter, t_sensor = stream(n, seed=seed, grid_s=0.001 if seed % 2 else None,
                                        jitter_s=float(rng.choice([50e-6, 300e-6, 3e-3])),
                                        skew_ppm=float(rng.uniform(-100, 100)))
    counter, t_sensor = counter.copy(), t_sensor.copy()
    keep = np.ones(n, bool)
    extra = []
    for kind, where, size in kinds:
        k = int(where * (n - 1))
        if kind == "drop":
            keep[k:k + size] = False
        elif kind == "dup":
            extra += [k] * (1 + size % 3)
        elif kind == "stall":
            hi = min(n - 1, k + size)
            arrival[k:hi] = np.maximum(arrival[k:hi], arrival[hi])
        elif kind == "host_step":
            arrival[k:] += (size - 300) * 3_000_000             # -0.9 s .. +0.9 s
        elif kind == "reset":
            counter[k:] = (counter[k:] - counter[k] + size) % 256
            t_sensor[k:] += -t_sensor[k] + size * 0.37
        elif kind == "late":
            arrival[k] += size * 1_000_000                      # one sample 0..600 ms late
        elif kind == "early":
            arrival[k:k + 1 + size % 4] -= 60_000_000 + size * 100_000   # below the line
    idx = np.sort(np.concatenate([np.flatnonzero(keep), np.array(extra, np.int64)]), kind="stable")
    if t_sensor_mode:
        return arrival[idx], None, t_sensor[idx]
    return arrival[idx], counter[idx], None


KINDS = st.sampled_from(["drop", "dup", "stall", "host_step", "reset", "late", "early"])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(2, 2500), seed=st.integers(0, 10_000),
       kinds=st.lists(st.tuples(KINDS, st.floats(0, 1), st.integers(0, 600)), max_size=6),
       t_sensor_mode=st.booleans(), cuts=st.lists(st.floats(0, 1), max_size=6),
       modes=st.lists(st.sampled_from(["batch", "each", "reset"]), min_size=7, max_size=7),
       prescreen=st.booleans())
def test_random_streams_split_anywhere(n, seed, kinds, t_sensor_mode, cuts, modes, prescreen):
    """Random faults, random split points; each piece by batch or per sample, with or without a
    reset() before it; the pre-screen on or off (off: the exact check and rollback decide)."""
    arrival, counter, t_sensor = perturbed(n, seed, kinds, t_sensor_mode)
    modulus = None if t_sensor_mode else 256
    bounds = [0, *sorted({int(c * len(arrival)) for c in cuts}), len(arrival)]
    ref = ImuTimeline(RATE, modulus)
    tl = ImuTimeline(RATE, modulus)
    near = ts._NEAR
    ts._NEAR = near if prescreen else 1e9
    try:
        for (lo, hi), mode in zip(itertools.pairwise(bounds), modes):
            if mode == "reset":
                ref.clock.reset()
                tl.clock.reset()
            args = (arrival[lo:hi], cut(counter, lo, hi), cut(t_sensor, lo, hi))
            want, raised = attempt(place_each, ref, *args)
            if mode == "each":
                got, got_raised = attempt(place_each, tl, *args)
            else:
                got, got_raised = attempt(lambda *a: as_lists(*tl.place_batch(*a)), *args)
            assert got_raised == raised and got == want
            assert state(tl.clock) == state(ref.clock)
            if raised:
                return
    finally:
        ts._NEAR = near
    continuation(ref, tl, arrival, counter, t_sensor)


def attempt(fn, *args):
    """(result, None), or (None, exception type) where the per-sample model itself fails: a
    stall of about 1 s at the start of a stream fits skew = -1 (all its samples arrive at one
    host time), and the next wrap inference divides by 1 + skew. The batch must fail alike,
    from the same state."""
    try:
        return fn(*args), None
    except ArithmeticError as exc:
        return None, type(exc)


# ------------------------------------------------------------------ the sliding hull
def reference_chain(pts):
    """gateway.timesync._hull_edge's chain, verbatim (sorted, _cross <= 0 pops)."""
    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    hull = []
    for p in sorted(pts):
        while len(hull) >= 2 and cross(hull[-2], hull[-1], p) <= 0.0:
            hull.pop()
        hull.append(p)
    return hull


POINTS = st.one_of(
    st.lists(st.tuples(st.integers(-3, 3), st.integers(-3, 3)), min_size=1, max_size=30),  # collinear, ties
    st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=1, max_size=30))


@settings(max_examples=400, deadline=None)
@given(steps=POINTS, window=st.integers(1, 12), slope=st.sampled_from([0.0, 1e-5, 1 / 3, 0.7, -2.0]),
       noise=st.sampled_from([1e-4, 1e-9, 1e-15, 1e-16, 0.0]))
def test_sliding_hull_is_the_rebuilt_hull(steps, window, slope, noise):
    """Sliding a window over points (increasing u, near a line; noise down to rounding level,
    where cross products of nearly collinear points decide by their rounding) gives the chain
    and the edge that _hull_edge computes from scratch, at every step."""
    segs = []
    for k, (du, dd) in enumerate(steps):
        u = k * 0.5 + 0.01 + du * 1e-3
        segs.append(_Segment(k, u, slope * u + dd * noise))
    hull = _SlidingHull(segs[:1])
    for k in range(1, len(segs) + window):
        if k < len(segs):
            hull.push(segs[k])
        if len(hull.win) > window or k >= len(segs):
            if not hull.win:
                break
            hull.drop_first(hull.win[0])
        pts = [(s.u, s.d) for s in hull.win]
        assert list(zip(hull.hu, hull.hd)) == reference_chain(pts)
        if len(pts) >= 3:
            assert hull.edge() == ts._hull_edge(list(hull.win))


def test_sliding_hull_on_collinear_points():
    # exactly collinear: every point pops its predecessor (cross product 0)
    segs = [_Segment(k, float(k), 0.0) for k in range(6)]
    hull = _SlidingHull(segs[:5])
    assert hull.hu == [0.0, 4.0]
    hull.drop_first(segs[0])
    hull.push(segs[5])
    assert list(zip(hull.hu, hull.hd)) == reference_chain([(s.u, s.d) for s in segs[1:]])
    with pytest.raises(AssertionError):
        hull.drop_first(segs[0])                             # not the window's first point


def test_sliding_hull_rebuilds_where_rounding_breaks_the_shortcut(monkeypatch):
    # nearly collinear (slope 1/3, rounding-level noise): without the first point, a test the
    # old chain passed fails against the new chain's last edge, so the chain is rebuilt
    pts = [(0.010690849187403232, 0.0035636163958010455), (0.5095013746785703, 0.16983379155952344),
           (1.009884628067398, 0.3366282093557993), (1.5099432508301927, 0.5033144169433975),
           (2.0101382254790483, 0.6700460751596827), (2.509622892002, 0.8365409640006667)]
    segs = [_Segment(k, u, d) for k, (u, d) in enumerate(pts)]
    rebuilds = []
    real = _SlidingHull._rebuild
    hull = _SlidingHull(segs)
    monkeypatch.setattr(_SlidingHull, "_rebuild", lambda self: rebuilds.append(1) or real(self))
    hull.drop_first(segs[0])
    assert rebuilds
    assert list(zip(hull.hu, hull.hd)) == reference_chain(pts[1:])


def test_epochs_give_the_epoch_after_each_sample():
    """place_batch(epochs=True): what ``clock.epoch`` reads after each per-sample place (the
    default stream steps the host clock by 0.5 s: a re-anchoring mid-batch)."""
    arrival, counter = sim_arrays()
    tl_each, tl_batch = ImuTimeline(200.0, 256), ImuTimeline(200.0, 256)
    want = []
    for h, c in zip(arrival.tolist(), counter.tolist()):
        tl_each.place(h, c, None)
        want.append(tl_each.clock.epoch)
    t, ok, epochs = tl_batch.place_batch(arrival, counter, epochs=True)
    assert epochs.tolist() == want and max(want) >= 1
    t2, ok2 = ImuTimeline(200.0, 256).place_batch(arrival, counter)
    assert np.array_equal(t, t2) and np.array_equal(ok, ok2)

"""Clock model: jitter removed, wraps and gaps survived, jumps re-anchored; measured vs truth."""
import random

import pytest

from gateway.timesync import (NS, ClockModel, ImuTimeline, ReferenceTimeline, measure_pty,
                              measure_synthetic)

DT = 0.005


def stream(n, t0=1.7e9, skew_ppm=30.0, seed=3, jitter_s=200e-6, skip=()):
    """(arrival_ns, counter, truth_ns) for a 200 Hz counter that wraps at 256."""
    rng = random.Random(seed)
    for k in range(n):
        if k in skip:
            continue
        truth = t0 + k * DT * (1 + skew_ppm * 1e-6)
        yield round((truth + rng.expovariate(1 / jitter_s)) * NS), k % 256, round(truth * NS)


def run(tl, items):
    return [(tl.place(a, c, None), truth) for a, c, truth in items]


def errors_us(pairs, start=0):
    return [abs(t - truth) / 1e3 for t, truth in pairs[start:] if t is not None]


def test_synthetic_without_usb_grid_error_is_microseconds():
    r = measure_synthetic(usb_grid_s=None)
    assert r["settled"]["p99_us"] < 50, r
    assert r["raw_arrival"]["p99_us"] > 1000, r          # what the model removes
    c = r["counters"]
    assert c["missing_samples"] == 400 and c["wraps_recovered"] >= 1
    assert c["clock_jumps"] == 1 and abs(c["skew_ppm"] - 40.0) < 2.0


def test_synthetic_with_usb_grid_error_stays_within_one_poll_period():
    r = measure_synthetic(usb_grid_s=0.001)
    assert r["settled"]["max_us"] < 1200, r
    assert r["raw_arrival"]["p99_us"] > 5000, r


def test_loss_of_300_samples_is_recovered_from_host_time():
    tl = ImuTimeline(200.0, 256)
    pairs = run(tl, stream(4000, skip=range(2000, 2300)))
    assert tl.clock.counters["missing_samples"] == 300 and tl.clock.counters["wraps_recovered"] == 1
    assert tl.clock.counters["clock_jumps"] == 0
    assert max(errors_us(pairs, 1500)) < 100


def test_loss_of_exactly_one_wrap_reanchors_on_the_host_clock():
    # 256 lost datagrams leave the counter one step on: indistinguishable, sample by sample,
    # from a reader stall; the persistent lateness then re-anchors the timeline (0.5 s)
    tl = ImuTimeline(200.0, 256)
    pairs = run(tl, stream(4000, skip=range(2000, 2256)))
    assert tl.clock.counters["duplicates"] == 0 and tl.clock.counters["clock_jumps"] == 1
    assert max(errors_us(pairs, 2000 + 150)) < 300


def test_repeated_counter_is_a_duplicate():
    tl = ImuTimeline(200.0, 256)
    items = list(stream(50))
    a, c, _ = items[20]
    run(tl, items[:21])
    assert tl.place(a + 1000, c, None) is None
    assert tl.clock.counters["duplicates"] == 1


def test_device_reset_reanchors_and_time_stays_on_host_clock():
    tl = ImuTimeline(200.0, 256)
    items = list(stream(3000))
    # the device restarts at sample 2000: its counter starts again at 0 (an arbitrary jump)
    items = items[:2000] + [(a, (k - 2000 + 77) % 256, t) for k, (a, _, t) in enumerate(items[2000:], 2000)]
    pairs = run(tl, items)
    assert tl.clock.counters["clock_jumps"] == 1 and tl.clock.epoch == 1
    assert max(errors_us(pairs, 2000 + 400)) < 300  # re-learnt within 2 s, on the host clock


def test_stall_burst_is_not_a_jump():
    tl = ImuTimeline(200.0, 256)
    items = list(stream(3000))
    # the reader is descheduled for 0.3 s at sample 1500: 60 samples arrive together
    burst = items[1560][0]
    items = [(max(a, burst) if 1500 <= k < 1560 else a, c, t) for k, (a, c, t) in enumerate(items)]
    pairs = run(tl, items)
    assert tl.clock.counters["clock_jumps"] == 0
    assert max(errors_us(pairs, 1000)) < 100        # the burst samples are placed right too


def test_output_is_strictly_increasing_and_never_after_arrival():
    tl = ImuTimeline(200.0, 256)
    items = list(stream(2000, jitter_s=3e-3))
    out = [tl.place(a, c, None) for a, c, _ in items]
    assert all(b > a for a, b in zip(out, out[1:]))
    assert all(t <= a for t, (a, _, _) in zip(out, items))


def test_latencies_are_removed():
    tl = ImuTimeline(200.0, None, latency_s=0.001)
    assert tl.place(10 * NS, None, None, device_latency_s=0.0005) == 10 * NS - 1_500_000
    ref = ReferenceTimeline(10.0, latency_s=0.010)
    assert ref.place(5 * NS, None) == 5 * NS - 10_000_000


def test_reference_with_device_clock_is_dejittered():
    ref = ReferenceTimeline(10.0, latency_s=0.0)
    rng = random.Random(5)
    errs = []
    for k in range(600):                         # 60 s of 10 Hz, device time of day
        truth = 1.7e9 + k * 0.1
        arrival = round((truth + rng.uniform(0, 0.004)) * NS)
        t = ref.place(arrival, (43200.0 + k * 0.1) % 86400.0)
        if k > 100:
            errs.append(abs(t - truth * NS) / 1e3)
    assert max(errs) < 500                        # raw arrival error goes up to 4000 us


def test_t_sensor_going_backwards_reanchors():
    cm = ClockModel(DT, None)
    for k in range(100):
        cm.update(round((1.7e9 + k * DT) * NS), 1000.0 + k * DT)
    cm.update(round((1.7e9 + 100 * DT) * NS), 3.0)
    assert cm.counters["clock_jumps"] == 1


def test_real_pty_arrivals():
    r = measure_pty(duration_s=4.0, settle_s=2.0)
    assert r["settled"]["n"] > 300
    assert r["counters"]["clock_jumps"] == 0 and r["counters"]["missing_samples"] == 0
    assert r["settled"]["p99_us"] < 2000, r


@pytest.mark.parametrize("burst_s", [0.3, 1.0, 3.0])
def test_a_burst_at_the_start_is_not_taken_for_a_clock_rate(burst_s):
    """Bytes waiting in the serial buffer at open reach the gateway at one host time: their
    segment minima lie on a line of slope -1. Taken as the skew, that broke the timeline for
    good (skew -1e6 ppm, a clock jump every few segments). Now: no jump, 5 ms steps, and the
    true 40 ppm skew found once the live samples fill the window."""
    import numpy as np
    from gateway.timesync import ImuTimeline
    ns, h0, skew = 10**9, 1_700_000_000 * 10**9, 40e-6
    n_burst = int(burst_s * 200)
    arrival = [h0] * n_burst + [h0 + round((k - n_burst + 1) * 0.005 * (1 + skew) * ns) + 100_000
                                for k in range(n_burst, n_burst + 12000)]
    counter = [k % 256 for k in range(len(arrival))]
    each, batch = ImuTimeline(200.0, 256), ImuTimeline(200.0, 256)
    t = [each.place(a, c, None) for a, c in zip(arrival, counter)]
    tb, ok = batch.place_batch(np.array(arrival, np.int64), np.array(counter, np.int64))
    assert ok.all() and tb.tolist() == t                      # the batch path agrees, bit for bit
    st = each.clock.stats()
    assert st["clock_jumps"] == 0 and st["epoch"] == 0
    steps = np.diff(np.array(t[-2000:], np.int64))
    assert np.all(np.abs(steps - 5_000_200) <= 2), (steps.min(), steps.max())
    assert abs(st["skew_ppm"] - 40.0) < 2.0, st

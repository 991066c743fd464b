"""AlignmentEngine.add_block against the calls it stands for, made one after the other."""
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from align.engine import AlignmentEngine
from align.evaluation import EPOCH_NS, make_config
from align.simulator import Scenario, Simulator

S85 = replace(Scenario(), lat_deg=89.9)
CFG = dict(coarse_s=20.0, fine_s=200.0, fine_min_s=10.0)
ATTITUDE = ("q_b_to_G", "q_b_to_e", "roll_deg", "pitch_deg", "heading_grid_deg", "heading_true_deg")


def _stream(duration_s, seed=3, lat=89.9):
    """(t_ns, dtheta, dv) and reference events [(k, item)] positioned by arrival (+10 ms)."""
    sim = Simulator(replace(S85, lat_deg=lat), seed)
    imu, ref = sim.imu(0.0, duration_s), sim.reference(0.0, duration_s)
    t = EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64)
    events = []
    for j in range(len(ref.t_valid)):
        tv = EPOCH_NS + int(round(ref.t_valid[j] * 1e9))
        k = int(np.searchsorted(t, tv + 10_000_000, side="right"))
        events.append((k, ("ref", tv, float(ref.roll_deg[j]), float(ref.pitch_deg[j]),
                           float(ref.heading_true_deg[j]), None)))
    return t, imu.dtheta_s.copy(), imu.dv_s.copy(), events


def _with_states(events, n, every=20, extra=()):
    marks = [(k, ("state",)) for k in range(0, n + 1, every)] + list(extra)
    return sorted(events + marks, key=lambda e: (e[0], e[1][0] == "state"))


def _one_by_one(eng, t, th, dv, events):
    """The reference: add_imu per sample, add_reference, restart and state() in order."""
    out, done = [], 0
    for k, item in events:
        for i in range(done, k):
            eng.add_imu(t[i], th[i], dv[i])
        done = max(done, k)
        if item[0] == "ref":
            eng.add_reference(*item[1:])
        elif item[0] == "restart":
            eng.restart()
        else:
            out.append((eng.state().to_dict(), eng.counters["restarts"]))
    for i in range(done, len(t)):
        eng.add_imu(t[i], th[i], dv[i])
    return out


def _in_blocks(eng, t, th, dv, events, block=200):
    """add_block per `block` samples, each with its share of the events."""
    out, pos = [], 0
    for a in range(0, len(t) + block, block):
        b = min(a + block, len(t))
        if a > len(t):
            break
        mine = []
        while pos < len(events) and (events[pos][0] < b or (b == len(t) and events[pos][0] <= b)):
            k, item = events[pos]
            mine.append((k - a, item))
            pos += 1
        out += eng.add_block(t[a:b], th[a:b], dv[a:b], mine)
    eng.resolve_states()
    return [(st.to_dict(), restarts) for st, restarts in out]


def _assert_same(ours, ref):
    assert len(ours) == len(ref)
    for (a, ra), (b, rb) in zip(ours, ref):
        assert ra == rb
        assert a.keys() == b.keys()
        for key in a:
            if key in ATTITUDE and a[key] is not None:
                assert b[key] is not None, key
                diff = np.asarray(a[key]) - np.asarray(b[key])
                if key.startswith("heading"):
                    diff = (diff + 180.0) % 360.0 - 180.0
                assert np.max(np.abs(diff)) < 1e-9, (key, a[key], b[key])
            else:
                assert a[key] == b[key], (key, a[key], b[key])


def _both(t, th, dv, events, cfg=CFG, block=200, lat=89.9):
    sc = replace(S85, lat_deg=lat)
    ref_eng, blk_eng = AlignmentEngine(make_config(sc, **cfg)), AlignmentEngine(make_config(sc, **cfg))
    ref = _one_by_one(ref_eng, t, th, dv, events)
    ours = _in_blocks(blk_eng, t, th, dv, events, block)
    return ref_eng, blk_eng, ref, ours


def test_block_states_equal_the_one_by_one_states_through_every_phase():
    t, th, dv, events = _stream(90.0)
    ref_eng, blk_eng, ref, ours = _both(t, th, dv, _with_states(events, len(t)))
    phases = {st["phase"] for st, _ in ref}
    assert {"waiting", "coarse", "fine", "aligned"} <= phases, phases
    _assert_same(ours, ref)
    assert blk_eng.counters == ref_eng.counters
    assert blk_eng.unresolved_states == 0


@pytest.mark.parametrize("block", [1, 7, 400, 5000])
def test_any_block_size_gives_the_same_states(block):
    t, th, dv, events = _stream(40.0, seed=5)
    _, _, ref, ours = _both(t, th, dv, _with_states(events, len(t), every=13), block=block)
    _assert_same(ours, ref)


def test_states_of_a_block_wait_for_the_next_filter_step():
    t, th, dv, events = _stream(30.0)
    eng = AlignmentEngine(make_config(S85, **CFG))
    eng.add_block(t[:5000], th[:5000], dv[:5000])            # past the coarse phase
    got = eng.add_block(t[5000:5010], th[5000:5010], dv[5000:5010], [(10, ("state",))])
    st = got[0][0]
    assert st.phase == "fine" and eng.unresolved_states == 1 and st.roll_deg is None
    eng.resolve_states()
    assert eng.unresolved_states == 0 and st.roll_deg is not None and st.q_b_to_e is not None


def test_bad_samples_gaps_and_restarts_in_a_block_follow_the_general_path():
    t, th, dv, events = _stream(70.0, seed=7)
    th[3000] = np.nan                                          # rejected
    dv[3500] = 1e3                                             # out of range
    t[6000] = t[5999] - 1_000_000                              # one sample out of order
    keep = np.ones(len(t), bool)
    keep[8000:8003] = False                                    # a bridged gap
    keep[10000:10300] = False                                  # 1.5 s: restarts the alignment
    idx = np.flatnonzero(keep)
    remap = np.searchsorted(idx, [k for k, _ in events])
    events = [(int(k), item) for k, (_, item) in zip(remap, events)]
    t, th, dv = t[keep], th[keep], dv[keep]
    extra = [(2500, ("restart",))]                             # an operator restart
    ref_eng, blk_eng, ref, ours = _both(t, th, dv, _with_states(events, len(t), extra=extra))
    _assert_same(ours, ref)
    assert blk_eng.counters == ref_eng.counters
    c = ref_eng.counters
    assert c["imu_rejected"] == 2 and c["imu_out_of_order"] >= 1 and c["restarts"] == 2
    assert c["imu_gaps_bridged"] >= 1


def test_a_failed_alignment_gives_the_same_states():
    t, th, dv, events = _stream(60.0, lat=90.0)
    cfg = dict(CFG, method="conventional")                     # tan L overflows at the pole
    _, _, ref, ours = _both(t, th, dv, _with_states(events, len(t)), cfg=cfg, lat=90.0)
    assert ref[-1][0]["phase"] == "failed"
    _assert_same(ours, ref)


def test_phase_change_attitudes_only_where_the_phase_changes():
    t, th, dv, events = _stream(90.0)
    ev = _with_states(events, len(t))
    ref_eng, lazy = AlignmentEngine(make_config(S85, **CFG)), AlignmentEngine(make_config(S85, **CFG))
    ref = _one_by_one(ref_eng, t, th, dv, ev)
    got, pos = [], 0
    for a in range(0, len(t), 200):
        b = min(a + 200, len(t))
        mine = []
        while pos < len(ev) and (ev[pos][0] < b or (b == len(t) and ev[pos][0] <= b)):
            mine.append((ev[pos][0] - a, ev[pos][1]))
            pos += 1
        got += lazy.add_block(t[a:b], th[a:b], dv[a:b], mine, attitude="phase changes")
    lazy.resolve_states()
    assert lazy.counters == ref_eng.counters and len(got) == len(ref)
    previous = None
    for (st, _), (want, _) in zip(got, ref):
        d = st.to_dict()
        assert d["phase"] == want["phase"] and d["sigma_deg"] == want["sigma_deg"]
        if d["phase"] != previous and want["roll_deg"] is not None:
            _assert_same([(d, 0)], [(want, 0)])       # the aligned state (a result) in full
        elif previous is not None and d["phase"] == previous:
            assert d["roll_deg"] is None
        previous = d["phase"]
    assert any(st.phase == "aligned" and st.roll_deg is not None for st, _ in got)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-4.0, 4.0, allow_nan=False), min_size=1, max_size=41))
def test_the_reference_heading_median_is_numpys_bit_for_bit(xs):
    from align.engine import _median
    assert _median(xs) == float(np.median(xs))


def test_phases_only_makes_the_states_whose_phase_or_restarts_change():
    """attitude="phases": a state whose (phase, restarts) is that of the state before comes
    back as its phase alone; every other one as attitude="phase changes" makes it."""
    t, th, dv, events = _stream(90.0)
    ev = _with_states(events, len(t), extra=[(9000, ("restart",))])
    runs = {}
    for mode in ("phase changes", "phases"):
        eng, got, pos = AlignmentEngine(make_config(S85, **CFG)), [], 0
        for a in range(0, len(t), 700):
            b = min(a + 700, len(t))
            mine = []
            while pos < len(ev) and (ev[pos][0] < b or (b == len(t) and ev[pos][0] <= b)):
                mine.append((ev[pos][0] - a, ev[pos][1]))
                pos += 1
            got += eng.add_block(t[a:b], th[a:b], dv[a:b], mine, attitude=mode)
        eng.resolve_states()
        runs[mode] = eng, got
    (ref_eng, ref), (eng, got) = runs["phase changes"], runs["phases"]
    assert eng.counters == ref_eng.counters and len(got) == len(ref) and ref_eng.counters["restarts"] == 1
    before, short = (None, None), 0
    for (st, r), (want, r_want) in zip(got, ref):
        assert r == r_want
        if isinstance(st, str):
            assert (st, r) == before == (want.phase, r_want)
            short += 1
        else:
            assert st.to_dict() == want.to_dict()
        before = (want.phase, r_want)
    assert short > 0.9 * len(got)
    assert any(not isinstance(st, str) and st.phase == "aligned" and st.roll_deg is not None for st, _ in got)

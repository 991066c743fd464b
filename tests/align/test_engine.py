"""The streaming engine end to end on simulated anchorages: accuracy, honesty, bad input."""
from dataclasses import replace

import numpy as np
import pytest

from align.engine import AlignmentEngine
from align.evaluation import EPOCH_NS, make_config, run_scenario
from align.simulator import Scenario, Simulator

S85 = Scenario()
STATE_KEYS = {"phase", "method", "imu_time_ns", "elapsed_s", "lat_deg", "lon_deg", "grid_angle_deg", "q_b_to_G",
              "q_b_to_e", "roll_deg", "pitch_deg", "heading_grid_deg", "heading_true_deg", "sigma_deg",
              "gyro_bias_dph", "accel_bias_ug", "converged"}


def _assert_fine_targets(r):
    assert r.aligned_at_s is not None and r.aligned_at_s <= 300.0
    err, sig = np.abs(r.errors_deg[-1]), np.array(r.sigmas_deg[-1])
    assert err[0] < 0.015 and err[1] < 0.015, err
    assert err[2] < 0.05, err
    assert np.all(err <= 3.0 * sig), (err, sig)


def test_s85_coarse_then_fine_meets_the_targets():
    r = run_scenario(S85, 11, 300.0)
    assert np.max(np.abs(r.coarse_error_deg[:2])) < 0.05
    assert abs(r.coarse_error_deg[2]) < 3.0 * r.coarse_report["sigma_deg"]["heading"]
    _assert_fine_targets(r)
    assert r.final_state["heading_source"] == "reference"       # SINS bound at 85 deg is worse than OCTANS


@pytest.mark.parametrize("lat,lon", [(89.9, 10.0), (89.99, -135.0), (90.0, 10.0), (88.0, 170.0)])
def test_polar_method_meets_fine_targets_near_and_at_the_pole(lat, lon):
    sc = replace(S85, lat_deg=lat, lon_deg=lon)
    r = run_scenario(sc, 3, 300.0)
    _assert_fine_targets(r)
    st = r.final_state
    assert (st["heading_true_deg"] is None) == (lat > 89.999)
    assert st["grid_angle_deg"] == pytest.approx(np.degrees(np.arctan2(
        np.sin(np.radians(lat)) * np.sin(np.radians(lon)), np.cos(np.radians(lon)))), abs=1e-9)


def test_conventional_fails_at_the_pole_where_polar_and_transversal_hold():
    sc = replace(S85, lat_deg=90.0)
    conv = run_scenario(sc, 3, 200.0, make_config(sc, method="conventional"))
    assert conv.final_state["phase"] == "failed"
    assert "tan L" in conv.final_state["reason"]
    assert conv.final_state["q_b_to_e"] is None
    trans = run_scenario(sc, 3, 300.0, make_config(sc, method="transversal"))
    _assert_fine_targets(trans)


def test_state_payload_follows_the_schema_and_missing_is_null():
    eng = AlignmentEngine(make_config(S85))
    st = eng.state().to_dict()
    assert STATE_KEYS <= set(st)
    assert st["phase"] == "waiting" and st["q_b_to_G"] is None
    assert st["sigma_deg"] == {"roll": None, "pitch": None, "heading": None}
    sim = Simulator(S85, 1)
    imu = sim.imu(0.0, 30.0)
    eng.add_imu_batch(EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s)
    st = eng.state().to_dict()
    assert st["phase"] == "coarse" and st["gyro_bias_dph"] is None and st["accel_bias_ug"] is None
    assert st["imu_time_ns"] == EPOCH_NS + int(round(30.0 * 1e9))
    q = np.array(st["q_b_to_G"])
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)


def _feed(eng, sim, t0, t1, per_sample=False):
    ref = sim.reference(t0, t1)
    for j in range(len(ref.t_valid)):
        eng.add_reference(EPOCH_NS + int(round(ref.t_valid[j] * 1e9)), ref.roll_deg[j], ref.pitch_deg[j],
                          ref.heading_true_deg[j])
    imu = sim.imu(t0, t1)
    t_ns = EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64)
    if per_sample:
        for k in range(len(t_ns)):
            eng.add_imu(int(t_ns[k]), imu.dtheta_s[k].tolist(), imu.dv_s[k].tolist())
    else:
        eng.add_imu_batch(t_ns, imu.dtheta_s, imu.dv_s)


def test_same_data_any_batching_gives_identical_states():
    sim = Simulator(S85, 4)
    a, b = AlignmentEngine(make_config(S85)), AlignmentEngine(make_config(S85))
    for s in range(0, 140):
        _feed(a, sim, s, s + 1.0)
    for s in range(0, 140, 7):
        _feed(b, sim, s, s + 7.0)
    assert a.state().to_dict() == b.state().to_dict()
    c = AlignmentEngine(make_config(S85))
    for s in range(0, 140, 35):
        _feed(c, sim, s, s + 35.0, per_sample=s >= 105)
    assert c.state().to_dict() == a.state().to_dict()


def test_bad_imu_samples_are_rejected_and_counted_never_propagated():
    eng = AlignmentEngine(make_config(S85))
    sim = Simulator(S85, 1)
    _feed(eng, sim, 0.0, 20.0)
    t = EPOCH_NS + int(20.0 * 1e9)
    eng.add_imu(t + 1_000_000, [float("nan"), 0.0, 0.0], [0.0, 0.0, 0.05])
    eng.add_imu(t + 2_000_000, [0.0, 0.0, 0.0], [1e6, 0.0, 0.0])
    eng.add_imu(t + 3_000_000, [0.0, 0.0], [0.0, 0.0, 0.05])
    eng.add_imu(t - 5_000_000, [0.0, 0.0, 0.0], [0.0, 0.0, 0.05])           # back in time
    assert eng.counters["imu_rejected"] == 3
    assert eng.counters["imu_out_of_order"] == 1
    _feed(eng, sim, 20.0, 300.0)
    st = eng.state().to_dict()
    assert st["phase"] == "aligned"
    assert all(np.isfinite(st["q_b_to_e"]))


def test_short_gap_is_bridged_long_gap_restarts():
    sim = Simulator(S85, 2)
    eng = AlignmentEngine(make_config(S85))
    _feed(eng, sim, 0.0, 50.0)
    _feed(eng, sim, 50.2, 60.0)                                        # 0.2 s lost
    assert eng.counters["imu_gaps_bridged"] == 1 and eng.counters["restarts"] == 0
    assert eng.phase == "coarse"
    _feed(eng, sim, 62.0, 80.0)                                        # 2 s lost
    assert eng.counters["restarts"] == 1
    assert eng.phase == "coarse" and eng.state().elapsed_s < 20.0
    _feed(eng, sim, 80.0, 400.0)
    assert eng.phase == "aligned"


def test_reference_outlier_is_gated_and_counted():
    sim = Simulator(S85, 6)
    eng = AlignmentEngine(make_config(S85))
    _feed(eng, sim, 0.0, 200.0)
    before = eng.counters["ref_gated"]
    ref = sim.reference(200.0, 200.1)
    eng.add_reference(EPOCH_NS + int(round(ref.t_valid[0] * 1e9)), ref.roll_deg[0], ref.pitch_deg[0],
                      (ref.heading_true_deg[0] + 5.0) % 360.0)
    imu = sim.imu(200.0, 205.0)                       # past the next filter-step boundary
    eng.add_imu_batch(EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s)
    assert eng.counters["ref_gated"] == before + 1
    eng.add_reference(EPOCH_NS + int(203e9), float("nan"), 0.0, 10.0)
    eng.add_reference(EPOCH_NS + int(203.1e9), 0.0, 95.0, 10.0)
    assert eng.counters["ref_rejected"] == 2


def test_residual_reference_latency_is_estimated():
    """The gateway stamps references 30 ms late; the filter's latency state finds it."""
    sim = Simulator(S85, 7)
    eng = AlignmentEngine(make_config(S85))
    ref_late = 0.030
    for s in range(300):
        ref = sim.reference(s, s + 1.0)
        for j in range(len(ref.t_valid)):
            eng.add_reference(EPOCH_NS + int(round((ref.t_valid[j] + ref_late) * 1e9)), ref.roll_deg[j],
                              ref.pitch_deg[j], ref.heading_true_deg[j])
        imu = sim.imu(s, s + 1.0)
        eng.add_imu_batch(EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s)
    assert eng.fine.tau == pytest.approx(ref_late, abs=0.005)


def test_mounted_imu_and_reference_are_compensated():
    sc = replace(S85, imu_mounting_deg=(180.0, 0.0, 90.0), ref_mounting_deg=(0.5, -0.3, 1.0))
    r = run_scenario(sc, 8, 300.0)
    _assert_fine_targets(r)


def test_sway_aware_model_beats_zero_velocity_in_self_alignment():
    """No attitude reference, unbiased sensors: the velocity model carries all the information,
    and treating the sway velocity as zero corrupts level and heading."""
    sc = replace(S85, lat_deg=45.0, gyro_bias_dph=0.0, accel_bias_ug=0.0)
    level, heading = {}, {}
    for motion in ("zero", "sway"):
        errs = np.array([run_scenario(sc, seed, 400.0, make_config(sc, fine_s=1e5, fine={"motion": motion}),
                                      use_reference=False).errors_deg[-1] for seed in (1, 2, 3)])
        level[motion] = np.max(np.abs(errs[:, :2]))
        heading[motion] = np.sqrt(np.mean(errs[:, 2] ** 2))
    assert level["sway"] < level["zero"] / 5.0
    assert heading["sway"] < heading["zero"]


def test_references_arriving_after_the_imu_are_still_used():
    """Live order: the IMU sample for time t is read before the OCTANS sample valid at t
    (latency and transmission); the engine waits ref_wait_s before closing a filter step."""
    sim = Simulator(S85, 9)
    eng = AlignmentEngine(make_config(S85))
    for k in range(1500):                                   # 150 s in 0.1 s blocks
        t0, t1 = k * 0.1, (k + 1) * 0.1
        imu = sim.imu(t0, t1)
        eng.add_imu_batch(EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s)
        ref = sim.reference(t0 - 0.1, t0) if k else sim.reference(0.0, 0.0)
        for j in range(len(ref.t_valid)):
            eng.add_reference(EPOCH_NS + int(round(ref.t_valid[j] * 1e9)), ref.roll_deg[j], ref.pitch_deg[j],
                              ref.heading_true_deg[j])
    assert eng.counters["ref_late"] == 0
    assert eng.counters["ref_used"] > 200

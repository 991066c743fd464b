"""The simulator: exact increments, seeded and chunk-proof, the error models it claims."""
from dataclasses import replace

import numpy as np
import pytest

from align import earth
from align.rotations import mat_from_euler_deg, unskew
from align.simulator import Scenario, Simulator

S85 = Scenario()


def test_same_seed_same_data_any_chunking():
    a = Simulator(S85, 7)
    whole = a.imu(0.0, 10.0)
    b = Simulator(S85, 7)
    parts = [b.imu(0.0, 3.3), b.imu(3.3, 6.0), b.imu(6.0, 10.0)]
    np.testing.assert_array_equal(whole.t, np.concatenate([p.t for p in parts]))
    np.testing.assert_array_equal(whole.dtheta_s, np.concatenate([p.dtheta_s for p in parts]))
    np.testing.assert_array_equal(whole.dv_s, np.concatenate([p.dv_s for p in parts]))
    other = Simulator(S85, 8).imu(0.0, 10.0)
    assert not np.array_equal(whole.dv_s, other.dv_s)


def test_increments_integrate_to_the_truth_attitude():
    """Summed body-rate increments over a short span reproduce the truth rotation (in i); the
    span is short enough (4 samples) for the non-commutativity term to stay near 1e-9 rad."""
    sim = Simulator(S85.noise_free(), 3)
    imu = sim.imu(5.0, 5.02)
    t0, t1 = 5.0, 5.02
    c0, c1 = sim.mat_eb(np.array([t0]))[0], sim.mat_eb(np.array([t1]))[0]
    w = earth.RATE * (t1 - t0)
    rz = np.array([[np.cos(w), -np.sin(w), 0], [np.sin(w), np.cos(w), 0], [0, 0, 1]])
    rot_b = unskew(c0.T @ rz @ c1)            # C_b(t0)^b(t1) small rotation, as a vector
    np.testing.assert_allclose(imu.dtheta_s.sum(axis=0), rot_b, atol=2e-9)


def test_static_specific_force_is_gravity_and_earth_rate_is_seen():
    sc = replace(S85.noise_free(), roll_amp_deg=0, pitch_amp_deg=0, yaw_amp_deg=0, heave_amp_m=0, sway_amp_m=0)
    sim = Simulator(sc, 1)
    imu = sim.imu(0.0, 1.0)
    assert np.linalg.norm(imu.dv_s.sum(axis=0)) == pytest.approx(earth.gravity(np.radians(85.0)), rel=1e-12)
    assert np.linalg.norm(imu.dtheta_s.sum(axis=0)) == pytest.approx(earth.RATE, rel=1e-9)


def test_sensor_errors_have_the_stated_size():
    sc = replace(S85.noise_free(), gyro_bias_dph=0.01, accel_bias_ug=100.0)
    sim = Simulator(sc, 2)
    clean = Simulator(S85.noise_free(), 2).imu(0.0, 10.0)
    noisy = sim.imu(0.0, 10.0)
    gyro_bias = (noisy.dtheta_s - clean.dtheta_s).mean(axis=0) * 200.0
    accel_bias = (noisy.dv_s - clean.dv_s).mean(axis=0) * 200.0
    np.testing.assert_allclose(np.abs(gyro_bias) / (np.pi / 180 / 3600), 0.01, rtol=1e-6)
    np.testing.assert_allclose(np.abs(accel_bias) / 9.80665e-6, 100.0, rtol=1e-6)
    white = Simulator(replace(S85.noise_free(), vrw_ug_rthz=10.0), 2).imu(0.0, 100.0)
    std = np.std(white.dv_s - Simulator(S85.noise_free(), 2).imu(0.0, 100.0).dv_s)
    assert std == pytest.approx(10.0 * 9.80665e-6 * np.sqrt(1 / 200.0), rel=0.02)


def test_quantisation_keeps_totals_and_steps():
    lsb = 2.0**-21 * np.pi / 180.0
    sc = replace(S85.noise_free(), dtheta_lsb_rad=lsb)
    q = Simulator(sc, 1).imu(0.0, 5.0)
    raw = Simulator(S85.noise_free(), 1).imu(0.0, 5.0)
    np.testing.assert_allclose(q.dtheta_s / lsb, np.round(q.dtheta_s / lsb), atol=1e-6)
    assert np.max(np.abs(q.dtheta_s.sum(axis=0) - raw.dtheta_s.sum(axis=0))) <= lsb
    later = Simulator(sc, 1).imu(2.5, 5.0)
    np.testing.assert_allclose(later.dtheta_s, q.dtheta_s[500:], atol=1e-18)


def test_reference_truth_latency_and_mounting():
    sc = replace(S85.noise_free(), ref_latency_s=0.02, imu_mounting_deg=(0.0, 0.0, 90.0))
    sim = Simulator(sc, 4)
    ref = sim.reference(0.0, 2.0)
    np.testing.assert_allclose(ref.t_arrival - ref.t_valid, 0.02)
    truth = sim.truth(ref.t_valid)
    np.testing.assert_allclose(ref.roll_deg, truth["roll_deg"], atol=1e-9)
    np.testing.assert_allclose(ref.pitch_deg, truth["pitch_deg"], atol=1e-9)
    np.testing.assert_allclose(np.remainder(ref.heading_true_deg - truth["heading_true_deg"] + 180, 360) - 180, 0,
                               atol=1e-9)
    body = Simulator(replace(sc, imu_mounting_deg=(0.0, 0.0, 0.0)), 4).imu(0.0, 0.1)
    sensor = sim.imu(0.0, 0.1)
    np.testing.assert_allclose(sensor.dtheta_s, body.dtheta_s @ mat_from_euler_deg([0, 0, 90.0]), atol=1e-18)


def test_ninety_degrees_is_a_valid_site():
    sim = Simulator(replace(S85, lat_deg=90.0), 1)
    imu = sim.imu(0.0, 1.0)
    assert np.all(np.isfinite(imu.dtheta_s)) and np.all(np.isfinite(imu.dv_s))
    assert sim.sigma == pytest.approx(np.radians(10.0))

"""Inertial-frame coarse alignment: exact on noise-free data, robust to a mid-sway start."""
from dataclasses import replace

import numpy as np
import pytest

from align import earth
from align.coarse import CoarseAligner, coarse_cov_n, reference_integrals
from align.rotations import mat_from_quat, unskew
from align.simulator import Scenario, Simulator
from align.strapdown import Strapdown

LAT, LON = np.radians(85.0), np.radians(10.0)
ROCKING_ONLY = replace(Scenario().noise_free(), heave_amp_m=0.0, sway_amp_m=0.0)


def _run(sc, seed, span_s, form="position", lat=LAT, lon=LON):
    """Coarse-align span_s of data; return (grid attitude error in deg, aligner, strapdown)."""
    sim = Simulator(sc, seed)
    imu = sim.imu(0.0, span_s)
    strap, aligner = Strapdown(), CoarseAligner(lat, lon, form=form)
    for k in range(0, len(imu.t), 200):
        _, dv_b0 = strap.process(imu.dtheta_s[k:k + 200], imu.dv_s[k:k + 200])
        aligner.add(np.full(len(dv_b0), sim.dt), dv_b0)
    sol = aligner.solve()
    w = earth.RATE * span_s
    mat_ie = np.array([[np.cos(w), np.sin(w), 0], [-np.sin(w), np.cos(w), 0], [0, 0, 1]])
    mat_Gb = earth.mat_Ge(lat, lon) @ mat_ie @ sol.mat_ib0 @ mat_from_quat(strap.q)
    err = np.degrees(unskew(mat_Gb @ sim.mat_Gb(np.array([span_s]))[0].T))
    return err, aligner, strap


def test_reference_integrals_match_numerical_integration():
    t = np.linspace(0.0, 600.0, 600001)
    g = earth.gravity(LAT)
    up = np.stack([np.cos(LAT) * np.cos(LON + earth.RATE * t), np.cos(LAT) * np.sin(LON + earth.RATE * t),
                   np.full_like(t, np.sin(LAT))], axis=-1) * g
    v_num = np.concatenate([[[0, 0, 0]], np.cumsum(0.5 * (up[1:] + up[:-1]) * np.diff(t)[:, None], axis=0)])
    p_num = np.concatenate([[[0, 0, 0]], np.cumsum(0.5 * (v_num[1:] + v_num[:-1]) * np.diff(t)[:, None], axis=0)])
    v, p = reference_integrals(t[[1000, 300000, -1]], LAT, LON)
    np.testing.assert_allclose(v, v_num[[1000, 300000, -1]], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(p, p_num[[1000, 300000, -1]], rtol=1e-8, atol=1e-6)


@pytest.mark.parametrize("form", ["position", "velocity"])
def test_noise_free_rocking_base_aligns_to_a_thousandth_of_a_degree(form):
    err, *_ = _run(ROCKING_ONLY, 1, 120.0, form)
    assert abs(err[2]) < 0.001
    assert np.max(np.abs(err[:2])) < 1e-5


def _double_vector(ref1, ref2, body1, body2):
    """The plain two-instant double-vector solution (the textbook form the issue warns about)."""
    def triad(a, b):
        x = a / np.linalg.norm(a)
        y = np.cross(a, b)
        y /= np.linalg.norm(y)
        return np.column_stack([x, y, np.cross(x, y)])
    return triad(body1, body2) @ triad(ref1, ref2).T          # ref -> body


def test_mid_sway_start_breaks_the_plain_double_vector_but_not_ours():
    """Noise-free data that starts in mid-sway: the raw velocity integrals carry the initial sway
    velocity, which swamps the heading signal in the two-instant solution."""
    sc = Scenario().noise_free()                             # random phases: mid-sway at t = 0
    err, aligner, strap = _run(sc, 5, 120.0, "velocity")
    assert abs(err[2]) < 0.1
    t = np.asarray(aligner._rows_t)
    v_ref, _ = reference_integrals(t, LAT, LON)
    v_body = np.asarray(aligner._rows_v)
    half, end = len(t) // 2, len(t) - 1
    mat_b0i = _double_vector(v_ref[half], v_ref[end], v_body[half], v_body[end]).T
    w = earth.RATE * 120.0
    mat_ie = np.array([[np.cos(w), np.sin(w), 0], [-np.sin(w), np.cos(w), 0], [0, 0, 1]])
    sim = Simulator(sc, 5)
    plain = earth.mat_Ge(LAT, LON) @ mat_ie @ mat_b0i @ mat_from_quat(strap.q)
    plain_err = np.degrees(unskew(plain @ sim.mat_Gb(np.array([120.0]))[0].T))
    assert abs(plain_err[2]) > 20 * abs(err[2]) and abs(plain_err[2]) > 1.0


def test_position_form_beats_velocity_form_on_sway():
    sc = replace(Scenario().noise_free(), sway_amp_m=0.5, sway_period_s=5.3, heave_period_s=13.7)
    pos = [abs(_run(sc, s, 120.0, "position")[0][2]) for s in range(3)]
    vel = [abs(_run(sc, s, 120.0, "velocity")[0][2]) for s in range(3)]
    assert max(pos) < 0.01
    assert np.mean(pos) < np.mean(vel)


def test_solution_does_not_depend_on_the_chunking():
    sim = Simulator(Scenario(), 2)
    imu = sim.imu(0.0, 120.0)
    results = []
    for chunk in (200, 333):
        strap, aligner = Strapdown(), CoarseAligner(LAT, LON)
        for k in range(0, len(imu.t), chunk):
            _, dv = strap.process(imu.dtheta_s[k:k + chunk], imu.dv_s[k:k + chunk])
            aligner.add(np.full(len(dv), sim.dt), dv)
        results.append(aligner.solve().mat_ib0)
    np.testing.assert_allclose(results[0], results[1], atol=1e-12)


def test_covariance_follows_the_latitude_bound():
    dph, ug = np.radians(1 / 3600), 9.80665e-6
    sig = [np.sqrt(coarse_cov_n(np.radians(lat), 1e9, 0.01 * dph, 100 * ug, 0.0, 0.0)[2, 2]) for lat in (45, 85, 89)]
    expect = [0.01 * dph / (earth.RATE * np.cos(np.radians(lat))) for lat in (45, 85, 89)]
    np.testing.assert_allclose(sig, expect, rtol=0.2)
    assert sig[0] < sig[1] < sig[2]
    at_pole = coarse_cov_n(np.pi / 2, 120.0, 0.01 * dph, 100 * ug, 1e-7, 1e-4)
    assert np.sqrt(at_pole[2, 2]) == pytest.approx(np.pi)
    assert np.all(np.isfinite(at_pole))

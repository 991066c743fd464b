"""The fast forms of the filter step against the plain formulas they replace.

Each fast helper (component-major strapdown products, the complex-pair scan, the
Paterson-Stockmeyer exponential, the reduced van Loan block, small Cholesky inverses, the
weighted-sum mean and bracket interpolation of the fine mechanisation) is checked on random or
simulated inputs against the straightforward computation.
"""
import copy
import math

import numpy as np
import pytest

from align import earth, kalman
from align import rotations as rot
from align import strapdown as sd
from align.coarse import _project_out
from align.fine import N_STATES, PHI, PSI, TAU, FineAligner, FineConfig, RefSample
from align.navframes import make_frame
from align.simulator import Scenario, Simulator


def _random_quats(rng, n):
    return rot.quat_normalize(rng.standard_normal((n, 4)))


# ----- strapdown helpers ---------------------------------------------------------------------
def test_column_matrices_match_the_rotation_helper():
    rng = np.random.default_rng(1)
    q = _random_quats(rng, 50)
    np.testing.assert_allclose(sd.mat_from_quat_cols(q.T).T.reshape(-1, 3, 3), rot.mat_from_quat(q), atol=1e-15)


@pytest.mark.parametrize("n", [1, 2, 3, 17, 401])
def test_complex_pair_scan_matches_sequential_products(n):
    rng = np.random.default_rng(n)
    q = _random_quats(rng, n)
    seq = [q[0]]
    for k in range(1, n):
        seq.append(rot.quat_multiply(seq[-1], q[k]))
    expect = rot.quat_normalize(np.array(seq))
    got = sd.quat_cumprod_cols(q.T).T
    # same rotation (a quaternion and its negative are the same, but the scan keeps the sign)
    np.testing.assert_allclose(got, expect, atol=1e-13)
    np.testing.assert_allclose(got, rot.quat_cumprod(q), atol=1e-13)


def _process_reference(strap, dtheta_b, dv_b):
    """The strapdown chunk as formulated before the component-major rewrite (rotations helpers)."""
    def previous(x, prev):
        out = np.empty_like(x)
        out[1:] = x[:-1]
        out[0] = x[0] if prev is None else prev
        return out
    th_prev = previous(dtheta_b, strap._prev_dtheta)
    dv_prev = previous(dv_b, strap._prev_dv)
    dphi = dtheta_b + rot.cross(th_prev, dtheta_b) / 12.0
    dv_c = dv_b + 0.5 * rot.cross(dtheta_b, dv_b) + (rot.cross(th_prev, dv_b) + rot.cross(dv_prev, dtheta_b)) / 12.0
    q_end = rot.quat_multiply(strap.q, rot.quat_cumprod(rot.quat_from_rotvec(dphi)))
    q_start = np.vstack([strap.q[None, :], q_end[:-1]])
    dv_a = rot.quat_rotate(q_start, dv_c)
    strap.q, strap._prev_dtheta, strap._prev_dv = q_end[-1].copy(), dtheta_b[-1].copy(), dv_b[-1].copy()
    return q_end, dv_a


@pytest.mark.parametrize("rate_scale", [1.0, 1e-3])
def test_strapdown_chunks_match_the_reference_formulation(rate_scale):
    """Simulated rocking, and (rate_scale 1e-3) increments mostly below 1e-6 rad, where the
    rotation vector takes its series form."""
    imu = Simulator(Scenario(), 4).imu(0.0, 6.0)
    dtheta = imu.dtheta_s * rate_scale
    new, old = sd.Strapdown(), sd.Strapdown()
    for a, b in ((0, 1), (1, 400), (400, 401), (401, 1200)):
        q1, dv1 = new.process(dtheta[a:b], imu.dv_s[a:b])
        q0, dv0 = _process_reference(old, dtheta[a:b], imu.dv_s[a:b])
        np.testing.assert_allclose(q1, q0, atol=1e-14)
        np.testing.assert_allclose(dv1, dv0, atol=1e-16)
    np.testing.assert_allclose(new.q, old.q, atol=1e-14)
    np.testing.assert_array_equal(new.last_dtheta, old.last_dtheta)


def test_long_chunks_are_integrated_in_pieces_with_the_same_result():
    imu = Simulator(Scenario(), 6).imu(0.0, 5.0)
    whole, pieces = sd.Strapdown(), sd.Strapdown()
    whole.CHUNK, pieces.CHUNK = 10**9, 64
    q1, m1, dv1 = whole.process_cols(imu.dtheta_s.T.copy(), imu.dv_s.T.copy())
    q2, m2, dv2 = pieces.process_cols(imu.dtheta_s.T.copy(), imu.dv_s.T.copy())
    assert m2.shape == (9, len(imu.t) + 1) and q2.shape == (4, len(imu.t))
    np.testing.assert_allclose(q2, q1, atol=1e-14)
    np.testing.assert_allclose(m2, m1, atol=1e-14)
    np.testing.assert_allclose(dv2, dv1, atol=1e-16)
    np.testing.assert_allclose(pieces.q, whole.q, atol=1e-14)


def test_process_cols_matrices_are_those_of_the_attitudes():
    imu = Simulator(Scenario(), 5).imu(0.0, 2.0)
    strap = sd.Strapdown(rot.quat_normalize(np.array([0.9, 0.1, -0.3, 0.2])))
    q_start = strap.q.copy()
    q_end, mats, _ = strap.process_cols(imu.dtheta_s.T.copy(), imu.dv_s.T.copy())
    np.testing.assert_allclose(mats[:, 0].reshape(3, 3), rot.mat_from_quat(q_start), atol=1e-15)
    np.testing.assert_allclose(mats[:, 1:].T.reshape(-1, 3, 3), rot.mat_from_quat(q_end.T), atol=1e-15)


def test_correct_and_rotate_frame_match_the_quaternion_formulas():
    rng = np.random.default_rng(6)
    q0 = _random_quats(rng, 1)[0]
    rv = rng.standard_normal(3) * 1e-3
    strap = sd.Strapdown(q0)
    strap.correct(rv)
    np.testing.assert_allclose(strap.q, rot.quat_normalize(rot.quat_multiply(rot.quat_from_rotvec(rv), q0)), atol=1e-15)
    q_ac = _random_quats(rng, 1)[0]
    before = strap.q.copy()
    strap.rotate_frame(q_ac)
    np.testing.assert_allclose(strap.q, rot.quat_normalize(rot.quat_multiply(q_ac, before)), atol=1e-15)
    strap.correct(np.array([1e-9, 0.0, 0.0]))                 # the series branch
    assert abs(np.linalg.norm(strap.q) - 1.0) < 1e-15


# ----- kalman numerics -----------------------------------------------------------------------
def _expm_longdouble(a, terms=60):
    """Reference exponential in extended precision: scaled Taylor series, many terms."""
    a = np.asarray(a, dtype=np.longdouble)
    norm = float(np.max(np.sum(np.abs(a), axis=1)))
    s = max(0, int(math.ceil(math.log2(norm))) + 4) if norm > 0 else 0
    x = a / np.longdouble(2.0) ** s
    result = np.eye(a.shape[0], dtype=np.longdouble)
    term = np.eye(a.shape[0], dtype=np.longdouble)
    for k in range(1, terms):
        term = term @ x / k
        result = result + term
    for _ in range(s):
        result = result @ result
    return result.astype(float)


@pytest.mark.parametrize("norm", [0.0, 0.1, 0.25, 1.0, 7.0, 40.0])
def test_expm_is_as_accurate_as_the_term_by_term_series(norm):
    rng = np.random.default_rng(int(norm * 10))
    a = rng.standard_normal((12, 12))
    a *= norm / max(np.max(np.sum(np.abs(a), axis=1)), 1e-300)
    ref = _expm_longdouble(a)
    scale = np.max(np.abs(ref))
    err_new = np.max(np.abs(kalman.expm(a) - ref)) / scale
    err_old = np.max(np.abs(kalman.expm_taylor(a) - ref)) / scale
    assert err_new < 1e-13
    assert err_new <= 4.0 * err_old + 1e-15


def test_expm_of_a_nilpotent_chain_needs_no_squaring_to_be_exact():
    """A chain of integrators with a large norm: exp(N) = I + N + N^2/2 + N^3/6 exactly."""
    n = np.zeros((4, 4))
    n[0, 1], n[1, 2], n[2, 3] = 300.0, -50.0, 7.0
    exact = np.eye(4) + n + n @ n / 2.0 + n @ n @ n / 6.0
    np.testing.assert_allclose(kalman.expm(n), exact, rtol=1e-15, atol=1e-12)


def test_expm_of_the_fine_filter_block():
    """The van Loan block of the fine filter's dynamics (gravity coupling dominates the norm)."""
    rng = np.random.default_rng(3)
    f = np.zeros((15, 15))
    f[0:3, 0:3] = rot.skew(rng.standard_normal(3) * 1e-4)
    f[0:3, 9:12] = -rot.mat_from_quat(_random_quats(rng, 1)[0])
    f[3:6, 0:3] = rot.skew([0.01, -0.02, 9.81])
    f[3:6, 12:15] = -f[0:3, 9:12]
    f[6:9, 3:6] = np.eye(3)
    q = np.diag(rng.uniform(1e-14, 1e-10, 15))
    block = np.zeros((30, 30))
    block[:15, :15], block[:15, 15:], block[15:, 15:] = -f * 2.0, q * 2.0, f.T * 2.0
    ref = _expm_longdouble(block)
    err_new = np.max(np.abs(kalman.expm(block) - ref)) / np.max(np.abs(ref))
    err_old = np.max(np.abs(kalman.expm_taylor(block) - ref)) / np.max(np.abs(ref))
    assert err_new < 2e-15 and err_new <= err_old


def test_spd_inverse_and_nis_of_small_matrices():
    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 4, 6):
        a = rng.standard_normal((n, n))
        s = a @ a.T + 0.1 * np.eye(n)
        e = rng.standard_normal(n)
        np.testing.assert_allclose(kalman.spd_inverse(s), np.linalg.inv(s), rtol=1e-10, atol=1e-12)
        assert kalman.nis(e, s) == pytest.approx(float(e @ np.linalg.solve(s, e)), rel=1e-12)
    for bad in (np.array([[0.0]]), np.array([[1.0, 2.0], [2.0, 1.0]]), -np.eye(3)):
        with pytest.raises(np.linalg.LinAlgError):
            kalman.spd_inverse(bad)


@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_joseph_update_matches_the_cholesky_solve_form(m):
    rng = np.random.default_rng(10 + m)
    a = rng.standard_normal((9, 9))
    p = a @ a.T + np.eye(9)
    h = rng.standard_normal((m, 9))
    r = np.diag(rng.uniform(0.1, 1.0, m))
    x0, e = rng.standard_normal(9), rng.standard_normal(m)
    x1, p1 = kalman.update(x0, p, e, h, r)
    s = h @ p @ h.T + r
    lower = np.linalg.cholesky(s)
    k = np.linalg.solve(lower.T, np.linalg.solve(lower, h @ p)).T
    u = np.eye(9) - k @ h
    np.testing.assert_allclose(x1, x0 + k @ e, atol=1e-12)
    np.testing.assert_allclose(p1, u @ p @ u.T + k @ r @ k.T, atol=1e-11)
    np.testing.assert_array_equal(p1, p1.T)


def test_chi2_quantile_cache_returns_the_same_values():
    first = [kalman.chi2_quantile(0.9999, d) for d in (1, 2, 3)]
    assert [kalman.chi2_quantile(0.9999, d) for d in (1, 2, 3)] == first
    assert first[0] < first[1] < first[2]


# ----- coarse ----------------------------------------------------------------------------------
@pytest.mark.parametrize("order", [-1, 0, 1, 2])
def test_nuisance_projection_matches_least_squares(order):
    rng = np.random.default_rng(order + 5)
    t = np.sort(rng.uniform(0.0, 120.0, 300))
    y = rng.standard_normal((300, 3)) + 50.0 * t[:, None] ** 2
    if order < 0:
        np.testing.assert_array_equal(_project_out(t, y, order), y)
        return
    basis = np.vander(t / t[-1], order + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    np.testing.assert_allclose(_project_out(t, y, order), y - basis @ coef, rtol=0, atol=1e-9 * np.abs(y).max())


def _sway_sigma_reference(aligner, amp, speed, periods_s=(4.0, 20.0)):
    """CoarseAligner.sway_sigma as first written: the lever arms fitted at the span itself."""
    t = max(aligner.elapsed, 1e-3)
    lengths_s = np.array(aligner.smoothing_lengths(t), dtype=float) * aligner.decimation_s
    freq = 1.0 / np.linspace(periods_s[0], periods_s[1], 161)
    gain = np.ones_like(freq)
    for length in lengths_s:
        gain *= np.abs(np.sinc(freq * length))
    g = earth.gravity(aligner.lat, aligner.alt)
    g_h = g * abs(np.cos(aligner.lat)) * earth.RATE
    tt = np.linspace(0.0, t, 64)[:, None]
    if aligner.form == "position":
        residual, shapes, order = amp * gain.max(), np.hstack([g * tt**2 / 2.0, g_h * tt**3 / 6.0]), 1
    else:
        residual, shapes, order = speed * gain.max(), np.hstack([g * tt, g_h * tt**2 / 2.0]), 0
    basis = np.vander(tt[:, 0] / tt[-1, 0], order + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(basis, shapes, rcond=None)
    lever = np.max(np.abs(shapes - basis @ coef), axis=0)
    return min(residual / lever[0], np.pi), min(residual / lever[1], np.pi)


@pytest.mark.parametrize("form", ["position", "velocity"])
def test_sway_sigma_with_unit_levers_matches_the_direct_fit(form):
    from align.coarse import CoarseAligner
    for span in (0.01, 3.0, 10.0, 57.3, 120.0, 400.0):
        aligner = CoarseAligner(math.radians(85.0), math.radians(10.0), form=form)
        aligner.add(np.full(10, span / 10), np.zeros((10, 3)))
        got = aligner.sway_sigma(0.5, 0.3)
        np.testing.assert_allclose(got, _sway_sigma_reference(aligner, 0.5, 0.3), rtol=1e-12)


# ----- fine filter -----------------------------------------------------------------------------
def _aligner(method="polar"):
    sc = Scenario()
    lat, lon = math.radians(sc.lat_deg), math.radians(sc.lon_deg)
    rng = np.random.default_rng(7)
    strap = sd.Strapdown(_random_quats(rng, 1)[0])
    cov = np.diag([1e-6, 1e-6, 1e-3])
    f = FineAligner(make_frame(method), lat, lon, 0.0, strap, 120.0, cov, FineConfig())
    f.v_n = np.array([0.05, -0.02, 0.01])
    f.bias_gyro = np.array([1e-8, -2e-8, 3e-8])
    f.bias_accel = np.array([1e-4, 2e-4, -1e-4])
    return f, Simulator(sc, 8)


@pytest.mark.parametrize("method", ["polar", "conventional", "transversal"])
def test_mechanisation_read_outs_match_the_per_sample_formulas(method):
    f, sim = _aligner(method)
    imu = sim.imu(120.0, 122.0)
    t, dt = imu.t, np.full(len(imu.t), sim.dt)
    t_query = np.array([t[0] - 0.1, t[0], 120.3337, 121.05, t[-1], t[-1] + 0.2])
    ref = copy.deepcopy(f)
    transport = f.frame.transport_matrix(f.mat_ne, f.alt)
    traj = f._mechanise(t, dt, imu.dtheta_s, imu.dv_s, transport, t_query)
    # per sample, as before: C_b^n(k) = C_i^n(t_k) C(q_k), w_nb = C_b^n dtheta/dt - w_in
    th = imu.dtheta_s - ref.bias_gyro * dt[:, None]
    dv = imu.dv_s - ref.bias_accel * dt[:, None]
    q_end, dv_i = ref.strap.process(th, dv)
    mat_nb = np.einsum("nij,njk->nik", ref.mat_in(t), rot.mat_from_quat(q_end))
    dv_n = np.einsum("nij,nj->ni", ref.mat_in(t - 0.5 * dt), dv_i)
    w_en = transport @ ref.v_n
    span = float(np.sum(dt))
    mat_ne_new = rot.mat_from_quat(rot.quat_from_rotvec(-w_en * span)) @ ref.mat_ne
    w_nb = np.einsum("nij,nj->ni", mat_nb, th / dt[:, None]) - (mat_ne_new @ earth.OMEGA_IE_E + w_en)
    np.testing.assert_allclose(f.mat_ne, mat_ne_new, atol=1e-15)
    np.testing.assert_allclose(traj["mat_nb_mean"], mat_nb.mean(axis=0), atol=1e-14)
    np.testing.assert_allclose(traj["f_n"], dv_n.sum(axis=0) / span, rtol=1e-13)
    at = traj["at_query"]
    for j, tq in enumerate(t_query):
        k = min(max(int(np.searchsorted(t, tq)), 1), len(t) - 1)
        a = min(max((tq - t[k - 1]) / (t[k] - t[k - 1]), 0.0), 1.0)
        np.testing.assert_allclose(at[:9, j], ((1 - a) * mat_nb[k - 1] + a * mat_nb[k]).ravel(), atol=1e-14)
        np.testing.assert_allclose(at[9:12, j], (1 - a) * w_nb[k - 1] + a * w_nb[k], atol=1e-13)
    assert traj["finite"]


def test_reduced_van_loan_matches_the_full_22_state_discretisation():
    f_al, sim = _aligner()
    imu = sim.imu(120.0, 122.0)
    t, dt = imu.t, np.full(len(imu.t), sim.dt)
    traj = f_al._mechanise(t, dt, imu.dtheta_s, imu.dv_s, f_al.frame.transport_matrix(f_al.mat_ne, f_al.alt),
                           np.array([121.0]))
    p0 = f_al.p.copy()
    p0[PHI, PSI] = p0[PSI, PHI] = 1e-7                    # couple the blocks
    f_al.p = p0.copy()
    f_al._predict(traj)
    # the full 22-state F and the term-by-term exponential, as before
    w_ie = f_al.mat_ne @ earth.OMEGA_IE_E
    full = np.zeros((N_STATES, N_STATES))
    full[0:3, 0:3] = -rot.skew(w_ie + traj["w_en"])
    full[0:3, 3:6] = f_al.frame.transport_matrix(f_al.mat_ne, f_al.alt)
    full[0:3, 9:12] = -traj["mat_nb_mean"]
    full[3:6, 0:3] = rot.skew(traj["f_n"])
    full[3:6, 3:6] = -rot.skew(2.0 * w_ie + traj["w_en"])
    full[3:6, 12:15] = traj["mat_nb_mean"]
    full[6:9, 3:6] = np.eye(3)
    full[15:18, 18:21] = np.eye(3)
    n, span = N_STATES, traj["span"]
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n], block[:n, n:], block[n:, n:] = -full, f_al.q_cont, full.T
    e = kalman.expm_taylor(block * span)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    expect = phi @ p0 @ phi.T + 0.5 * (qd + qd.T)
    np.testing.assert_allclose(f_al.p, 0.5 * (expect + expect.T), rtol=0, atol=1e-12 * np.abs(expect).max())


def test_attitude_innovation_covariance_matches_h_p_ht():
    f_al, _ = _aligner()
    rng = np.random.default_rng(9)
    a = rng.standard_normal((N_STATES, N_STATES)) * 1e-3
    p = a @ a.T
    w = rng.standard_normal((6, 3)) * 0.05
    h = np.zeros((6, 3, N_STATES))
    h[:, :, PHI] = np.eye(3)
    h[:, :, PSI] = -np.eye(3)
    h[:, :, TAU] = -w[:, :, None]
    expect = np.einsum("nij,jk,nlk->nil", h, p, h)
    y_cov = f_al._y_sel @ p @ f_al._y_sel.T
    uw = y_cov[3, :3][None, :, None] * w[:, None, :]
    got = y_cov[:3, :3] - uw - uw.transpose(0, 2, 1) + y_cov[3, 3] * (w[:, :, None] * w[:, None, :])
    np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-18)


def test_reference_without_heading_takes_the_sins_heading():
    f_al, _ = _aligner()
    mat_s = rot.mat_from_euler(0.01, -0.02, 1.0)
    mat_gb = f_al.mat_ge_site @ f_al.mat_ne.T @ rot.mat_from_euler(0.015, -0.01, 2.5)
    with_h = f_al._ref_mat_nb(RefSample(t=0.0, mat_gb=mat_gb, has_heading=True, speed_vessel=None), mat_s)
    without = f_al._ref_mat_nb(RefSample(t=0.0, mat_gb=mat_gb, has_heading=False, speed_vessel=None), mat_s)
    np.testing.assert_allclose(with_h, rot.mat_from_euler(0.015, -0.01, 2.5), atol=1e-14)
    roll, pitch, heading = rot.euler_from_mat(without)
    assert (roll, pitch) == pytest.approx((0.015, -0.01), abs=1e-12)
    assert heading == pytest.approx(rot.euler_from_mat(mat_s)[2], abs=1e-12)


# ----- engine read-outs ----------------------------------------------------------------------
def _sigma_deg_one_at_a_time(eng, mat_nb, cov_n, mat_ne):
    """AlignmentEngine._sigma_deg as it was: each perturbed attitude and its angles on its own."""
    mat_Gn = eng.mat_Ge_site @ mat_ne.T
    mat_Gb = mat_Gn @ mat_nb
    cov_G = mat_Gn @ cov_n @ mat_Gn.T
    base = np.array(rot.euler_from_mat(mat_Gb))
    jac = np.zeros((3, 3))
    eps = 1e-7
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        diff = np.array(rot.euler_from_mat((np.eye(3) + rot.skew(d)) @ mat_Gb)) - base
        diff[2] = math.remainder(diff[2], 2 * math.pi)
        jac[:, i] = diff / eps
    sig = np.degrees(np.sqrt(np.maximum(np.diag(jac @ cov_G @ jac.T), 0.0)))
    return {"roll": float(sig[0]), "pitch": float(sig[1]), "heading": float(min(sig[2], 180.0))}


def test_sigma_from_the_stacked_perturbations_is_bit_identical():
    """The finite-difference Jacobian steps in the last bit of the angles (4.4e-9 of the heading
    row at 3 rad), so its fast form must give the very same bits, not just close ones."""
    from align.engine import AlignmentEngine, EngineConfig
    eng = AlignmentEngine(EngineConfig(lat_deg=85.0, lon_deg=10.0))
    mat_ne = eng.frame.mat_ne(eng.lat, eng.lon)
    rng = np.random.default_rng(11)
    for _ in range(300):
        mat_nb = rot.mat_from_euler(*rng.normal(0.0, 0.1, 2), rng.uniform(0.0, 2.0 * np.pi))
        a = rng.standard_normal((3, 3)) * 1e-4
        cov_n = a @ a.T
        assert eng._sigma_deg(mat_nb, cov_n, mat_ne) == _sigma_deg_one_at_a_time(eng, mat_nb, cov_n, mat_ne)

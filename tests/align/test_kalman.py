"""KF numerics: exact discretisation, Joseph update, gating quantiles."""
import numpy as np
import pytest

from align import kalman


def test_expm_of_a_rotation_generator():
    a = np.array([[0.0, -2.5], [2.5, 0.0]])
    np.testing.assert_allclose(kalman.expm(a), [[np.cos(2.5), -np.sin(2.5)], [np.sin(2.5), np.cos(2.5)]], atol=1e-13)


def test_van_loan_double_integrator():
    """x = [p, v], v driven by white acceleration of PSD q: the textbook closed form."""
    f = np.array([[0.0, 1.0], [0.0, 0.0]])
    q = np.diag([0.0, 0.3])
    dt = 2.0
    phi, qd = kalman.discretize(f, q, dt)
    np.testing.assert_allclose(phi, [[1, dt], [0, 1]], atol=1e-14)
    np.testing.assert_allclose(qd, 0.3 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), atol=1e-13)


def test_joseph_update_matches_the_optimal_form_and_stays_symmetric():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((6, 6))
    p = a @ a.T + np.eye(6)
    h = rng.standard_normal((2, 6))
    r = np.diag([0.5, 0.2])
    e = rng.standard_normal(2)
    x, p1 = kalman.update(np.zeros(6), p, e, h, r)
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    np.testing.assert_allclose(x, k @ e, atol=1e-12)
    np.testing.assert_allclose(p1, (np.eye(6) - k @ h) @ p, atol=1e-10)
    np.testing.assert_array_equal(p1, p1.T)


@pytest.mark.parametrize("rows", [slice(0, 3), slice(3, 6), slice(6, 9)])
def test_update_of_selected_states_equals_the_general_update_bit_for_bit(rows):
    """H selecting three states: reading rows and columns gives the very products' values."""
    rng = np.random.default_rng(1)
    a = rng.standard_normal((22, 22))
    p = a @ a.T + np.eye(22)
    x = rng.standard_normal(22)
    h = np.zeros((3, 22))
    h[:, rows] = np.eye(3)
    r = np.diag([0.5, 0.2, 0.3])
    e = rng.standard_normal(3)
    x_gen, p_gen = kalman.update(x, p, e, h, r)
    x_sel, p_sel = kalman.update_selected(x, p, e, rows, r)
    np.testing.assert_array_equal(x_sel, x_gen)
    np.testing.assert_array_equal(p_sel, p_gen)


@pytest.mark.parametrize("dof,table", [(1, 10.828), (2, 13.816), (3, 16.266), (6, 22.458)])
def test_chi2_quantile_close_to_tables(dof, table):
    assert kalman.chi2_quantile(0.999, dof) == pytest.approx(table, rel=0.02)


def test_nis():
    s = np.diag([4.0, 1.0])
    assert kalman.nis(np.array([2.0, 1.0]), s) == pytest.approx(2.0)

"""Rotations follow conventions.md: Euler order and signs, Hamilton quaternions, scans."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from align import rotations as r


def test_euler_signs_match_conventions():
    # heading 90 deg: the bow (body y) points east (n x)
    c = r.mat_from_euler(0.0, 0.0, np.radians(90.0))
    np.testing.assert_allclose(c @ [0, 1, 0], [1, 0, 0], atol=1e-15)
    # pitch + bow up: the bow gets a positive up component
    c = r.mat_from_euler(0.0, np.radians(10.0), 0.0)
    assert (c @ [0, 1, 0])[2] > 0
    # roll + starboard down: body x (starboard) gets a negative up component
    c = r.mat_from_euler(np.radians(10.0), 0.0, 0.0)
    assert (c @ [1, 0, 0])[2] < 0


@settings(max_examples=200, deadline=None)
@given(st.floats(-179.0, 179.0), st.floats(-89.0, 89.0), st.floats(0.0, 359.9))
def test_euler_round_trip(roll, pitch, heading):
    rph = r.euler_deg_from_mat(r.mat_from_euler_deg([roll, pitch, heading]))
    np.testing.assert_allclose(rph[:2], [roll, pitch], atol=1e-9)
    assert abs(((rph[2] - heading) + 180.0) % 360.0 - 180.0) < 1e-9


def test_quaternion_matrix_round_trip_and_canonical_sign():
    rng = np.random.default_rng(1)
    q = r.quat_normalize(rng.standard_normal((50, 4)))
    back = r.quat_from_mat(r.mat_from_quat(q))
    assert np.all(back[:, 0] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_quat_rotate_equals_matrix_and_hamilton_convention():
    rng = np.random.default_rng(2)
    q = r.quat_normalize(rng.standard_normal((20, 4)))
    v = rng.standard_normal((20, 3))
    np.testing.assert_allclose(r.quat_rotate(q, v), np.einsum("nij,nj->ni", r.mat_from_quat(q), v), atol=1e-12)
    # q1*q2 applies q2 first: C(q1 q2) = C(q1) C(q2)
    np.testing.assert_allclose(r.mat_from_quat(r.quat_multiply(q[0], q[1])),
                               r.mat_from_quat(q[0]) @ r.mat_from_quat(q[1]), atol=1e-12)


def test_quat_cumprod_matches_sequential_products():
    rng = np.random.default_rng(3)
    dq = r.quat_from_rotvec(rng.standard_normal((777, 3)) * 0.01)
    seq = [dq[0]]
    for d in dq[1:]:
        seq.append(r.quat_multiply(seq[-1], d))
    np.testing.assert_allclose(r.quat_cumprod(dq), r.quat_normalize(np.array(seq)), atol=1e-13)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.5, 3.0])
def test_rotvec_round_trip(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rv = axis * angle
    np.testing.assert_allclose(r.rotvec_from_quat(r.quat_from_rotvec(rv)), rv, atol=1e-15 + 1e-12 * angle)


def test_cross_and_skew_agree_with_numpy():
    rng = np.random.default_rng(4)
    a, b = rng.standard_normal((10, 3)), rng.standard_normal((10, 3))
    np.testing.assert_allclose(r.cross(a, b), np.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(r.skew(a[0]) @ b[0], np.cross(a[0], b[0]), atol=1e-15)
    np.testing.assert_allclose(r.unskew(r.skew(a)), a, atol=1e-15)

"""Earth and grid-frame math: the formulas of conventions.md, finite everywhere near the pole."""
import numpy as np
import pytest

from align import earth
from align.rotations import euler_from_mat, mat_from_euler

LATS = [0.3, 45.0, 85.0, 89.9, 89.999, 90.0]
LONS = [-170.0, -10.0, 0.0, 10.0, 37.0, 179.0]


@pytest.mark.parametrize("lat", LATS)
@pytest.mark.parametrize("lon", LONS)
def test_grid_dcm_is_orthonormal_with_grid_north_in_greenwich_plane(lat, lon):
    c = earth.mat_Ge(np.radians(lat), np.radians(lon))
    assert np.all(np.isfinite(c))
    np.testing.assert_allclose(c @ c.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(c) == pytest.approx(1.0)
    assert abs(c[1, 1]) < 1e-15                      # grid north has no e_y component
    if lat > 0:
        assert c[1, 0] < 0                            # ... and turns to -x_e (the 180 deg meridian) at the pole
    np.testing.assert_allclose(c[2], earth.up_e(np.radians(lat), np.radians(lon)), atol=1e-15)


def test_pole_form_is_independent_of_longitude():
    for lon in LONS:
        np.testing.assert_allclose(earth.mat_Ge(np.pi / 2, np.radians(lon)),
                                   [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-15)


@pytest.mark.parametrize("lat", [10.0, 60.0, 85.0, 89.9])
@pytest.mark.parametrize("lon", [-120.0, 10.0, 75.0])
def test_grid_angle_relates_grid_and_true_heading(lat, lon):
    la, lo = np.radians(lat), np.radians(lon)
    sigma = earth.grid_angle(la, lo)
    # C_e^G = C_g^G(sigma) C_e^g
    np.testing.assert_allclose(earth.mat_Ge(la, lo), earth.mat_Gg(sigma) @ earth.mat_ge(la, lo), atol=1e-12)
    mat_gb = mat_from_euler(0.02, -0.01, np.radians(123.0))
    h_grid = euler_from_mat(earth.mat_Gg(sigma) @ mat_gb)[2]
    assert np.degrees(np.remainder(h_grid + sigma, 2 * np.pi)) == pytest.approx(123.0, abs=1e-9)


@pytest.mark.parametrize("lat", [45.0, 85.3, 90.0])
def test_earth_rate_in_grid(lat):
    la, lo = np.radians(lat), np.radians(37.0)
    np.testing.assert_allclose(earth.omega_ie_G(la, lo), earth.mat_Ge(la, lo) @ earth.OMEGA_IE_E, atol=1e-18)


def test_transport_rate_matches_finite_differences_of_the_grid_frame():
    """omega_eG^G = M v^G: move a point with velocity v^G and watch C_e^G turn."""
    la, lo, h = np.radians(85.3), np.radians(37.0), 0.0
    v_G = np.array([3.0, -2.0, 0.0])
    c0 = earth.mat_Ge(la, lo)
    dt = 1.0
    r0 = earth.lla_to_ecef(la, lo, h)
    v_e = c0.T @ v_G
    # geodetic rates from ENU velocity
    rm, rn = earth.principal_radii(la)
    v_g = earth.mat_ge(la, lo) @ v_e
    la1, lo1 = la + v_g[1] / rm * dt, lo + v_g[0] / (rn * np.cos(la)) * dt
    c1 = earth.mat_Ge(la1, lo1)
    # C1 = (I - [w dt x]) C0  ->  w = unskew(I - C1 C0^T) / dt
    d = np.eye(3) - c1 @ c0.T
    w_fd = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) / dt
    w = earth.transport_rate_G_matrix(la, lo, h) @ v_G
    np.testing.assert_allclose(w, w_fd, rtol=1e-5, atol=1e-12)
    assert r0.shape == (3,)


def test_gravity_and_radii():
    assert earth.gravity(0.0) == pytest.approx(9.7803253359)
    assert earth.gravity(np.pi / 2) == pytest.approx(9.8321849379, abs=1e-8)
    rm, rn = earth.principal_radii(np.pi / 2)
    assert rm == pytest.approx(rn)
    np.testing.assert_allclose(earth.lla_to_ecef(np.pi / 2, 0.3), [0, 0, earth.B], atol=1e-6)

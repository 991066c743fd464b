"""Earth model: WGS-84 ellipsoid, normal gravity, earth rate, and the geographic and grid frames.

Frames (../shared/spec/conventions.md): e is ECEF; g is geographic ENU; G is the grid frame
(z up, y grid north parallel to the Greenwich meridian plane, x = y cross z). All angles in
radians, lengths in metres. Nothing here contains tan(latitude): the grid quantities stay finite
at the pole; the only singularity is on the equator at longitude +-90 deg.

References:
- NIMA TR8350.2, "Department of Defense World Geodetic System 1984", 3rd ed. (2000): constants,
  Somigliana normal gravity and its height correction.
- Zhou Q. et al., "Grid mechanization in inertial navigation systems for transpolar aircraft",
  J. Northwestern Polytechnical Univ., 2013; PSINS base/polar (pos2ceg.m, insupdate_grid.m):
  grid angle, C_e^G, transport rate in G. Derivations: ../shared/research/alignment-math.md 2.
"""
from __future__ import annotations

import numpy as np

A = 6378137.0                      # semi-major axis, m
F = 1.0 / 298.257223563            # flattening
E2 = F * (2.0 - F)                 # first eccentricity squared
B = A * (1.0 - F)                  # semi-minor axis, m
RATE = 7.292115e-5                 # earth rotation rate, rad/s
GM = 3.986004418e14                # m^3/s^2
G0 = 9.80665                       # standard gravity, m/s^2 (unit conversions only)
_GAMMA_E = 9.7803253359            # normal gravity on the equator, m/s^2
_K_SOMIGLIANA = 0.00193185265241
_M = RATE**2 * A**2 * B / GM

OMEGA_IE_E = np.array([0.0, 0.0, RATE])


def principal_radii(lat):
    """Meridian (R_M) and prime-vertical (R_N) radii of curvature at geodetic latitude lat."""
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - E2 * s2)
    return A * (1.0 - E2) / w**3, A / w


def gravity(lat, alt=0.0):
    """Normal gravity magnitude (m/s^2) at geodetic latitude and ellipsoidal height."""
    s2 = np.sin(lat) ** 2
    g = _GAMMA_E * (1.0 + _K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return g * (1.0 - 2.0 / A * (1.0 + F + _M - 2.0 * F * s2) * alt + 3.0 * alt**2 / A**2)


def lla_to_ecef(lat, lon, alt=0.0):
    """ECEF position (m) of a geodetic latitude, longitude, height."""
    _, rn = principal_radii(lat)
    cl = np.cos(lat)
    return np.array([(rn + alt) * cl * np.cos(lon),
                     (rn + alt) * cl * np.sin(lon),
                     (rn * (1.0 - E2) + alt) * np.sin(lat)])


def up_e(lat, lon):
    """The ellipsoid normal (local up) in e coordinates."""
    cl = np.cos(lat)
    return np.array([cl * np.cos(lon), cl * np.sin(lon), np.sin(lat)])


def lat_lon_from_up(up):
    """Geodetic latitude and longitude of the point whose normal is ``up`` (lon = 0 at a pole)."""
    up = np.asarray(up, dtype=float)
    horiz = np.hypot(up[0], up[1])
    return np.arctan2(up[2], horiz), (np.arctan2(up[1], up[0]) if horiz > 0 else 0.0)


def mat_ge(lat, lon):
    """C_e^g: ECEF to geographic ENU. Its rows are east, north, up in e coordinates."""
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0],
                     [-sl * co, -sl * so, cl],
                     [cl * co, cl * so, sl]])


def grid_angle(lat, lon):
    """Grid angle sigma (rad): grid north lies at true azimuth +sigma (clockwise)."""
    d = np.sqrt(1.0 - (np.cos(lat) * np.sin(lon)) ** 2)
    return np.arctan2(np.sin(lat) * np.sin(lon) / d, np.cos(lon) / d)


def mat_Ge(lat, lon):
    """C_e^G: ECEF to grid. Rows are grid east, grid north, up (conventions.md)."""
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    d = np.sqrt(1.0 - (cl * so) ** 2)
    return np.array([[-cl * cl * so * co / d, d, -sl * cl * so / d],
                     [-sl / d, 0.0, cl * co / d],
                     [cl * co, cl * so, sl]])


def mat_Gg(sigma):
    """C_g^G: rotation from geographic ENU to grid by the grid angle sigma."""
    c, s = np.cos(sigma), np.sin(sigma)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def omega_ie_G(lat, lon):
    """Earth rate in the grid frame, rad/s."""
    sig = grid_angle(lat, lon)
    cl = np.cos(lat)
    return RATE * np.array([-cl * np.sin(sig), cl * np.cos(sig), np.sin(lat)])


def grid_curvature(lat, lon, alt=0.0):
    """(1/R_x, 1/R_y, 1/tau, kappa) of the grid transport rate (alignment-math.md 2.5)."""
    rm, rn = principal_radii(lat)
    rm, rn = rm + alt, rn + alt
    sig = grid_angle(lat, lon)
    s2, c2 = np.sin(sig) ** 2, np.cos(sig) ** 2
    inv_rx = s2 / rm + c2 / rn
    inv_ry = c2 / rm + s2 / rn
    inv_tau = (1.0 / rm - 1.0 / rn) * np.sin(sig) * np.cos(sig)
    cl_sl = np.cos(lat) * np.sin(lon)
    kappa = cl_sl / np.sqrt(1.0 - cl_sl**2)
    return inv_rx, inv_ry, inv_tau, kappa


def transport_rate_G_matrix(lat, lon, alt=0.0):
    """M such that omega_eG^G = M @ v^G (3x3; no tan L term)."""
    inv_rx, inv_ry, inv_tau, kappa = grid_curvature(lat, lon, alt)
    return np.array([[inv_tau, -inv_ry, 0.0],
                     [inv_rx, -inv_tau, 0.0],
                     [kappa * inv_tau, -kappa * inv_ry, 0.0]])

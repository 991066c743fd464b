"""The three navigation frames of the comparison (grid, geographic, transverse) behind one interface.

A navigation frame n is carried by the mechanisation as the matrix C_e^n. It turns relative to the
earth with the transport rate omega_en^n = M(C_e^n) v^n. What distinguishes the methods is M:
- ``GridFrame`` (polar method): the grid curvature terms, no tan L (alignment-math.md 2.5);
- ``GeographicFrame`` (conventional): omega_U = v_E tan L / R_N, which overflows at the pole;
- ``TransverseFrame`` (transversal): the geographic form in the transverse earth frame, whose pole
  lies on the true equator (alignment-math.md 2.8), so tan L_t stays small near the true pole.

The horizontal part is the ellipsoid curvature turned into the frame's axes,
R K R^T with K = [[0, -1/R_M], [1/R_N, 0]] and R = C_g^n (2x2); the vertical row is a
frame-specific multiple of a horizontal row.

References: Zhou et al. 2013 (grid); Xu X., JHUST 2014 and PSINS base/polar insupdate_tenu.m,
pos2tpos.m (transverse); Titterton & Weston, "Strapdown Inertial Navigation Technology", 2nd ed.,
ch. 3 (geographic).
"""
from __future__ import annotations

import numpy as np

from . import earth

# e -> transverse-earth axes: x_t = z_e, y_t = x_e, z_t = y_e (the "XYZ -> YZX" relabelling).
_MAT_ET_E = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _curvature_in_frame(mat_ne, lat, lon, alt):
    """2x2 map from horizontal velocity in n to horizontal transport rate in n."""
    rm, rn = earth.principal_radii(lat)
    k = np.array([[0.0, -1.0 / (rm + alt)], [1.0 / (rn + alt), 0.0]])
    r = (mat_ne @ earth.mat_ge(lat, lon).T)[:2, :2]
    return r @ k @ r.T


class NavFrame:
    """A local-level navigation frame: z up, y the frame's 'north'."""

    name = "abstract"

    def mat_ne(self, lat, lon):
        """C_e^n at a position."""
        raise NotImplementedError

    def _vertical(self, mat_ne, lat, lon, alt):
        """(factor, row): omega_U = factor * (row of the horizontal transport-rate map)."""
        raise NotImplementedError

    def transport_matrix(self, mat_ne, alt=0.0):
        """M with omega_en^n = M @ v^n at the position that C_e^n encodes."""
        lat, lon = earth.lat_lon_from_up(mat_ne[2])
        m = np.zeros((3, 3))
        m[:2, :2] = _curvature_in_frame(mat_ne, lat, lon, alt)
        factor, row = self._vertical(mat_ne, lat, lon, alt)
        m[2, :2] = factor * m[row, :2]
        return m


class GridFrame(NavFrame):
    name = "polar"

    def mat_ne(self, lat, lon):
        return earth.mat_Ge(lat, lon)

    def transport_matrix(self, mat_ne, alt=0.0):
        lat, lon = earth.lat_lon_from_up(mat_ne[2])
        return earth.transport_rate_G_matrix(lat, lon, alt)


class GeographicFrame(NavFrame):
    name = "conventional"

    def mat_ne(self, lat, lon):
        return earth.mat_ge(lat, lon)

    def _vertical(self, mat_ne, lat, lon, alt):
        # The conventional mechanisation's tan L: this is what overflows near the pole.
        return np.tan(lat), 1


class TransverseFrame(NavFrame):
    name = "transversal"

    def mat_ne(self, lat, lon):
        lat_t, lon_t = earth.lat_lon_from_up(_MAT_ET_E @ earth.up_e(lat, lon))
        return earth.mat_ge(lat_t, lon_t) @ _MAT_ET_E

    def _vertical(self, mat_ne, lat, lon, alt):
        lat_t, _ = earth.lat_lon_from_up(_MAT_ET_E @ mat_ne[2])
        return np.tan(lat_t), 1


FRAMES = {"polar": GridFrame, "conventional": GeographicFrame, "transversal": TransverseFrame}


def make_frame(method: str) -> NavFrame:
    try:
        return FRAMES[method]()
    except KeyError:
        raise ValueError(f"method: expected one of {sorted(FRAMES)}, got {method!r}") from None

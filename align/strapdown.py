"""Batched strapdown: body attitude and velocity increments in a non-rotating frame, from IMU increments.

The integrator carries q_b_to_a, the body attitude relative to a non-rotating frame a (b0 during
coarse alignment, i afterwards), and turns each chunk of increments into the attitude at every
sample and the velocity increment of every sample expressed in a. Earth rotation and the
navigation frame are applied outside, analytically (C_i^n(t)), which keeps this loop free of
latitude terms. A whole chunk is one set of numpy operations: the running quaternion product is a
log2(n)-step scan.

Algorithm (two-sample form, linear-rate model within a sample):
  coning     dphi_k   = dtheta_k + (dtheta_{k-1} x dtheta_k) / 12
  rotation   dv_rot_k = (dtheta_k x dv_k) / 2
  sculling   dv_scl_k = (dtheta_{k-1} x dv_k + dv_{k-1} x dtheta_k) / 12
  attitude   q_k      = q_{k-1} * q(dphi_k)
  velocity   dv^a_k   = C(q_{k-1}) (dv_k + dv_rot_k + dv_scl_k)

References: Savage, "Strapdown inertial navigation integration algorithm design", parts 1-2,
J. Guid. Control Dyn. 21(1-2), 1998; Ignagni, "Efficient class of optimized coning compensation
algorithms", JGCD 19(2), 1996.
"""
from __future__ import annotations

import math

import numpy as np

from .rotations import cross, quat_cumprod, quat_from_rotvec, quat_multiply, quat_normalize, quat_rotate


class Strapdown:
    """Attitude q_b_to_a and per-sample velocity increments in frame a."""

    def __init__(self, q_b_to_a=(1.0, 0.0, 0.0, 0.0)):
        self.q = quat_normalize(np.asarray(q_b_to_a, dtype=float))
        self._prev_dtheta = None
        self._prev_dv = None

    def reset(self, q_b_to_a):
        """Restart from an attitude, forgetting the previous sample (after a gap)."""
        self.q = quat_normalize(np.asarray(q_b_to_a, dtype=float))
        self._prev_dtheta = None
        self._prev_dv = None

    @property
    def last_dtheta(self):
        """The last increment integrated (for the next sample's coning term), or None."""
        return self._prev_dtheta

    def rotate_frame(self, q_a_to_c):
        """Re-express the carried attitude in another non-rotating frame c (q_b_to_c = q_ac q_ba)."""
        self.q = quat_normalize(quat_multiply(q_a_to_c, self.q))

    def correct(self, rotvec_a):
        """Apply a small attitude correction given as a rotation vector in frame a."""
        self.q = quat_normalize(quat_multiply(quat_from_rotvec(rotvec_a), self.q))

    def _previous(self, x, prev):
        shifted = np.empty_like(x)
        shifted[1:] = x[:-1]
        shifted[0] = x[0] if prev is None else prev
        return shifted

    def process(self, dtheta_b, dv_b):
        """Integrate a chunk; returns (q_b_to_a at each sample end (n, 4), dv_a (n, 3))."""
        dtheta_b = np.asarray(dtheta_b, dtype=float)
        dv_b = np.asarray(dv_b, dtype=float)
        th_prev = self._previous(dtheta_b, self._prev_dtheta)
        dv_prev = self._previous(dv_b, self._prev_dv)
        if self._prev_dtheta is None:
            # No earlier sample: the first sample gets no coning/sculling term.
            th_prev[0] = dtheta_b[0]
            dv_prev[0] = dv_b[0]
        dphi = dtheta_b + cross(th_prev, dtheta_b) / 12.0
        dv_c = dv_b + 0.5 * cross(dtheta_b, dv_b) + (cross(th_prev, dv_b) + cross(dv_prev, dtheta_b)) / 12.0
        q_end = quat_multiply(self.q, quat_cumprod(quat_from_rotvec(dphi)))
        q_start = np.vstack([self.q[None, :], q_end[:-1]])
        dv_a = quat_rotate(q_start, dv_c)
        self.q = q_end[-1].copy()
        self._prev_dtheta = dtheta_b[-1].copy()
        self._prev_dv = dv_b[-1].copy()
        return q_end, dv_a


def propagate_attitude(q, prev_dtheta, dthetas):
    """Attitude only, sample by sample in plain floats: q_b_to_a after the increments dthetas.

    The same coning-corrected update as Strapdown.process, without velocity. It costs a few
    microseconds a sample, so the engine can extrapolate its published attitude over a handful of
    new samples at the IMU rate; and being strictly sequential it gives the same bits however
    the samples are grouped. Returns (q, last dtheta).
    """
    w, x, y, z = (float(c) for c in q)
    px, py, pz = (float(c) for c in prev_dtheta) if prev_dtheta is not None else (None, None, None)
    for rx, ry, rz in dthetas:
        ax, ay, az = rx, ry, rz
        if px is not None:
            ax, ay, az = (rx + (py * rz - pz * ry) / 12.0, ry + (pz * rx - px * rz) / 12.0,
                          rz + (px * ry - py * rx) / 12.0)
        px, py, pz = rx, ry, rz
        a2 = ax * ax + ay * ay + az * az
        if a2 < 1e-12:
            k, c = 0.5 - a2 / 48.0, 1.0 - a2 / 8.0
        else:
            a = math.sqrt(a2)
            k, c = math.sin(0.5 * a) / a, math.cos(0.5 * a)
        bx, by, bz = k * ax, k * ay, k * az
        w, x, y, z = (w * c - x * bx - y * by - z * bz, w * bx + x * c + y * bz - z * by,
                      w * by - x * bz + y * c + z * bx, w * bz + x * by - y * bx + z * c)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return np.array([w / n, x / n, y / n, z / n]), (None if px is None else np.array([px, py, pz]))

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

from .rotations import quat_normalize

# The hot loops work on component-major stacks ("columns": a quaternion stack is (4, n), a vector
# stack (3, n), a matrix stack (9, n) row-major), so that every numpy call streams over n samples.
# Products of two stacks are one outer product and one small matrix product with a constant
# coefficient table: two calls instead of the dozen of a component-wise formula. Each output is
# the same few products with +-1 (or +-2) coefficients, the other table entries being exact zeros.


def _table(shape, entries):
    out = np.zeros(shape)
    for (row, col), value in entries.items():
        out[row, col] = value
    return out


# a x b: component c = sum T[c, 3 i + j] a_i b_j.
_CROSS = _table((3, 9), {(0, 5): 1, (0, 7): -1, (1, 6): 1, (1, 2): -1, (2, 1): 1, (2, 3): -1})
# C_b^a of a unit q_b_to_a, row-major: I + T @ (q q^T) (the form of rotations.mat_from_quat).
_QMAT = _table((9, 16), {
    (0, 10): -2, (0, 15): -2,
    (1, 6): 2, (1, 3): -2,
    (2, 7): 2, (2, 2): 2,
    (3, 6): 2, (3, 3): 2,
    (4, 5): -2, (4, 15): -2,
    (5, 11): 2, (5, 1): -2,
    (6, 7): 2, (6, 2): -2,
    (7, 11): 2, (7, 1): 2,
    (8, 5): -2, (8, 10): -2,
})
_EYE9 = np.eye(3).reshape(9, 1)


def mat_from_quat_cols(q):
    """C_b^a of unit quaternions (4, n) as row-major matrix stacks (9, n)."""
    return _QMAT @ (q[:, None, :] * q[None, :, :]).reshape(16, -1) + _EYE9


def _scan_pair(a, b):
    """In-place Hillis-Steele scan of quaternions held as complex pairs (see quat_cumprod_cols)."""
    n = a.shape[0]
    step = 1
    while step < n:
        a0, b0, a1, b1 = a[:-step], b[:-step], a[step:], b[step:]
        new_a = a0 * a1 - b0 * b1.conj()
        np.add(a0 * b1, b0 * a1.conj(), out=b1)            # reads only old values
        a1[...] = new_a
        step *= 2


def quat_cumprod_cols(q):
    """Running products q_0, q_0 q_1, ..., q_0 ... q_{n-1} of a stack (4, n), renormalised.

    The Hillis-Steele scan of rotations.quat_cumprod (log2(n) vectorised products), with each
    quaternion w + x i + y j + z k held as the complex pair (a, b) = (w + x i, y + z i), q = a + b j:
    then q1 q2 = (a1 a2 - b1 conj(b2)) + (a1 b2 + b1 conj(a2)) j, a handful of complex operations
    per level instead of sixteen real products.
    """
    n = q.shape[1]
    pair = np.empty((2, n), dtype=complex)
    parts = pair.view(float).reshape(2, n, 2)          # [a | b, sample, real | imag]
    parts[0, :, 0], parts[0, :, 1], parts[1, :, 0], parts[1, :, 1] = q
    _scan_pair(pair[0], pair[1])
    out = parts.transpose(0, 2, 1).reshape(4, n)
    out /= np.sqrt(np.einsum("in,in->n", out, out))
    return out


def _coning_sculling_table():
    """(6, 36): [dphi - dtheta; dv_c - dv] from the outer products of the four pairs
    (dtheta_prev, dtheta), (dtheta_prev, dv), (dtheta, dv), (dtheta, dv_prev), 9 each."""
    out = np.zeros((6, 36))
    for pair, rows, scale in ((0, slice(0, 3), 1.0 / 12.0), (1, slice(3, 6), 1.0 / 12.0),
                              (2, slice(3, 6), 0.5), (3, slice(3, 6), -1.0 / 12.0)):
        out[rows, 9 * pair:9 * pair + 9] = scale * _CROSS
    return out


_CONING_SCULLING = _coning_sculling_table()


class Strapdown:
    """Attitude q_b_to_a and per-sample velocity increments in frame a."""

    CHUNK = 4096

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
        self.q = _quat_mul_normalized(np.asarray(q_a_to_c, dtype=float).tolist(), self.q.tolist())

    def correct(self, rotvec_a):
        """Apply a small attitude correction given as a rotation vector in frame a."""
        self.q = _quat_mul_normalized(_quat_from_rotvec_scalar(*np.asarray(rotvec_a, dtype=float).tolist()),
                                      self.q.tolist())

    def process(self, dtheta_b, dv_b):
        """Integrate a chunk; returns (q_b_to_a at each sample end (n, 4), dv_a (n, 3))."""
        th = np.asarray(dtheta_b, dtype=float).T
        dv = np.asarray(dv_b, dtype=float).T
        q_end, _, dv_a = self.process_cols(th, dv)
        return q_end.T, dv_a.T

    def process_cols(self, dtheta_b, dv_b):
        """process() on component-major stacks: dtheta_b, dv_b (3, n).

        Returns (q_end (4, n), mats (9, n + 1): C_b^a row-major at the start of the chunk and at
        every sample end, dv_a (3, n)). A long chunk is integrated in pieces of CHUNK samples,
        whose temporaries stay in cache (the result does not depend on the chunking).
        """
        n = dtheta_b.shape[1]
        if n <= self.CHUNK:
            return self._process_piece(dtheta_b, dv_b)
        q_end, mats, dv_a = [], [], []
        for a in range(0, n, self.CHUNK):
            q, m, d = self._process_piece(dtheta_b[:, a:a + self.CHUNK], dv_b[:, a:a + self.CHUNK])
            q_end.append(q)
            mats.append(m if a == 0 else m[:, 1:])
            dv_a.append(d)
        return np.concatenate(q_end, axis=1), np.concatenate(mats, axis=1), np.concatenate(dv_a, axis=1)

    def _process_piece(self, dtheta_b, dv_b):
        n = dtheta_b.shape[1]
        # x = [dtheta_prev, dtheta, dv_prev, dv] per sample: without an earlier sample the first
        # one gets no coning/sculling term (the cross products of a sample with itself vanish).
        x = np.empty((4, 3, n))
        x[1] = dtheta_b
        x[3] = dv_b
        x[0, :, 1:] = dtheta_b[:, :-1]
        x[2, :, 1:] = dv_b[:, :-1]
        if self._prev_dtheta is None:
            x[0::2, :, 0] = x[1::2, :, 0]
        else:
            x[0, :, 0] = self._prev_dtheta
            x[2, :, 0] = self._prev_dv
        # coning:   dphi = dtheta + (dtheta_prev x dtheta) / 12
        # rotation and sculling: dv_c = dv + (dtheta x dv) / 2 + (dtheta_prev x dv + dv_prev x dtheta) / 12
        left, right = x[[0, 0, 1, 1]], x[[1, 3, 3, 2]]
        inc = _CONING_SCULLING @ (left[:, :, None, :] * right[:, None, :, :]).reshape(36, n)
        inc += x[1::2].reshape(6, n)
        dphi, dv_c = inc[:3], inc[3:]
        # quaternions [start, q(dphi_1), ..., q(dphi_n)] as complex pairs, scanned
        pair = np.empty((2, n + 1), dtype=complex)
        parts = pair.view(float).reshape(2, n + 1, 2)      # [w + x i | y + z i, sample, re | im]
        parts[:, 0, :] = self.q.reshape(2, 2)
        a2 = np.einsum("in,in->n", dphi, dphi)
        a = np.sqrt(a2)
        if a.min() >= 1e-6:
            half = 0.5 * a
            np.cos(half, out=parts[0, 1:, 0])
            k = np.sin(half) / a
        else:
            # sin(a/2)/a by its series where a is tiny, to keep full precision.
            small = a < 1e-6
            parts[0, 1:, 0] = np.where(small, 1.0 - a2 / 8.0, np.cos(0.5 * a))
            k = np.where(small, 0.5 - a2 / 48.0, np.sin(0.5 * a) / np.where(small, 1.0, a))
        np.multiply(k, dphi[0], out=parts[0, 1:, 1])
        np.multiply(k, dphi[1], out=parts[1, 1:, 0])
        np.multiply(k, dphi[2], out=parts[1, 1:, 1])
        _scan_pair(pair[0], pair[1])
        quats = parts.transpose(0, 2, 1).reshape(4, n + 1)
        quats /= np.sqrt(np.einsum("in,in->n", quats, quats))
        mats = mat_from_quat_cols(quats)
        # dv^a_k = C(q_{k-1}) dv_c_k
        dv_a = (mats[:, :-1].reshape(3, 3, n) * dv_c[None, :, :]).sum(axis=1)
        q_end = quats[:, 1:]
        self.q = q_end[:, -1].copy()
        self._prev_dtheta = x[1, :, -1].copy()
        self._prev_dv = x[3, :, -1].copy()
        return q_end, mats, dv_a


def _quat_mul_normalized(q, r):
    """q * r (lists w, x, y, z) in plain floats, normalised, as an array."""
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = r
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    return np.array([w / norm, x / norm, y / norm, z / norm])


def _quat_from_rotvec_scalar(x, y, z):
    """rotations.quat_from_rotvec of one rotation vector, in plain floats; a list."""
    a2 = x * x + y * y + z * z
    a = math.sqrt(a2)
    if a < 1e-6:
        k, w = 0.5 - a2 / 48.0, 1.0 - a2 / 8.0
    else:
        k, w = math.sin(0.5 * a) / a, math.cos(0.5 * a)
    return [w, k * x, k * y, k * z]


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

"""Rotations: quaternions, direction cosine matrices, rotation vectors and the published Euler angles.

Conventions (../shared/spec/conventions.md):
- ``mat_ab`` (C_b^a) maps vectors from frame b to frame a: ``v_a = mat_ab @ v_b``.
- Quaternions are Hamilton, scalar first ``[w, x, y, z]``; ``q_b_to_a`` is the quaternion of C_b^a.
- Euler angles: ``C_b^n = Rz(-heading) Rx(pitch) Ry(roll)`` with active rotations about the n axes
  (n is ENU-like: x east, y north, z up; body x starboard, y bow, z up). Heading clockwise from
  north in [0, 360), pitch + bow up, roll + starboard down.

Every function accepts a single item or a stack (leading axes) and is vectorised with numpy.

References: Savage, "Strapdown Analytics" (2000), ch. 3; Shuster, "A survey of attitude
representations", J. Astronaut. Sci. 41(4), 1993.
"""
from __future__ import annotations

import math

import numpy as np


def skew(v):
    """Cross-product matrix [v x], so that ``skew(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def unskew(m):
    """The vector of the antisymmetric part of m (inverse of ``skew``)."""
    m = np.asarray(m, dtype=float)
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2],
                           m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)




def rot_z(a):
    """Active rotation by angle a (rad) about z; a may be an array (returns a stack)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    out[..., 2, 2] = 1.0
    return out


def mat_from_euler(roll, pitch, heading):
    """C_b^n from roll, pitch, heading in radians (arrays broadcast to a stack)."""
    r, p, h = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (roll, pitch, heading)))
    cr, sr, cp, sp, ch, sh = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(h), np.sin(h)
    out = np.empty(r.shape + (3, 3))
    out[..., 0, 0] = ch * cr + sh * sp * sr
    out[..., 0, 1] = sh * cp
    out[..., 0, 2] = ch * sr - sh * sp * cr
    out[..., 1, 0] = -sh * cr + ch * sp * sr
    out[..., 1, 1] = ch * cp
    out[..., 1, 2] = -sh * sr - ch * sp * cr
    out[..., 2, 0] = -cp * sr
    out[..., 2, 1] = sp
    out[..., 2, 2] = cp * cr
    return out


def euler_from_mat(mat_nb):
    """(roll, pitch, heading) in radians from C_b^n; heading in [0, 2 pi)."""
    m = np.asarray(mat_nb, dtype=float)
    pitch = np.arcsin(np.clip(m[..., 2, 1], -1.0, 1.0))
    roll = np.arctan2(-m[..., 2, 0], m[..., 2, 2])
    heading = np.mod(np.arctan2(m[..., 0, 1], m[..., 1, 1]), 2.0 * np.pi)
    return roll, pitch, heading


def mat_from_euler_deg(rph_deg):
    """C_b^n from [roll, pitch, heading] in degrees."""
    r, p, h = np.radians(np.asarray(rph_deg, dtype=float)).T
    return mat_from_euler(r, p, h)


def euler_deg_from_mat(mat_nb):
    """[roll, pitch, heading] in degrees from C_b^n."""
    return np.degrees(np.stack(euler_from_mat(mat_nb), axis=-1))


def cross(a, b):
    """Cross product over the last axis (numpy's np.cross costs ~10x more on small stacks)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def quat_multiply(q, r):
    """Hamilton product q * r."""
    q, r = np.asarray(q, dtype=float), np.asarray(r, dtype=float)
    w1, x1, y1, z1 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    w2, x2, y2, z2 = r[..., 0], r[..., 1], r[..., 2], r[..., 3]
    out = np.empty(np.broadcast_shapes(q.shape, r.shape))
    out[..., 0] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    out[..., 1] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    out[..., 2] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    out[..., 3] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    return out



def quat_normalize(q):
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q):
    """The same rotation with w >= 0, as published."""
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_from_rotvec(rv):
    """Quaternion of the rotation vector rv (rad), exact for any angle, series near zero."""
    rv = np.asarray(rv, dtype=float)
    a2 = np.sum(rv * rv, axis=-1, keepdims=True)
    a = np.sqrt(a2)
    small = a < 1e-6
    # sin(a/2)/a by its series where a is tiny, to keep full precision.
    k = np.where(small, 0.5 - a2 / 48.0, np.sin(0.5 * a) / np.where(small, 1.0, a))
    w = np.where(small, 1.0 - a2 / 8.0, np.cos(0.5 * a))
    return np.concatenate([w, k * rv], axis=-1)


def rotvec_from_quat(q):
    """Rotation vector (rad, angle in [0, pi]) of a quaternion."""
    q = quat_canonical(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s < 1e-12, 2.0, angle / np.where(s < 1e-12, 1.0, s))
    return k * v


def mat_from_quat(q):
    """C_b^a from q_b_to_a."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def quat_from_mat(m):
    """q_b_to_a (w >= 0) from C_b^a, Shepperd's method (stable for every rotation).

    Vectorised over a stack: every matrix takes the branch of its largest of (trace, diagonal),
    as the scalar method does, so the results do not depend on the stack they are in."""
    m = np.asarray(m, dtype=float)
    if m.shape == (3, 3):
        return quat_canonical(_quat_from_mat_one(m.tolist()))
    c = m.reshape(-1, 3, 3)
    c00, c01, c02 = c[:, 0, 0], c[:, 0, 1], c[:, 0, 2]
    c10, c11, c12 = c[:, 1, 0], c[:, 1, 1], c[:, 1, 2]
    c20, c21, c22 = c[:, 2, 0], c[:, 2, 1], c[:, 2, 2]
    tr = c00 + c11 + c22
    k = np.argmax(np.stack([tr, c00, c11, c22], axis=-1), axis=-1)
    # the pivot component of each branch, then the other three from sums and differences
    big = 0.5 * np.sqrt(np.choose(k, [1.0 + tr, 1.0 + 2 * c00 - tr, 1.0 + 2 * c11 - tr,
                                      1.0 + 2 * c22 - tr]))
    d4 = 4 * big
    a, b, e = c21 - c12, c02 - c20, c10 - c01          # 4w * (x, y, z)
    f, g, h = c01 + c10, c02 + c20, c12 + c21          # 4x*y, 4x*z, 4y*z
    w = np.choose(k, [big, a / d4, b / d4, e / d4])
    x = np.choose(k, [a / d4, big, f / d4, g / d4])
    y = np.choose(k, [b / d4, f / d4, big, h / d4])
    z = np.choose(k, [e / d4, g / d4, h / d4, big])
    out = np.stack([w, x, y, z], axis=-1)
    return quat_canonical(out.reshape(m.shape[:-2] + (4,)))


def _quat_from_mat_one(c):
    """Shepperd's method for one matrix (nested lists) in plain floats: the same operations as
    the vectorised branch, without the numpy call overhead (the engine calls it per state)."""
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = c
    tr = c00 + c11 + c22
    cand = [tr, c00, c11, c22]
    k = cand.index(max(cand))
    big = 0.5 * math.sqrt([1.0 + tr, 1.0 + 2 * c00 - tr, 1.0 + 2 * c11 - tr, 1.0 + 2 * c22 - tr][k])
    d4 = 4 * big
    a, b, e = c21 - c12, c02 - c20, c10 - c01
    f, g, h = c01 + c10, c02 + c20, c12 + c21
    q = ([big, a / d4, b / d4, e / d4], [a / d4, big, f / d4, g / d4],
         [b / d4, f / d4, big, h / d4], [e / d4, g / d4, h / d4, big])[k]
    return np.array(q)


def quat_rotate(q, v):
    """v rotated by q: the vector part of q * v * conj(q)."""
    q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
    u, w = q[..., 1:], q[..., :1]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def quat_cumprod(q):
    """Running products q[0], q[0]*q[1], ..., q[0]*...*q[n-1] of a stack (n, 4).

    A Hillis-Steele scan: log2(n) vectorised multiplications instead of n Python steps, which is
    what makes the batched strapdown fast. Products are renormalised once at the end.
    """
    out = np.array(q, dtype=float, copy=True)
    n = out.shape[0]
    step = 1
    while step < n:
        out[step:] = quat_multiply(out[:-step], out[step:])
        step *= 2
    return quat_normalize(out)

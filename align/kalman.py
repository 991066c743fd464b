"""Discrete Kalman filter numerics: van Loan discretisation, Joseph-form update, chi-square gating.

- ``discretize(F, Q, dt)``: exact Phi = exp(F dt) and Qd = int exp(F s) Q exp(F s)^T ds by van
  Loan's block-matrix exponential; the exponential by scaling and squaring of a Taylor series
  (the matrices are small and well scaled, so this is accurate to rounding).
- ``update``: Joseph form with a Cholesky-based gain; returns the normalised innovation squared
  (NIS) for monitoring; P stays symmetric.
- ``chi2_quantile``: exact for 1 and 2 degrees of freedom, Wilson-Hilferty above (within 1 % for
  the gate probabilities used here).

References: Van Loan, "Computing integrals involving the matrix exponential", IEEE TAC 23(3),
1978; Bucy & Joseph, "Filtering for stochastic processes", 1968; Bar-Shalom, Li, Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 5.4 (gating);
pyins.kalman and navlie (designs compared in ../shared/research/anchors.md).
"""
from __future__ import annotations

import functools
import math
from statistics import NormalDist

import numpy as np

# Taylor coefficients 1/k!, k = 0..15, grouped for the Paterson-Stockmeyer evaluation below.
_TAYLOR = np.array([1.0 / math.factorial(k) for k in range(16)]).reshape(4, 4)


def _norm_inf(m):
    return float(np.abs(m).sum(axis=1).max())


def expm(a):
    """Matrix exponential by scaling and squaring of a degree-15 Taylor series.

    The series is evaluated in Paterson-Stockmeyer form, sum_j (X^4)^j B_j with B_j a
    combination of I, X, X^2, X^3: six matrix products instead of fourteen. The scaling is chosen
    as in Al-Mohy and Higham (SIAM J. Matrix Anal. Appl. 31(3), 2009) from
    alpha = max(||X^4||^(1/4), ||X^5||^(1/5)), which bounds ||X^k||^(1/k) for every k >= 12:
    X / 2^s has alpha <= 1/4, so the truncation error (1/4)^16 / 16! is far below rounding, as with
    the plain 1-norm rule, but a strongly non-normal X (the van Loan block of a chain of
    integrators, ||X^4||^(1/4) << ||X||) needs far fewer squarings. The powers are formed once, at
    the 1-norm scaling, and rescaled exactly (by powers of two).
    """
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    norm = _norm_inf(a) if a.size else 0.0
    squarings = int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    powers = np.empty((4, n, n))
    powers[0] = _identity(n)
    np.multiply(a, 2.0**-squarings, out=powers[1])
    np.matmul(powers[1], powers[1], out=powers[2])
    np.matmul(powers[2], powers[1], out=powers[3])
    x4 = powers[2] @ powers[2]
    if squarings:
        alpha = max(_norm_inf(x4) ** 0.25, _norm_inf(x4 @ powers[1]) ** 0.2)
        # fewest squarings s with alpha * 2^(squarings - s) <= 1/4
        fewer = squarings if alpha == 0.0 else min(squarings, int(math.floor(math.log2(0.25 / alpha))))
        if fewer > 0:
            squarings -= fewer
            for k in (1, 2, 3):
                powers[k] *= 2.0 ** (k * fewer)
            x4 *= 2.0 ** (4 * fewer)
    b = (_TAYLOR @ powers.reshape(4, n * n)).reshape(4, n, n)
    result = b[3]
    for j in (2, 1, 0):
        result = x4 @ result + b[j]
    for _ in range(squarings):
        result = result @ result
    return result


def expm_taylor(a):
    """The plain form of expm (degree-14 Taylor series term by term): a reference for tests."""
    a = np.asarray(a, dtype=float)
    norm = np.max(np.sum(np.abs(a), axis=1)) if a.size else 0.0
    squarings = max(0, int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0)
    x = a / (2.0**squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 15):
        term = term @ x / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def discretize(f, q, dt):
    """(Phi, Qd) of dx = F x dt + w, E[w w^T] = Q dt, over a step dt (van Loan)."""
    n = f.shape[0]
    block = np.zeros((2 * n, 2 * n))
    np.multiply(f, -dt, out=block[:n, :n])
    np.multiply(q, dt, out=block[:n, n:])
    np.multiply(f.T, dt, out=block[n:, n:])
    e = expm(block)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    return phi, 0.5 * (qd + qd.T)


def predict(p, phi, qd):
    p = phi @ p @ phi.T + qd
    return 0.5 * (p + p.T)


def innovation_cov(p, h, r):
    return h @ p @ h.T + r


def _not_pd():
    return np.linalg.LinAlgError("Matrix is not positive definite")


def _spd_inverse_small(s):
    """S^-1 = L^-T L^-1 of a symmetric positive definite 1x1, 2x2 or 3x3 matrix (lower triangle
    used), through its Cholesky factor L, in plain floats: numpy's call overhead dominates at this
    size. Returns nested lists."""
    n = len(s)
    if n == 1:
        s00 = s[0][0]
        if not s00 > 0.0:
            raise _not_pd()
        return [[1.0 / s00]]
    if n == 2:
        (s00, _), (s10, s11) = s
        if not s00 > 0.0:
            raise _not_pd()
        l00 = math.sqrt(s00)
        l10 = s10 / l00
        d1 = s11 - l10 * l10
        if not d1 > 0.0:
            raise _not_pd()
        l11 = math.sqrt(d1)
        # M = L^-1 (lower triangular)
        m00, m11 = 1.0 / l00, 1.0 / l11
        m10 = -l10 * m00 * m11
        return [[m00 * m00 + m10 * m10, m10 * m11], [m10 * m11, m11 * m11]]
    (s00, _, _), (s10, s11, _), (s20, s21, s22) = s
    if not s00 > 0.0:
        raise _not_pd()
    l00 = math.sqrt(s00)
    l10, l20 = s10 / l00, s20 / l00
    d1 = s11 - l10 * l10
    if not d1 > 0.0:
        raise _not_pd()
    l11 = math.sqrt(d1)
    l21 = (s21 - l20 * l10) / l11
    d2 = s22 - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        raise _not_pd()
    l22 = math.sqrt(d2)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    m21 = -l21 * m11 * m22
    m20 = -(l20 * m00 + l21 * m10) * m22
    # (M^T M)_ij = sum_k M_ki M_kj over k >= max(i, j)
    i01 = m10 * m11 + m20 * m21
    i02 = m20 * m22
    i12 = m21 * m22
    return [[m00 * m00 + m10 * m10 + m20 * m20, i01, i02],
            [i01, m11 * m11 + m21 * m21, i12],
            [i02, i12, m22 * m22]]


def spd_inverse(s):
    """S^-1 of a symmetric positive definite matrix through its Cholesky factor (L^-T L^-1).

    Raises numpy.linalg.LinAlgError if S is not positive definite. Up to 3x3 in plain floats."""
    s = np.asarray(s, dtype=float)
    n = s.shape[0]
    if n > 3:
        inv_lower = np.linalg.solve(np.linalg.cholesky(s), np.eye(n))
        return inv_lower.T @ inv_lower
    return np.array(_spd_inverse_small(s.tolist()))


def nis(innovation, s):
    """Normalised innovation squared e^T S^-1 e."""
    s = np.asarray(s, dtype=float)
    if s.shape[0] > 3:
        lower = np.linalg.cholesky(s)
        w = np.linalg.solve(lower, innovation)
        return float(w @ w)
    e = np.asarray(innovation, dtype=float).tolist()
    inv = _spd_inverse_small(s.tolist())
    if len(e) == 3:
        (a, b, c), (_, d, f), (_, _, g) = inv
        x, y, z = e
        return a * x * x + d * y * y + g * z * z + 2.0 * (b * x * y + c * x * z + f * y * z)
    return sum(e[i] * sum(inv[i][j] * e[j] for j in range(len(e))) for i in range(len(e)))


def update(x, p, innovation, h, r):
    """Joseph-form measurement update; returns (x, P)."""
    hp = h @ p
    s = hp @ h.T + r
    # K = P H^T S^-1 through the Cholesky factor of S.
    if s.shape[0] <= 3:
        k = hp.T @ np.array(_spd_inverse_small(s.tolist()))     # spd_inverse, its small case
    else:
        lower = np.linalg.cholesky(s)
        k = np.linalg.solve(lower.T, np.linalg.solve(lower, hp)).T
    x = x + k @ innovation
    u = _identity(len(x)) - k @ h
    p = u @ p @ u.T + k @ r @ k.T
    return x, 0.5 * (p + p.T)


def update_selected(x, p, innovation, rows: slice, r):
    """update() for an H that selects the states ``rows`` (identity there, zero elsewhere):
    H P, H P H^T and K H are then rows, entries and columns of P and K, read instead of
    multiplied (exactly the products' values: the other terms are exact zeros)."""
    hp = p[rows]
    s = hp[:, rows] + r
    if s.shape[0] <= 3:
        k = hp.T @ np.array(_spd_inverse_small(s.tolist()))
    else:
        lower = np.linalg.cholesky(s)
        k = np.linalg.solve(lower.T, np.linalg.solve(lower, hp)).T
    x = x + k @ innovation
    u = _identity(len(x)).copy()
    u[:, rows] -= k
    p = u @ p @ u.T + k @ r @ k.T
    return x, 0.5 * (p + p.T)


@functools.lru_cache(maxsize=8)
def _identity(n):
    out = np.eye(n)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=64)
def chi2_quantile(prob, dof):
    """Chi-square quantile; exact for 1 and 2 degrees of freedom, Wilson-Hilferty above."""
    if dof == 1:
        return NormalDist().inv_cdf(0.5 + 0.5 * prob) ** 2
    if dof == 2:
        return -2.0 * math.log(1.0 - prob)
    z = NormalDist().inv_cdf(prob)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3

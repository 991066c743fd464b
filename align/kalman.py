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

import math
from statistics import NormalDist

import numpy as np


def expm(a):
    """Matrix exponential by scaling and squaring of a degree-14 Taylor series."""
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
    block[:n, :n] = -f
    block[:n, n:] = q
    block[n:, n:] = f.T
    e = expm(block * dt)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    return phi, 0.5 * (qd + qd.T)


def predict(p, phi, qd):
    p = phi @ p @ phi.T + qd
    return 0.5 * (p + p.T)


def innovation_cov(p, h, r):
    return h @ p @ h.T + r


def nis(innovation, s):
    """Normalised innovation squared e^T S^-1 e."""
    lower = np.linalg.cholesky(s)
    w = np.linalg.solve(lower, innovation)
    return float(w @ w)


def update(x, p, innovation, h, r):
    """Joseph-form measurement update; returns (x, P)."""
    s = innovation_cov(p, h, r)
    lower = np.linalg.cholesky(s)
    # K = P H^T S^-1 through the Cholesky factor of S.
    k = np.linalg.solve(lower.T, np.linalg.solve(lower, h @ p)).T
    x = x + k @ innovation
    u = np.eye(len(x)) - k @ h
    p = u @ p @ u.T + k @ r @ k.T
    return x, 0.5 * (p + p.T)


def chi2_quantile(prob, dof):
    """Chi-square quantile; exact for 1 and 2 degrees of freedom, Wilson-Hilferty above."""
    if dof == 1:
        return NormalDist().inv_cdf(0.5 + 0.5 * prob) ** 2
    if dof == 2:
        return -2.0 * math.log(1.0 - prob)
    z = NormalDist().inv_cdf(prob)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3

"""Inertial-frame coarse alignment on a rocking base: C_b0^i from the slow cone of gravity.

Seen from inertial space, gravity at an earth-fixed point turns about the earth axis once a
sidereal day. The body-side integral of specific force in the frozen body frame b0,
V_b0(t) = int C_b^b0 f^b dt, equals C_i^b0 V_i(t) with V_i(t) = -int g^i dt known analytically
from the latitude, plus sway terms. Integrating smooths the zero-mean rocking accelerations
("integral smoothing"). Two forms:

- velocity integral V (the seed paper, sec. 3),
- position integral P = int V dt (alignment-math.md 3.2, 3.4; PSINS aligni0 returns it).

A vehicle that starts in mid-sway carries an initial sway velocity u0: it adds the constant
-C_i^b0 u0 to V and the ramp -C_i^b0 u0 t to P, which near the pole swamps the heading signal
(that grows only as g cos L w t^2/2). So instead of a double vector at two instants, we solve
Wahba's problem over all samples of the smoothed integrals with those nuisance terms projected
out (a constant for V; a constant and a ramp for P): H = sum r~ b~^T with r~, b~ the residuals of a
least-squares fit of the nuisance basis, then C = U diag(1, 1, det) V^T (Markley's SVD).

The covariance is the Wahba least-squares covariance from the fit residuals, inflated for their
time correlation, plus the bias-limited floors (alignment-math.md 6):
level nabla/g, heading eps_E/(w_ie cos L) + nabla_E tan L/g.

References: Qin Y. et al., "A clever way of SINS coarse alignment despite rocking ship",
J. NWPU 23(5), 2005; Silson, "Coarse alignment of a ship's strapdown inertial attitude reference
system using velocity loci", IEEE TIM 60(6), 2011; Markley, "Attitude determination using vector
observations and the singular value decomposition", J. Astronaut. Sci. 36(3), 1988; PSINS
aligni0.m, i0fvp.m.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import earth
from .rotations import skew

FORMS = ("velocity", "position")


def reference_integrals(t, lat, lon, alt=0.0):
    """V_i(t) = -int_0^t g^i and P_i(t) = int_0^t V_i, frame i = e frozen at t = 0; shape (n, 3).

    Written with half-angle identities so that the small-angle differences lose no precision.
    """
    t = np.asarray(t, dtype=float)
    g, w = earth.gravity(lat, alt), earth.RATE
    cl, sl = np.cos(lat), np.sin(lat)
    x = w * t
    h = np.sin(0.5 * x)
    # sin(l+x) - sin l = 2 cos(l+x/2) sin(x/2); cos l - cos(l+x) = 2 sin(l+x/2) sin(x/2)
    v = np.stack([cl * 2.0 * np.cos(lon + 0.5 * x) * h / w,
                  cl * 2.0 * np.sin(lon + 0.5 * x) * h / w,
                  sl * t], axis=-1) * g
    # int_0^t (sin(l+ws) - sin l) ds / w = (cos l - cos(l+x) - x sin l) / w^2, and alike;
    # x - sin x and 1 - cos x by their stable forms.
    one_minus_cos = 2.0 * h * h
    x_minus_sin = np.where(np.abs(x) < 1e-3, x**3 / 6.0 - x**5 / 120.0, x - np.sin(x))
    px = (np.cos(lon) * one_minus_cos + np.sin(lon) * (np.sin(x) - x)) / w**2
    py = (np.sin(lon) * one_minus_cos + np.cos(lon) * x_minus_sin) / w**2
    p = np.stack([cl * px, cl * py, sl * t * t / 2.0], axis=-1) * g
    return v, p


@dataclass
class CoarseResult:
    mat_ib0: np.ndarray        # C_b0^i
    cov_i: np.ndarray          # 3x3 covariance of the attitude error of C_b0^i, in i (rad^2)
    residual_rms: float        # of the fitted integral (m/s or m)
    n_samples: int
    form: str


def _project_out(t, vectors, order):
    """Residuals of a least-squares polynomial fit of degree `order` in t (order -1: none)."""
    if order < 0:
        return vectors
    tau = t / max(t[-1], 1e-9)
    basis = np.vander(tau, order + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(basis, vectors, rcond=None)
    return vectors - basis @ coef


def _correlation_samples(residual):
    """Integrated autocorrelation length (in samples) of the residual series, at least 1."""
    r = residual - residual.mean(axis=0)
    n = len(r)
    if n < 8:
        return 1.0
    var = np.sum(r * r)
    if var <= 0:
        return 1.0
    tau = 1.0
    for lag in range(1, n // 4):
        rho = np.sum(r[lag:] * r[:-lag]) / var
        if rho <= 0.05:
            break
        tau += 2.0 * rho
    return tau


def smooth(vectors, lengths):
    """Cascade of moving averages (lengths in samples): a low-pass that maps polynomials to
    polynomials of the same degree, so the nuisance model still holds after it."""
    for m in lengths:
        c = np.cumsum(np.vstack([np.zeros((1, vectors.shape[1])), vectors]), axis=0)
        vectors = (c[m:] - c[:-m]) / m
    return vectors


def solve_wahba(t, ref, body, order):
    """Rotation C (body = C ref) over all samples with a nuisance polynomial removed.

    Returns (C, cov_ref, residual_rms) where cov_ref is the covariance of the rotation error
    expressed on the reference side.
    """
    r = _project_out(t, ref, order)
    b = _project_out(t, body, order)
    h = b.T @ r                                    # sum b r^T
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt))
    mat = u @ np.diag([1.0, 1.0, d]) @ vt          # C: ref -> body
    resid = b - r @ mat.T
    dof = max(3 * len(t) - 3 - 3 * (order + 1), 1)
    sigma2 = np.sum(resid * resid) / dof
    # Wahba LS information: sum [r~ x]^T [r~ x]; residuals are time-correlated, so scale by
    # their correlation length to count independent samples honestly.
    info = np.einsum("ni,nj->ij", r, r)
    info = np.trace(info) * np.eye(3) - info
    cov = sigma2 * _correlation_samples(resid) * np.linalg.pinv(info)
    return mat, cov, float(np.sqrt(sigma2))


class CoarseAligner:
    """Accumulates the body-side integrals at a decimated rate and solves for C_b0^i."""

    # Moving-average lengths relative to the longest: incommensurate, so that their zeros fall on
    # different sea periods (measured: 0.001 deg residual heading error from sway, S85 at 120 s).
    SMOOTHING_RATIOS = (1.0, 0.77, 0.6)

    def __init__(self, lat, lon, alt=0.0, form="position", decimation_s=0.1, smoothing_s=20.0):
        if form not in FORMS:
            raise ValueError(f"coarse form: expected one of {FORMS}, got {form!r}")
        self.lat, self.lon, self.alt, self.form = lat, lon, alt, form
        self.decimation_s = decimation_s
        self.smoothing_s = smoothing_s
        self._v = np.zeros(3)          # running V_b0
        self._p = np.zeros(3)          # running P_b0
        self._t = 0.0
        self._next_keep = decimation_s
        self._rows_t: list[float] = []
        self._rows_v: list[np.ndarray] = []
        self._rows_p: list[np.ndarray] = []

    @property
    def elapsed(self):
        return self._t

    def add(self, dt, dv_b0):
        """Add a chunk of velocity increments in b0 (n, 3), each over the interval dt (n,)."""
        dt = np.asarray(dt, dtype=float)
        v = self._v + np.cumsum(dv_b0, axis=0)
        v_prev = np.vstack([self._v[None, :], v[:-1]])
        p = self._p + np.cumsum(0.5 * (v + v_prev) * dt[:, None], axis=0)
        t = self._t + np.cumsum(dt)
        keep = []
        # Decimate at fixed times so the solution does not depend on the chunking.
        while self._next_keep <= t[-1] + 1e-12:
            keep.append(int(np.searchsorted(t, self._next_keep - 1e-9)))
            self._next_keep += self.decimation_s
        for k in keep:
            self._rows_t.append(float(t[k]))
            self._rows_v.append(v[k])
            self._rows_p.append(p[k])
        self._v, self._p, self._t = v[-1], p[-1], float(t[-1])

    def solve(self, form=None) -> CoarseResult:
        """C_b0^i and its covariance from everything added so far."""
        form = form or self.form
        t = np.asarray(self._rows_t)
        if len(t) < 10:
            raise ValueError("coarse alignment needs at least 10 decimated samples")
        v_ref, p_ref = reference_integrals(t, self.lat, self.lon, self.alt)
        if form == "velocity":
            ref, body, order = v_ref, np.asarray(self._rows_v), 0
        else:
            ref, body, order = p_ref, np.asarray(self._rows_p), 1
        # Smooth both sides alike (the rotation commutes with a linear filter); the cascade may
        # take at most a third of the span so the fit keeps its lever arm.
        width = min(self.smoothing_s, t[-1] / (3.0 * sum(self.SMOOTHING_RATIOS)))
        lengths = [int(width * r / self.decimation_s) for r in self.SMOOTHING_RATIOS]
        lengths = [m for m in lengths if m >= 2]
        if lengths:
            ref, body = smooth(ref, lengths), smooth(body, lengths)
            t = t[sum(m - 1 for m in lengths):]
        mat_b0i, cov_ref, rms = solve_wahba(t, ref, body, order)
        return CoarseResult(mat_ib0=mat_b0i.T, cov_i=cov_ref, residual_rms=rms, n_samples=len(t), form=form)


def bias_floor_cov_n(lat, gyro_bias_sigma, accel_bias_sigma, mat_nb=None):
    """Covariance floor (rad^2, diagonal in a local-level frame) set by sensor biases.

    Level: nabla/g; heading: eps/(w_ie cos L) + nabla tan L / g (alignment-math.md 6). The
    heading term is capped at pi (no information), since it is unbounded at the pole.
    """
    g = earth.gravity(lat)
    level = accel_bias_sigma / g
    cos_l = max(abs(np.cos(lat)), 1e-12)
    heading = gyro_bias_sigma / (earth.RATE * cos_l) + accel_bias_sigma * abs(np.sin(lat)) / (cos_l * g)
    heading = min(heading, np.pi)
    return np.diag([level**2, level**2, heading**2])


def rotation_error_cov(mat_ab, cov_b):
    """Covariance of a small-angle error expressed in frame b, re-expressed in frame a."""
    return mat_ab @ cov_b @ mat_ab.T


__all__ = ["CoarseAligner", "CoarseResult", "reference_integrals", "solve_wahba", "bias_floor_cov_n",
           "rotation_error_cov", "skew"]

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

The covariance comes from the sensor error model (``coarse_cov_n``): the bias-limited floors of
alignment-math.md 6 plus the white-noise terms, with the estimator's measured efficiency.

References: Qin Y. et al., "A clever way of SINS coarse alignment despite rocking ship",
J. NWPU 23(5), 2005; Silson, "Coarse alignment of a ship's strapdown inertial attitude reference
system using velocity loci", IEEE TIM 60(6), 2011; Markley, "Attitude determination using vector
observations and the singular value decomposition", J. Astronaut. Sci. 36(3), 1988; PSINS
aligni0.m, i0fvp.m.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import earth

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
    residual_rms: float        # of the fitted integral (m/s or m)
    span_s: float              # time span of the data
    n_samples: int
    form: str


def _project_out(t, vectors, order):
    """Residuals of a least-squares polynomial fit of degree `order` in t (order -1: none)."""
    if order < 0:
        return vectors
    tau = t / max(t[-1], 1e-9)
    if order <= 1:
        # the least-squares line (or constant) in closed form, about the means
        dv = vectors - vectors.mean(axis=0)
        if order == 0:
            return dv
        dtau = tau - tau.mean()
        slope = (dtau @ dv) / (dtau @ dtau)
        return dv - dtau[:, None] * slope
    basis = np.vander(tau, order + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(basis, vectors, rcond=None)
    return vectors - basis @ coef


@functools.lru_cache(maxsize=8)
def _inverse_periods(shortest_s, longest_s):
    out = 1.0 / np.linspace(shortest_s, longest_s, 161)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=4)
def _unit_levers(form):
    """max |residual| of the nuisance fit of the level and heading signal shapes (t^2, t^3 with
    a line removed, position form; t, t^2 with a constant removed, velocity form) over a unit
    span, 64 points."""
    tau = np.linspace(0.0, 1.0, 64)
    if form == "position":
        shapes, order = np.column_stack([tau**2, tau**3]), 1
    else:
        shapes, order = np.column_stack([tau, tau**2]), 0
    return tuple(float(x) for x in np.max(np.abs(_project_out(tau, shapes, order)), axis=0))


def smooth(vectors, lengths):
    """Cascade of moving averages (lengths in samples): a low-pass that maps polynomials to
    polynomials of the same degree, so the nuisance model still holds after it."""
    for m in lengths:
        c = np.cumsum(np.vstack([np.zeros((1, vectors.shape[1])), vectors]), axis=0)
        vectors = (c[m:] - c[:-m]) / m
    return vectors


def solve_wahba(t, ref, body, order):
    """Rotation C (body = C ref) over all samples with a nuisance polynomial removed.

    Returns (C, residual_rms).
    """
    r = _project_out(t, ref, order)
    b = _project_out(t, body, order)
    u, _, vt = np.linalg.svd(b.T @ r)              # sum b r^T
    d = np.sign(np.linalg.det(u @ vt))
    mat = u @ np.diag([1.0, 1.0, d]) @ vt          # C: ref -> body
    resid = b - r @ mat.T
    return mat, float(np.sqrt(np.mean(np.sum(resid * resid, axis=1))))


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
        # the decimated samples, a block per add()
        self._blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def _rows(self, i, width):
        if not self._blocks:
            return np.zeros((0,) + width)
        return np.concatenate([b[i] for b in self._blocks])

    @property
    def _rows_t(self):
        """Times of the decimated samples (n,)."""
        return self._rows(0, ())

    @property
    def _rows_v(self):
        """V_b0 at the decimated samples (n, 3)."""
        return self._rows(1, (3,))

    @property
    def _rows_p(self):
        """P_b0 at the decimated samples (n, 3)."""
        return self._rows(2, (3,))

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
        targets = []
        # Decimate at fixed times, with half a sample of slack, so that rounding in the running
        # time can never move a kept sample: the solution does not depend on the chunking.
        slack = 0.5 * float(dt.min())
        t_end = float(t[-1])
        while self._next_keep - slack <= t_end:
            targets.append(self._next_keep - slack)
            self._next_keep += self.decimation_s
        if targets:
            keep = np.searchsorted(t, targets)
            self._blocks.append((t[keep], v[keep], p[keep]))
        self._v, self._p, self._t = v[-1], p[-1], t_end

    def smoothing_lengths(self, span_s):
        """Moving-average lengths (decimated samples) used for a span: at most a third of it, so
        the fit keeps its lever arm."""
        width = min(self.smoothing_s, span_s / (3.0 * sum(self.SMOOTHING_RATIOS)))
        lengths = [int(width * r / self.decimation_s) for r in self.SMOOTHING_RATIOS]
        return [m for m in lengths if m >= 2]

    def sway_sigma(self, sway_amplitude_m, sway_speed_mps, periods_s=(4.0, 20.0)):
        """(level, heading) errors (rad) that a sway left after the smoothing can cause.

        The residual is the sway amplitude (position form) or speed (velocity form) times the
        worst gain of the moving-average cascade over the sea's periods, against the signal at
        the end of the span: gravity (g t^2/2, or g t) for level, the turn of the gravity cone
        (g cos L w t^3/6, or t^2/2) for heading. Both dominate early in the coarse phase, when
        the smoothing is short and the signals small.
        """
        t = max(self._t, 1e-3)
        lengths_s = np.array(self.smoothing_lengths(t), dtype=float) * self.decimation_s
        freq = _inverse_periods(*periods_s)
        gain = np.abs(np.sinc(np.multiply.outer(lengths_s, freq))).prod(axis=0)
        g = earth.gravity(self.lat, self.alt)
        g_h = g * abs(np.cos(self.lat)) * earth.RATE
        # What the nuisance fit leaves of each signal's shape over the span is its lever arm; the
        # shapes are powers of t, so it is t^k times that of the shape over a unit span.
        unit = _unit_levers(self.form)
        if self.form == "position":
            residual = sway_amplitude_m * gain.max()
            lever = (g * t**2 / 2.0 * unit[0], g_h * t**3 / 6.0 * unit[1])
        else:
            residual = sway_speed_mps * gain.max()
            lever = (g * t * unit[0], g_h * t**2 / 2.0 * unit[1])
        return float(min(residual / lever[0], np.pi)), float(min(residual / lever[1], np.pi))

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
        lengths = self.smoothing_lengths(t[-1])
        if lengths:
            ref, body = smooth(ref, lengths), smooth(body, lengths)
            t = t[sum(m - 1 for m in lengths):]
        mat_b0i, rms = solve_wahba(t, ref, body, order)
        return CoarseResult(mat_ib0=mat_b0i.T, residual_rms=rms, span_s=self._t, n_samples=len(t), form=form)


# Estimator efficiency against the white-noise bounds, measured on S85 (8 seeds, 120 s):
# ARW term 1.0x, VRW term 2.4x (the position form trades noise efficiency for sway immunity).
K_ARW, K_VRW = 1.0, 2.5


def coarse_cov_n(lat, span_s, gyro_bias, accel_bias, arw, vrw, alt=0.0):
    """Covariance (rad^2, diagonal in a local-level frame: level x, y; heading z) of the coarse
    attitude after span_s seconds, from the sensor error model (SI: rad/s, m/s^2, rad/sqrt(s),
    m/s/sqrt(s)).

    Level: nabla/g. Heading: the bias-limited eps/(w_ie cos L) + nabla tan L / g
    (alignment-math.md 6) and the white-noise terms ARW/(w_ie cos L sqrt(T)) and
    sqrt(12) VRW/(g w_ie cos L T^1.5) (the slope of the gravity cone measured against noise).
    A residual-based covariance was tried and dropped: the fit residuals are dominated by the
    accelerometer bias and the sway, not by the attitude error (it reported 35 deg at S85, 120 s).
    The heading sigma is capped at pi: it is unbounded at the pole.
    """
    g = earth.gravity(lat, alt)
    w_h = earth.RATE * max(abs(np.cos(lat)), 1e-12)
    t = max(span_s, 1.0)
    level = np.hypot(accel_bias / g, vrw / (g * np.sqrt(t)))
    heading = np.sqrt((gyro_bias / w_h) ** 2 + (accel_bias * abs(np.sin(lat)) * earth.RATE / (w_h * g)) ** 2
                      + (K_ARW * arw / (w_h * np.sqrt(t))) ** 2
                      + (K_VRW * np.sqrt(12.0) * vrw / (g * w_h * t**1.5)) ** 2)
    return np.diag([level**2, level**2, min(heading, np.pi) ** 2])


def heading_bound(lat, gyro_bias, accel_bias):
    """The bias-limited self-alignment heading bound eps/(w_ie cos L) + nabla tan L / g (rad)."""
    g = earth.gravity(lat)
    w_h = earth.RATE * max(abs(np.cos(lat)), 1e-12)
    return min(gyro_bias / w_h + accel_bias * abs(np.sin(lat)) * earth.RATE / (w_h * g), np.pi)

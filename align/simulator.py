"""Rocking-base simulator: truth attitude and motion of an anchored vehicle, IMU and OCTANS outputs.

The vehicle is anchored at a site (any latitude up to and including 90 deg). Its attitude in the
site's grid frame rocks sinusoidally about a mean heading; it heaves, sways and surges
sinusoidally. IMU increments are the exact integrals of the body rate and specific force
(Gauss-Legendre quadrature of the analytic motion), so noise-free data holds no model error
beyond strapdown algorithm error. Errors: constant bias, angle/velocity random walk, bias
instability (first-order Gauss-Markov), quantisation; OCTANS bias, white noise, latency, and its
own gyro drift. Everything is seeded: the same scenario and seed give the same bytes for any
chunking of the time span, because noise is drawn per one-second block from its own seed.

Units at the API: degrees, deg/h, micro-g, as named; SI internally.

References: PSINS imusway.m / test_align_sway.m (rocking-base demo parameters);
Titterton & Weston 2004, ch. 3 (specific force in a rotating frame); IEEE Std 952-1997 (gyro
noise terms).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import earth
from .rotations import cross, mat_from_euler, mat_from_euler_deg, euler_from_mat, quat_from_mat

DEG = np.pi / 180.0
DPH = DEG / 3600.0                    # deg/h -> rad/s
UG = 1e-6 * earth.G0                  # micro-g -> m/s^2
_GL_X, _GL_W = np.polynomial.legendre.leggauss(4)
_BLOCK_S = 1.0


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a simulated anchorage; the defaults are scenario S85."""

    lat_deg: float = 85.0
    lon_deg: float = 10.0
    alt_m: float = 0.0
    heading_deg: float | None = None       # mean true heading; None: drawn from the seed
    roll_amp_deg: float = 5.0
    roll_period_s: float = 15.0
    pitch_amp_deg: float = 3.0
    pitch_period_s: float = 12.0
    yaw_amp_deg: float = 2.0
    yaw_period_s: float = 30.0
    heave_amp_m: float = 0.3
    heave_period_s: float = 9.0
    sway_amp_m: float = 0.2
    sway_period_s: float = 7.0
    surge_amp_m: float = 0.0
    surge_period_s: float = 11.0
    random_phases: bool = True             # start mid-sway, phases drawn from the seed
    imu_rate_hz: float = 200.0
    gyro_bias_dph: float = 0.01            # per axis, sign drawn from the seed
    arw_dpsh: float = 0.001                # deg/sqrt(h)
    accel_bias_ug: float = 100.0           # per axis, sign drawn from the seed
    vrw_ug_rthz: float = 10.0              # micro-g/sqrt(Hz)
    gyro_bias_instability_dph: float = 0.0
    accel_bias_instability_ug: float = 0.0
    bias_correlation_s: float = 600.0
    dtheta_lsb_rad: float = 0.0            # quantisation step of the angle increments (0: none)
    dv_lsb_mps: float = 0.0
    ref_rate_hz: float = 10.0
    ref_heading_bias_deg: float = 0.02     # sign drawn from the seed
    ref_level_bias_deg: float = 0.005      # per axis, sign drawn from the seed
    ref_noise_deg: float = 0.01
    ref_latency_s: float = 0.010
    ref_drift_dph: float = 0.0             # the OCTANS's own heading drift
    ref_speed_noise_mps: float = 0.005
    imu_mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ref_mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def noise_free(self) -> "Scenario":
        """The same motion with perfect sensors."""
        return replace(self, gyro_bias_dph=0.0, arw_dpsh=0.0, accel_bias_ug=0.0, vrw_ug_rthz=0.0,
                       gyro_bias_instability_dph=0.0, accel_bias_instability_ug=0.0,
                       dtheta_lsb_rad=0.0, dv_lsb_mps=0.0, ref_heading_bias_deg=0.0,
                       ref_level_bias_deg=0.0, ref_noise_deg=0.0, ref_drift_dph=0.0,
                       ref_speed_noise_mps=0.0)


@dataclass
class ImuData:
    """IMU samples: increments over the interval ending at t (s since the start), sensor frame."""

    t: np.ndarray
    dtheta_s: np.ndarray
    dv_s: np.ndarray


@dataclass
class ReferenceData:
    """Attitude-reference samples in our conventions, valid at t_valid, available at t_arrival."""

    t_valid: np.ndarray
    t_arrival: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    heading_true_deg: np.ndarray
    surge_m: np.ndarray
    sway_m: np.ndarray                    # + port (iXblue vessel frame)
    heave_m: np.ndarray
    surge_speed_mps: np.ndarray
    sway_speed_mps: np.ndarray
    heave_speed_mps: np.ndarray


@dataclass
class _Errors:
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    ref_bias_rph: np.ndarray               # roll, pitch, heading bias, rad
    phases: np.ndarray                     # roll, pitch, yaw, heave, sway, surge
    heading0: float


class Simulator:
    """Deterministic rocking-base truth and sensor outputs for one scenario and seed."""

    def __init__(self, scenario: Scenario = Scenario(), seed: int = 0):
        self.sc = scenario
        self.seed = int(seed)
        sc = scenario
        self.lat, self.lon = sc.lat_deg * DEG, sc.lon_deg * DEG
        self.sigma = earth.grid_angle(self.lat, self.lon)
        self.mat_Ge = earth.mat_Ge(self.lat, self.lon)
        self.omega_ie_G = self.mat_Ge @ earth.OMEGA_IE_E
        self.g = earth.gravity(self.lat, sc.alt_m)
        self.dt = 1.0 / sc.imu_rate_hz
        self.mat_bs = mat_from_euler_deg(sc.imu_mounting_deg)        # C_s^b
        self.mat_b_ref = mat_from_euler_deg(sc.ref_mounting_deg)     # C_dev^b
        self.err = self._draw_errors()
        self._gm_cache: dict[str, np.ndarray] = {}

    # ----- truth -----------------------------------------------------------------------------
    def _draw_errors(self) -> _Errors:
        rng = np.random.default_rng([self.seed, 0])
        sc = self.sc
        signs = rng.choice([-1.0, 1.0], size=10)
        phases = rng.uniform(0, 2 * np.pi, 6) if sc.random_phases else np.zeros(6)
        heading0 = (rng.uniform(0, 360) if sc.heading_deg is None else sc.heading_deg) * DEG
        return _Errors(gyro_bias=signs[:3] * sc.gyro_bias_dph * DPH,
                       accel_bias=signs[3:6] * sc.accel_bias_ug * UG,
                       ref_bias_rph=np.array([signs[6] * sc.ref_level_bias_deg,
                                              signs[7] * sc.ref_level_bias_deg,
                                              signs[8] * sc.ref_heading_bias_deg]) * DEG,
                       phases=phases, heading0=heading0)

    def _sines(self, t, amp, period, phase):
        w = 2 * np.pi / period
        return amp * np.sin(w * t + phase), amp * w * np.cos(w * t + phase), -amp * w * w * np.sin(w * t + phase)

    def euler_grid(self, t):
        """Truth roll, pitch, grid heading (rad) and their rates at times t."""
        sc, ph = self.sc, self.err.phases
        r, rd, _ = self._sines(t, sc.roll_amp_deg * DEG, sc.roll_period_s, ph[0])
        p, pd, _ = self._sines(t, sc.pitch_amp_deg * DEG, sc.pitch_period_s, ph[1])
        y, yd, _ = self._sines(t, sc.yaw_amp_deg * DEG, sc.yaw_period_s, ph[2])
        return r, p, self.err.heading0 - self.sigma + y, rd, pd, yd

    def mat_Gb(self, t):
        """Truth C_b^G (site grid frame) at times t, shape (n, 3, 3)."""
        r, p, h, *_ = self.euler_grid(np.asarray(t, dtype=float))
        return mat_from_euler(r, p, h)

    def mat_eb(self, t):
        """Truth C_b^e at times t."""
        return self.mat_Ge.T @ self.mat_Gb(t)

    def q_b_to_e(self, t):
        return quat_from_mat(self.mat_eb(t))

    def displacement_G(self, t):
        """Position, velocity, acceleration of the IMU relative to the anchor, grid frame."""
        sc, ph = self.sc, self.err.phases
        h0 = self.err.heading0 - self.sigma
        fwd = np.array([np.sin(h0), np.cos(h0), 0.0])
        stbd = np.array([np.cos(h0), -np.sin(h0), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        out = [np.zeros(np.shape(t) + (3,)) for _ in range(3)]
        for amp, period, phase, axis in ((sc.heave_amp_m, sc.heave_period_s, ph[3], up),
                                         (sc.sway_amp_m, sc.sway_period_s, ph[4], stbd),
                                         (sc.surge_amp_m, sc.surge_period_s, ph[5], fwd)):
            if amp == 0.0:
                continue
            for k, x in enumerate(self._sines(t, amp, period, phase)):
                out[k] = out[k] + np.multiply.outer(x, axis)
        return out

    def _rates_and_force(self, t):
        """Body rate omega_ib^b and specific force f^b at times t (exact, analytic)."""
        r, p, h, rd, pd, hd = self.euler_grid(t)
        mat_Gb = mat_from_euler(r, p, h)
        # omega_Gb^b for C = Rz(-h) Rx(p) Ry(r): Ry^T Rx^T (-hdot z) + Ry^T (pdot x) + rdot y
        cr, sr = np.cos(r), np.sin(r)
        z_b = mat_Gb[..., 2, :]                  # G's z axis in body coordinates
        w_gb = np.stack([pd * cr, rd, pd * sr], axis=-1) - hd[..., None] * z_b
        w_ib = w_gb + np.einsum("...ji,j->...i", mat_Gb, self.omega_ie_G)
        _, vel, acc = self.displacement_G(t)
        f_G = acc + 2.0 * cross(self.omega_ie_G, vel) + np.array([0.0, 0.0, self.g])
        f_b = np.einsum("...ji,...j->...i", mat_Gb, f_G)
        return w_ib, f_b

    # ----- sensors ---------------------------------------------------------------------------
    def _sample_index(self, t0, t1, rate):
        k0 = int(np.floor(t0 * rate + 1e-9)) + 1
        k1 = int(np.floor(t1 * rate + 1e-9))
        return np.arange(k0, k1 + 1)

    def _block_noise(self, stream, k, per_block, width):
        """Standard normal noise for sample indices k, drawn per one-second block (chunk-proof)."""
        out = np.empty((len(k), width))
        blocks = (k - 1) // per_block
        for b in np.unique(blocks):
            rows = np.nonzero(blocks == b)[0]
            draw = np.random.default_rng([self.seed, stream, int(b)]).standard_normal((per_block, width))
            out[rows] = draw[(k[rows] - 1) % per_block]
        return out

    def _gauss_markov(self, name, stream, sigma, t):
        """A first-order Gauss-Markov process (3 axes) sampled at 1 Hz and interpolated."""
        if sigma == 0.0:
            return np.zeros((len(t), 3))
        n_need = int(np.ceil(np.max(t, initial=0.0))) + 2
        cache = self._gm_cache.get(name)
        if cache is None or len(cache) < n_need:
            n = max(n_need, 2 * (0 if cache is None else len(cache)), 64)
            tau = self.sc.bias_correlation_s
            a = np.exp(-1.0 / tau)
            w = np.random.default_rng([self.seed, stream]).standard_normal((n, 3))
            x = np.empty((n, 3))
            x[0] = sigma * w[0]
            for i in range(1, n):
                x[i] = a * x[i - 1] + sigma * np.sqrt(1 - a * a) * w[i]
            self._gm_cache[name] = cache = x
        grid = np.arange(len(cache), dtype=float)
        return np.stack([np.interp(t, grid, cache[:, j]) for j in range(3)], axis=-1)

    @staticmethod
    def _quantize(x, lsb, carry_from):
        if lsb == 0.0:
            return x
        total = np.cumsum(x, axis=0) + carry_from
        q = np.round(total / lsb)
        q_prev = np.vstack([np.round(carry_from / lsb)[None, :], q[:-1]])
        return (q - q_prev) * lsb

    def imu_ideal(self, t0, t1):
        """Error-free increments (body frame) of the samples ending in (t0, t1]."""
        k = self._sample_index(t0, t1, self.sc.imu_rate_hz)
        t = k * self.dt
        dth = np.zeros((len(k), 3))
        dv = np.zeros((len(k), 3))
        for x, w in zip(_GL_X, _GL_W):
            tj = t - self.dt * (1.0 - x) / 2.0
            w_ib, f_b = self._rates_and_force(tj)
            dth += w * w_ib
            dv += w * f_b
        return t, dth * self.dt / 2.0, dv * self.dt / 2.0

    def imu(self, t0: float, t1: float) -> ImuData:
        """IMU samples ending in (t0, t1], sensor frame, with the scenario's errors."""
        sc, dt = self.sc, self.dt
        t, dth, dv = self.imu_ideal(t0, t1)
        if len(t) == 0:
            return ImuData(t, dth, dv)
        k = np.rint(t / dt).astype(np.int64)
        per_block = int(round(sc.imu_rate_hz * _BLOCK_S))
        noise = self._block_noise(1, k, per_block, 6)
        bias_g = self.err.gyro_bias + self._gauss_markov("g", 2, sc.gyro_bias_instability_dph * DPH, t)
        bias_a = self.err.accel_bias + self._gauss_markov("a", 3, sc.accel_bias_instability_ug * UG, t)
        dth = dth + bias_g * dt + sc.arw_dpsh * DEG / 60.0 * np.sqrt(dt) * noise[:, :3]
        dv = dv + bias_a * dt + sc.vrw_ug_rthz * UG * np.sqrt(dt) * noise[:, 3:]
        dth_s = dth @ self.mat_bs            # rows: v_s = C_b^s v_b = (C_s^b)^T v_b
        dv_s = dv @ self.mat_bs
        if sc.dtheta_lsb_rad or sc.dv_lsb_mps:
            # Quantise from the start of time so that any chunking gives the same samples.
            _, dth_prev, dv_prev = self._error_free_prefix(t[0] - dt)
            dth_s = self._quantize(dth_s, sc.dtheta_lsb_rad, dth_prev)
            dv_s = self._quantize(dv_s, sc.dv_lsb_mps, dv_prev)
        return ImuData(t, dth_s, dv_s)

    def _error_free_prefix(self, t_end):
        """Cumulative sensor-frame increments up to t_end (for chunk-proof quantisation)."""
        if t_end <= 0:
            return t_end, np.zeros(3), np.zeros(3)
        sc = replace(self.sc, dtheta_lsb_rad=0.0, dv_lsb_mps=0.0)
        prefix = Simulator(sc, self.seed).imu(0.0, t_end)
        return t_end, prefix.dtheta_s.sum(axis=0), prefix.dv_s.sum(axis=0)

    def reference(self, t0: float, t1: float) -> ReferenceData:
        """Attitude-reference samples valid in (t0, t1], with the OCTANS error model."""
        sc = self.sc
        k = self._sample_index(t0, t1, sc.ref_rate_hz)
        t = k / sc.ref_rate_hz
        r, p, h, *_ = self.euler_grid(t)
        noise = self._block_noise(4, k, int(round(sc.ref_rate_hz * _BLOCK_S)), 6) if len(k) else np.zeros((0, 6))
        bias = self.err.ref_bias_rph
        drift = sc.ref_drift_dph * DPH * t
        # OCTANS errors act on its own Euler angles; then its mounting in the body.
        mat_Gb = mat_from_euler(r + bias[0] + sc.ref_noise_deg * DEG * noise[:, 0],
                                p + bias[1] + sc.ref_noise_deg * DEG * noise[:, 1],
                                h + bias[2] + drift + sc.ref_noise_deg * DEG * noise[:, 2])
        mat_g_dev = earth.mat_Gg(self.sigma).T @ mat_Gb @ self.mat_b_ref
        rr, pp, hh = euler_from_mat(mat_g_dev)
        pos, vel, _ = self.displacement_G(t)
        fwd = np.stack([np.sin(h), np.cos(h), np.zeros_like(h)], axis=-1)
        port = np.stack([-np.cos(h), np.sin(h), np.zeros_like(h)], axis=-1)
        vn = sc.ref_speed_noise_mps * noise[:, 3:6]
        return ReferenceData(
            t_valid=t, t_arrival=t + sc.ref_latency_s,
            roll_deg=np.degrees(rr), pitch_deg=np.degrees(pp), heading_true_deg=np.degrees(hh),
            surge_m=np.sum(pos * fwd, axis=-1), sway_m=np.sum(pos * port, axis=-1), heave_m=pos[:, 2],
            surge_speed_mps=np.sum(vel * fwd, axis=-1) + vn[:, 0],
            sway_speed_mps=np.sum(vel * port, axis=-1) + vn[:, 1],
            heave_speed_mps=vel[:, 2] + vn[:, 2])

    def truth(self, t):
        """Truth at times t: q_b_to_e, C_b^G (site grid), roll/pitch/grid and true heading (deg)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        r, p, h, *_ = self.euler_grid(t)
        mat_Gb = mat_from_euler(r, p, h)
        return {"t": t, "q_b_to_e": quat_from_mat(self.mat_Ge.T @ mat_Gb), "mat_Gb": mat_Gb,
                "roll_deg": np.degrees(r), "pitch_deg": np.degrees(p),
                "heading_grid_deg": np.degrees(np.mod(h, 2 * np.pi)),
                "heading_true_deg": np.degrees(np.mod(h + self.sigma, 2 * np.pi)),
                "gyro_bias_dph": self.err.gyro_bias / DPH, "accel_bias_ug": self.err.accel_bias / UG}

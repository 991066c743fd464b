"""Fine alignment: an error-state Kalman filter in a navigation frame, aided by the attitude reference.

One filter serves the three methods; the navigation frame (align.navframes) is the only difference:
grid for the polar method, geographic for the conventional one, transverse for the transversal one.

Error state (22), all in the navigation frame n unless noted:
  phi (3)     attitude error, C_b^n(computed) = (I - [phi x]) C_b^n(true)
  dv (3)      velocity error
  dp (3)      displacement error (relative to the anchor)
  eps (3)     gyro bias error, body frame
  nabla (3)   accelerometer bias error, body frame
  psi (3)     attitude-reference error, C_b^n(ref) = (I - [psi x]) C_b^n(true): its biases and mounting
  eps_r (3)   the reference's own gyro drift (d psi / dt)
  dtau (1)    residual reference latency, s
Dynamics (anchored, alignment-math.md 2.7): phi' = -w_in x phi + M dv - C eps;
dv' = f x phi - (2 w_ie + w_en) x dv + C nabla; dp' = dv; psi' = eps_r.

Measurements, once per filter step (the covariance runs at this coarse step, the strapdown at the
IMU rate):
- attitude: z = unskew(I - C_b^n(SINS) C_b^n(ref)^T) = phi - psi - dtau w_nb^n, formed from
  rotation matrices at the reference's validity time; each reference sample is chi-square gated,
  the accepted ones averaged;
- motion: the reference's surge/sway/heave speeds when it sends them (velocity), else the
  sway-aware zero-displacement model (an anchored vehicle stays within its sway amplitude of the
  anchor), or the paper's plain zero velocity (``motion="zero"``) for comparison.

Numerics: van Loan discretisation, Joseph update, symmetric P, full feedback and reset after each
update.

References: seed paper sec. 4 (Yan et al., Sensors 2017, 17(12), 2709); Titterton & Weston 2004,
ch. 12 (psi-angle error model); PSINS alignvn.m; Groves, "Principles of GNSS, Inertial, and
Multisensor Integrated Navigation Systems", 2nd ed., ch. 14 (error-state feedback).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import earth, kalman
from .navframes import NavFrame
from .rotations import cross, mat_from_quat, quat_from_rotvec, rot_z, skew, unskew
from .strapdown import Strapdown

N_STATES = 22
PHI, DV, DP, EPS, NAB, PSI, EPSR, TAU = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                                          slice(12, 15), slice(15, 18), slice(18, 21), slice(21, 22))
DEG = np.pi / 180.0
DPH = DEG / 3600.0
UG = 1e-6 * earth.G0
MOTIONS = ("auto", "reference", "sway", "zero")


@dataclass
class FineConfig:
    """Sensor error model and measurement settings of the fine filter (datasheet units)."""

    arw_dpsh: float = 0.001
    vrw_ug_rthz: float = 10.0
    gyro_bias_dph: float = 0.01            # 1-sigma prior (navigation grade)
    accel_bias_ug: float = 100.0           # 1-sigma prior
    gyro_bias_walk_dph_rth: float = 0.0005  # bias random walk, deg/h/sqrt(h)
    accel_bias_walk_ug_rth: float = 1.0
    ref_noise_deg: float = 0.01            # white noise on each reference angle
    ref_level_bias_deg: float = 0.008      # 1-sigma prior of the reference's roll/pitch bias
    ref_heading_bias_deg: float = 0.03     # 1-sigma prior of the reference's heading bias
    ref_drift_dph: float = 0.01            # 1-sigma prior of the reference's own drift
    ref_latency_sigma_s: float = 0.005     # 1-sigma prior of the residual latency
    ref_speed_noise_mps: float = 0.02
    motion: str = "auto"                   # auto | reference | sway | zero
    sway_amplitude_m: float = 0.5          # horizontal excursion bound for the sway model
    heave_amplitude_m: float = 0.5
    sway_speed_mps: float = 0.3            # prior on the initial velocity
    zero_velocity_sigma_mps: float = 0.01  # the paper's zero-velocity noise
    gate_probability: float = 0.9999


@dataclass
class RefSample:
    """An attitude-reference sample on the engine timeline (s), our signs, C_b^g at the site."""

    t: float
    mat_gb: np.ndarray
    has_heading: bool
    speed_vessel: np.ndarray | None     # surge, sway (+port), heave speeds, m/s


class FineAligner:
    """Error-state filter plus the strapdown it corrects; fed one filter step of IMU data at a time."""

    def __init__(self, frame: NavFrame, lat, lon, alt, strap: Strapdown, t_s: float,
                 cov_phi_n: np.ndarray, cfg: FineConfig):
        if cfg.motion not in MOTIONS:
            raise ValueError(f"motion: expected one of {MOTIONS}, got {cfg.motion!r}")
        self.frame, self.cfg, self.strap = frame, cfg, strap
        self.alt = alt
        self.mat_ge_site = earth.mat_ge(lat, lon)
        self.mat_ne = frame.mat_ne(lat, lon)
        self.g_n = np.array([0.0, 0.0, -earth.gravity(lat, alt)])
        self.t = t_s
        self.v_n = np.zeros(3)
        self.p_n = np.zeros(3)
        self.bias_gyro = np.zeros(3)
        self.bias_accel = np.zeros(3)
        self.psi = np.zeros(3)
        self.eps_r = np.zeros(3)
        self.tau = 0.0
        self.p = self._initial_cov(cov_phi_n)
        self.q_cont = self._process_noise()
        self.counters = {"ref_used": 0, "ref_gated": 0, "motion_gated": 0, "updates": 0}
        self.last_nis = None
        self.failed_reason = None
        self.motion_used = None
        self.x = np.zeros(N_STATES)
        self.mat_nb = self.mat_in(t_s) @ mat_from_quat(strap.q)

    # ----- set-up ----------------------------------------------------------------------------
    def _initial_cov(self, cov_phi_n):
        c = self.cfg
        p = np.zeros((N_STATES, N_STATES))
        p[PHI, PHI] = cov_phi_n
        p[DV, DV] = np.eye(3) * c.sway_speed_mps**2
        p[DP, DP] = np.diag([c.sway_amplitude_m**2, c.sway_amplitude_m**2, c.heave_amplitude_m**2])
        p[EPS, EPS] = np.eye(3) * (c.gyro_bias_dph * DPH) ** 2
        p[NAB, NAB] = np.eye(3) * (c.accel_bias_ug * UG) ** 2
        p[PSI, PSI] = np.diag([c.ref_level_bias_deg, c.ref_level_bias_deg, c.ref_heading_bias_deg]) ** 2 * DEG**2
        p[EPSR, EPSR] = np.eye(3) * (c.ref_drift_dph * DPH) ** 2
        p[TAU, TAU] = c.ref_latency_sigma_s**2
        return p

    def _process_noise(self):
        c = self.cfg
        q = np.zeros((N_STATES, N_STATES))
        q[PHI, PHI] = np.eye(3) * (c.arw_dpsh * DEG / 60.0) ** 2
        q[DV, DV] = np.eye(3) * (c.vrw_ug_rthz * UG) ** 2
        q[EPS, EPS] = np.eye(3) * (c.gyro_bias_walk_dph_rth * DPH / 60.0) ** 2
        q[NAB, NAB] = np.eye(3) * (c.accel_bias_walk_ug_rth * UG / 60.0) ** 2
        return q

    # ----- frames ----------------------------------------------------------------------------
    def mat_in(self, t):
        """C_i^n at times t: C_e^n C_i^e(t), the earth having turned by w_ie t since t = 0."""
        return self.mat_ne @ rot_z(-earth.RATE * np.asarray(t, dtype=float))

    def omega_ie_n(self):
        return self.mat_ne @ earth.OMEGA_IE_E

    # ----- one filter step -------------------------------------------------------------------
    def step(self, t, dt, dtheta_b, dv_b, refs: list[RefSample]):
        """Propagate over the IMU samples (ending at times t, intervals dt), then update."""
        if self.failed_reason:
            return
        transport = self.frame.transport_matrix(self.mat_ne, self.alt)
        if not np.all(np.isfinite(transport)) or np.max(np.abs(transport)) > 1.0:
            # 1 rad/s of frame rate per m/s of velocity: only a tan L at the pole gets here.
            self.failed_reason = f"{self.frame.name} transport rate overflowed (tan L at latitude)"
            return
        traj = self._mechanise(t, dt, dtheta_b, dv_b)
        if not all(np.all(np.isfinite(x)) for x in (traj["mat_nb"], traj["v"], self.mat_ne)):
            self.failed_reason = f"{self.frame.name} mechanisation overflowed (non-finite attitude)"
            return
        self._predict(traj)
        self._update_attitude(traj, refs)
        self._update_motion(traj, refs)
        self._feedback()
        self.mat_nb = self.mat_in(self.t) @ mat_from_quat(self.strap.q)

    def _mechanise(self, t, dt, dtheta_b, dv_b):
        """Strapdown over one step: attitude, velocity, displacement at every sample."""
        dtheta = dtheta_b - self.bias_gyro * dt[:, None]
        dv = dv_b - self.bias_accel * dt[:, None]
        q_end, dv_i = self.strap.process(dtheta, dv)
        mat_in_mid = self.mat_in(t - 0.5 * dt)
        dv_n = np.einsum("nij,nj->ni", mat_in_mid, dv_i)
        w_en = self.frame.transport_matrix(self.mat_ne, self.alt) @ self.v_n
        w_cor = 2.0 * self.omega_ie_n() + w_en
        v_nc = self.v_n + np.cumsum(dv_n + self.g_n * dt[:, None], axis=0)
        v_prev = np.vstack([self.v_n[None, :], v_nc[:-1]])
        v = v_nc - np.cumsum(cross(w_cor, v_prev) * dt[:, None], axis=0)
        v_prev = np.vstack([self.v_n[None, :], v[:-1]])
        p = self.p_n + np.cumsum(0.5 * (v + v_prev) * dt[:, None], axis=0)
        mat_nb = np.einsum("nij,njk->nik", self.mat_in(t), mat_from_quat(q_end))
        span = float(np.sum(dt))
        self.t = float(t[-1])
        self.v_n, self.p_n = v[-1].copy(), p[-1].copy()
        # The navigation frame turns with the transport rate (tan L lives here for 'conventional').
        self.mat_ne = mat_from_quat(quat_from_rotvec(-w_en * span)) @ self.mat_ne
        w_ib_n = np.einsum("nij,nj->ni", mat_nb, dtheta / dt[:, None])
        w_nb_n = w_ib_n - (self.omega_ie_n() + w_en)
        return {"t": t, "dt": dt, "mat_nb": mat_nb, "v": v, "p": p, "w_nb_n": w_nb_n,
                "f_n": np.sum(dv_n, axis=0) / span, "mat_nb_mean": np.mean(mat_nb, axis=0),
                "w_en": w_en, "span": span}

    def _predict(self, traj):
        f = np.zeros((N_STATES, N_STATES))
        w_ie = self.omega_ie_n()
        w_in = w_ie + traj["w_en"]
        c_nb = traj["mat_nb_mean"]
        f[PHI, PHI] = -skew(w_in)
        f[PHI, DV] = self.frame.transport_matrix(self.mat_ne, self.alt)
        f[PHI, EPS] = -c_nb
        f[DV, PHI] = skew(traj["f_n"])
        f[DV, DV] = -skew(2.0 * w_ie + traj["w_en"])
        f[DV, NAB] = c_nb
        f[DP, DV] = np.eye(3)
        f[PSI, EPSR] = np.eye(3)
        phi, qd = kalman.discretize(f, self.q_cont, traj["span"])
        self.p = kalman.predict(self.p, phi, qd)
        self.psi = self.psi + self.eps_r * traj["span"]
        self.x = np.zeros(N_STATES)

    def _interp(self, traj, key, t):
        """Linear interpolation of a per-sample quantity at times t (clamped to the step)."""
        ts, val = traj["t"], traj[key]
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if len(ts) == 1:
            return np.repeat(val[:1], len(t), axis=0)
        k = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
        a = np.clip((t - ts[k - 1]) / (ts[k] - ts[k - 1]), 0.0, 1.0)
        a = a.reshape((-1,) + (1,) * (val.ndim - 1))
        return (1 - a) * val[k - 1] + a * val[k]

    def _ref_mats_nb(self, refs, mats_nb_sins):
        """The references' attitudes in n; where heading is missing, the SINS heading fills in."""
        mat_ng = self.mat_ne @ self.mat_ge_site.T
        mats = np.einsum("ij,njk->nik", mat_ng, np.array([r.mat_gb for r in refs]))
        for i, r in enumerate(refs):
            if not r.has_heading:
                # Keep the reference's level; turn about n-up so the forward axes agree.
                fwd_r, fwd_s = mats[i][:, 1], mats_nb_sins[i][:, 1]
                ang = np.arctan2(fwd_r[0], fwd_r[1]) - np.arctan2(fwd_s[0], fwd_s[1])
                mats[i] = rot_z(ang) @ mats[i]
        return mats

    def _ref_mat_nb(self, ref: RefSample, mat_nb_sins):
        return self._ref_mats_nb([ref], mat_nb_sins[None])[0]

    def _attitude_measurements(self, traj, refs):
        """Innovations (n, 3) and Jacobians (n, 3, N) of the attitude measurements."""
        t = np.array([r.t for r in refs])
        mat_s = self._interp(traj, "mat_nb", t)
        mat_r = self._ref_mats_nb(refs, mat_s)
        w = self._interp(traj, "w_nb_n", t)
        z = unskew(np.eye(3) - np.einsum("nij,nkj->nik", mat_s, mat_r))
        h = np.zeros((len(refs), 3, N_STATES))
        h[:, :, PHI] = np.eye(3)
        h[:, :, PSI] = -np.eye(3)
        h[:, :, TAU] = -w[:, :, None]
        e = z + self.psi + self.tau * w
        return e, h

    def _update_attitude(self, traj, refs):
        """Gate every reference sample, then one update with the mean of the accepted ones."""
        c = self.cfg
        for rows, group in ((slice(0, 3), [r for r in refs if r.has_heading]),
                            (slice(0, 2), [r for r in refs if not r.has_heading])):
            if not group:
                continue
            e, h = self._attitude_measurements(traj, group)
            e, h = e[:, rows], h[:, rows]
            r_one = np.eye(e.shape[1]) * (c.ref_noise_deg * DEG) ** 2
            s = np.einsum("nij,jk,nlk->nil", h, self.p, h) + r_one
            nis = np.einsum("ni,ni->n", e, np.linalg.solve(s, e[:, :, None])[:, :, 0])
            ok = nis <= kalman.chi2_quantile(c.gate_probability, e.shape[1])
            self.counters["ref_gated"] += int(np.sum(~ok))
            n = int(np.sum(ok))
            if n == 0:
                continue
            h_mean = h[ok].mean(axis=0)
            self.x, self.p = kalman.update(self.x, self.p, e[ok].mean(axis=0) - h_mean @ self.x, h_mean, r_one / n)
            self.counters["ref_used"] += n
            self.counters["updates"] += 1

    def _motion_mode(self, refs):
        mode = self.cfg.motion
        has_speed = any(r.speed_vessel is not None for r in refs)
        if mode == "auto":
            return "reference" if has_speed else "sway"
        if mode == "reference" and not has_speed:
            return "sway"
        return mode

    def _update_motion(self, traj, refs):
        c = self.cfg
        mode = self._motion_mode(refs)
        self.motion_used = mode
        h = np.zeros((3, N_STATES))
        if mode == "reference":
            zs = []
            for ref in refs:
                if ref.speed_vessel is None:
                    continue
                mat_nb = self._interp(traj, "mat_nb", ref.t)[0]
                fwd = mat_nb[:, 1].copy()
                fwd[2] = 0.0
                fwd /= np.linalg.norm(fwd)
                port = np.array([-fwd[1], fwd[0], 0.0])
                surge, sway, heave = ref.speed_vessel
                v_ref = surge * fwd + sway * port + np.array([0.0, 0.0, heave])
                zs.append(self._interp(traj, "v", ref.t)[0] - v_ref)
            z = np.mean(zs, axis=0)
            h[:, DV] = np.eye(3)
            r = np.eye(3) * c.ref_speed_noise_mps**2 / len(zs)
        elif mode == "sway":
            z = self.p_n
            h[:, DP] = np.eye(3)
            r = np.diag([c.sway_amplitude_m, c.sway_amplitude_m, c.heave_amplitude_m]) ** 2
        else:
            z = self.v_n
            h[:, DV] = np.eye(3)
            r = np.eye(3) * c.zero_velocity_sigma_mps**2
        e = z - h @ self.x
        s = kalman.innovation_cov(self.p, h, r)
        self.last_nis = kalman.nis(e, s)
        if self.last_nis > kalman.chi2_quantile(c.gate_probability, 3):
            self.counters["motion_gated"] += 1
            return
        self.x, self.p = kalman.update(self.x, self.p, e, h, r)

    def _feedback(self):
        """Apply the estimated errors to the nominal state and reset the error state."""
        x = self.x
        mat_ni = self.mat_in(self.t).T
        self.strap.correct(mat_ni @ x[PHI])
        self.v_n = self.v_n - x[DV]
        self.p_n = self.p_n - x[DP]
        self.bias_gyro = self.bias_gyro + x[EPS]
        self.bias_accel = self.bias_accel + x[NAB]
        self.psi = self.psi + x[PSI]
        self.eps_r = self.eps_r + x[EPSR]
        self.tau = self.tau + float(x[TAU][0])
        self.x = np.zeros(N_STATES)

    # ----- read-out --------------------------------------------------------------------------
    def attitude_cov_n(self):
        return self.p[PHI, PHI].copy()

    def mat_eb(self, mat_nb=None):
        """C_b^e of the current (or a given) C_b^n."""
        return self.mat_ne.T @ (self.mat_nb if mat_nb is None else mat_nb)

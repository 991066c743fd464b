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

import math
from dataclasses import dataclass

import numpy as np

from . import earth, kalman
from .navframes import NavFrame
from .rotations import mat_from_quat, rot_z
from .strapdown import _CROSS, Strapdown, _quat_from_rotvec_scalar

N_STATES = 22
PHI, DV, DP, EPS, NAB, PSI, EPSR, TAU = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                                          slice(12, 15), slice(15, 18), slice(18, 21), slice(21, 22))
DEG = np.pi / 180.0
DPH = DEG / 3600.0
UG = 1e-6 * earth.G0
MOTIONS = ("auto", "reference", "sway", "zero")
# rot_z(-a) = cos(a) diag(1, 1, 0) + sin(a) [[0, 1, 0], [-1, 0, 0], [0, 0, 0]] + diag(0, 0, 1), side by side
_SPLIT_BASIS = np.array([[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
                         [0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
# (row, col) of the skew entries written by FineAligner._predict, in its value order:
# -skew(w_in) at (PHI, PHI), skew(f_n) at (DV, PHI), -skew(2 w_ie + w_en) at (DV, DV).
_SKEW_ENTRIES = [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1),
                 (3, 1), (3, 2), (4, 0), (4, 2), (5, 0), (5, 1),
                 (3, 4), (3, 5), (4, 3), (4, 5), (5, 3), (5, 4)]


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
    """An attitude-reference sample on the engine timeline (s), our signs, C_b^g at the site
    ((3, 3), or its 9 entries row-major: the filter stacks a step's samples with np.array)."""

    t: float
    mat_gb: np.ndarray | tuple
    has_heading: bool
    speed_vessel: np.ndarray | tuple | None     # surge, sway (+port), heave speeds, m/s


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
        self._q_dyn = self.q_cont[:15, :15].copy()       # the states with dynamics (see _predict)
        self._r_one = np.eye(3) * (cfg.ref_noise_deg * DEG) ** 2
        self._eye3 = np.eye(3)
        self._h_att = np.zeros((3, N_STATES))              # H of the attitude measurement, w = 0
        self._h_att[:, PHI] = np.eye(3)
        self._h_att[:, PSI] = -np.eye(3)
        self._y_sel = np.zeros((4, N_STATES))              # (phi - psi, tau) of the state
        self._y_sel[:3, PHI] = np.eye(3)
        self._y_sel[:3, PSI] = -np.eye(3)
        self._y_sel[3, 21] = 1.0
        self._half_cross = 0.5 * _CROSS
        self._f_template = np.zeros((15, 15))
        self._f_template[DP, DV] = np.eye(3)
        self._skew_flat = np.array([r * 15 + c for r, c in _SKEW_ENTRIES])
        self._phi_template = np.eye(N_STATES)
        self._transport_key = None
        self._transport_value = None
        self._transport_ok = False
        self._r_motion = {"sway": np.diag([cfg.sway_amplitude_m, cfg.sway_amplitude_m, cfg.heave_amplitude_m]) ** 2,
                          "zero": np.eye(3) * cfg.zero_velocity_sigma_mps**2,
                          "reference": np.eye(3) * cfg.ref_speed_noise_mps**2}     # per sample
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
        if np.ndim(t) == 0:
            c, s = math.cos(earth.RATE * float(t)), math.sin(earth.RATE * float(t))
            return self.mat_ne @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return self.mat_ne @ rot_z(-earth.RATE * np.asarray(t, dtype=float))

    def omega_ie_n(self):
        return self.mat_ne @ earth.OMEGA_IE_E

    def _transport(self):
        """frame.transport_matrix at the current C_e^n. The next step starts from the C_e^n that
        the covariance propagation of this one used, so the last one is kept (keyed by value)."""
        key = self.mat_ne.tobytes()
        if self._transport_key != key:
            self._transport_key = key
            self._transport_value = value = self.frame.transport_matrix(self.mat_ne, self.alt)
            # finite and at most 1 rad/s per m/s (what step checks; kept with the value)
            self._transport_ok = bool(np.isfinite(value).all() and abs(value).max() <= 1.0)
        return self._transport_value

    def _mat_in_split(self):
        """C_i^n(t) = cos(w t) A + sin(w t) B + D (rot_z(-w t) split): returns the stacks
        [A; B; D] (9, 3) and [A | B | D] (3, 9)."""
        split_h = self.mat_ne @ _SPLIT_BASIS              # entries are +-C_e^n entries or 0
        return split_h.reshape(3, 3, 3).transpose(1, 0, 2).reshape(9, 3), split_h

    # ----- one filter step -------------------------------------------------------------------
    def step(self, t, dt, dtheta_b, dv_b, refs: list[RefSample]):
        """Propagate over the IMU samples (ending at times t, intervals dt), then update."""
        if self.failed_reason:
            return
        transport = self._transport()
        if not self._transport_ok:
            # 1 rad/s of frame rate per m/s of velocity: only a tan L at the pole gets here.
            self.failed_reason = f"{self.frame.name} transport rate overflowed (tan L at latitude)"
            return
        traj = self._mechanise(t, dt, dtheta_b, dv_b, transport, np.array([r.t for r in refs]))
        if not traj["finite"]:
            self.failed_reason = f"{self.frame.name} mechanisation overflowed (non-finite attitude)"
            return
        self._predict(traj)
        self._update_attitude(traj, refs)
        self._update_motion(traj, refs)
        self._feedback()
        self.mat_nb = self.mat_in(self.t) @ _mat_from_quat_scalar(self.strap.q)

    def _mechanise(self, t, dt, dtheta_b, dv_b, transport, t_query):
        """Strapdown over one step: attitude and velocity at every sample, displacement at the end.

        Works on component-major stacks (see align.strapdown). What the updates need of the
        per-sample attitude (C_b^n, w_nb^n and v^n linearly interpolated at the times t_query,
        and the mean C_b^n over the step) is formed from the bracketing samples and weighted sums,
        without C_b^n at every sample: traj["at_query"] (15, m) holds C_b^n row-major (rows 0-8),
        w_nb^n (9-11) and v^n (12-14).
        """
        n = len(t)
        th = dtheta_b.T - np.multiply.outer(self.bias_gyro, dt)
        dv = dv_b.T - np.multiply.outer(self.bias_accel, dt)
        _, mats, dv_i = self.strap.process_cols(th, dv)
        # C_i^n(t) = cos(w t) A + sin(w t) B + D: weights (cos, sin, 1) at the sample mid-times
        # (velocity) and ends (attitude)
        split, split_h = self._mat_in_split()
        ang = np.empty((2, n))
        np.multiply(earth.RATE, t - 0.5 * dt, out=ang[0])
        np.multiply(earth.RATE, t, out=ang[1])
        wts = np.empty((2, 3, n))
        np.cos(ang, out=wts[:, 0])
        np.sin(ang, out=wts[:, 1])
        wts[:, 2] = 1.0
        dv_n = split_h @ (wts[0][:, None, :] * dv_i[None, :, :]).reshape(9, n)
        w_en = transport @ self.v_n
        w_cor = 2.0 * self.omega_ie_n() + w_en
        v_buf = np.empty((3, n + 1))
        v_buf[:, 0] = self.v_n
        v_nc = v_buf[:, 1:]
        np.cumsum(dv_n + np.multiply.outer(self.g_n, dt), axis=1, out=v_nc)
        v_nc += self.v_n[:, None]
        v = v_nc - np.cumsum((_skew_scalar(w_cor) @ v_buf[:, :-1]) * dt, axis=1)
        v_buf[:, 1:] = v
        span = float(dt.sum())
        self.t = float(t[-1])
        self.v_n = v[:, -1].copy()
        self.p_n = self.p_n + (0.5 * (v_buf[:, 1:] + v_buf[:, :-1])) @ dt
        # C_b^n at the sample ends is C_i^n(t_k) C_b^i(k); its mean over the step from the sums
        # sum_k (cos, sin, 1)(w t_k) C_b^i(k).
        sums = (mats[:, 1:] @ wts[1].T).T.reshape(9, 3)
        mat_nb_mean = (split_h @ sums) / n
        # bracketing samples of the query times, and the weights of the later one
        if n == 1:
            k = np.zeros(len(t_query), dtype=np.intp)      # one sample: no interpolation
            a = np.zeros(len(t_query))
            idx = np.concatenate([k, k])
        else:
            k = np.minimum(np.maximum(np.searchsorted(t, t_query), 1), n - 1)
            a = np.minimum(np.maximum((t_query - t[k - 1]) / (t[k] - t[k - 1]), 0.0), 1.0)
            idx = np.concatenate([k - 1, k])              # sample indices (0 .. n-1)
        m2 = len(idx)
        y = (split @ mats[:, idx + 1].reshape(3, 3 * m2)).reshape(3, 9, m2)
        at = np.empty((15, m2))
        mat_q = at[:9]
        wq = wts[1][:, idx]
        np.add(wq[0] * y[0] + wq[1] * y[1], y[2], out=mat_q)
        # The navigation frame turns with the transport rate (tan L lives here for 'conventional').
        self.mat_ne = _mat_from_quat_scalar(_quat_from_rotvec_scalar(*(-w_en * span).tolist())) @ self.mat_ne
        # one sum per stack: a NaN or inf anywhere makes it non-finite (rotations and speeds:
        # nothing near overflow unless the mechanisation has failed anyway)
        finite = math.isfinite(mats.sum() + v.sum() + self.mat_ne.sum())
        w_ie = self.omega_ie_n()                          # at the new C_e^n (_predict's too)
        w_ib_n = (mat_q.reshape(3, 3, m2) * (th[:, idx] / dt[idx])[None, :, :]).sum(axis=1)
        np.subtract(w_ib_n, (w_ie + w_en)[:, None], out=at[9:12])
        at[12:15] = v[:, idx]
        m = len(t_query)
        at_query = (1 - a) * at[:, :m] + a * at[:, m:]
        return {"finite": finite, "at_query": at_query, "f_n": dv_n.sum(axis=1) / span,
                "mat_nb_mean": mat_nb_mean, "w_en": w_en, "w_ie": w_ie, "span": span}

    def _predict(self, traj):
        """Covariance over the step. Only the first 15 states (phi, dv, dp, eps, nabla) carry
        dynamics with noise; psi, eps_r, tau propagate exactly (psi' = eps_r, no noise), so the van
        Loan exponential runs on the 15-state block alone (30 x 30 instead of 44 x 44)."""
        span = traj["span"]
        w_ie = traj["w_ie"]
        w_en = traj["w_en"]
        c_nb = traj["mat_nb_mean"]
        f = self._f_template.copy()                        # holds f[DP, DV] = I
        # -skew(w_in) at (PHI, PHI), skew(f_n) at (DV, PHI), -skew(2 w_ie + w_en) at (DV, DV)
        wx, wy, wz = (w_ie + w_en).tolist()
        fx, fy, fz = traj["f_n"].tolist()
        cx, cy, cz = (2.0 * w_ie + w_en).tolist()
        f.flat[self._skew_flat] = [wz, -wy, -wz, wx, wy, -wx, -fz, fy, fz, -fx, -fy, fx,
                                   cz, -cy, -cz, cx, cy, -cx]
        f[PHI, DV] = self._transport()
        f[PHI, EPS] = -c_nb
        f[DV, NAB] = c_nb
        phi_dyn, qd_dyn = kalman.discretize(f, self._q_dyn, span)
        phi = self._phi_template.copy()
        phi[:15, :15] = phi_dyn
        phi[PSI, EPSR] = self._eye3 * span
        # kalman.predict with Qd zero outside the 15-state block
        p = phi @ self.p @ phi.T
        p[:15, :15] += qd_dyn
        self.p = 0.5 * (p + p.T)
        self.psi = self.psi + self.eps_r * span
        self.x = np.zeros(N_STATES)

    def _ref_mats_cols(self, mat_gb, has_heading, mat_s):
        """The references' attitudes in n as (3, 3, m), from C_b^g (m, 3, 3); where heading is
        missing (has_heading False), the SINS heading (mat_s, (3, 3, m)) fills in."""
        mat_ng = self.mat_ne @ self.mat_ge_site.T
        mats = np.matmul(mat_ng, mat_gb).transpose(1, 2, 0)
        if not all(has_heading):
            # Keep the reference's level; turn about n-up so the forward axes agree.
            ang = np.arctan2(mats[0, 1], mats[1, 1]) - np.arctan2(mat_s[0, 1], mat_s[1, 1])
            c, s = np.cos(ang), np.sin(ang)
            row0 = np.where(has_heading, mats[0], c * mats[0] - s * mats[1])
            row1 = np.where(has_heading, mats[1], s * mats[0] + c * mats[1])
            mats = np.stack([row0, row1, mats[2]])
        return mats

    def _ref_mats_nb(self, refs, mats_nb_sins):
        """The references' attitudes in n; where heading is missing, the SINS heading fills in."""
        mat_gb = _stack_mat_gb(refs)
        has_heading = np.array([r.has_heading for r in refs])
        mat_s = np.asarray(mats_nb_sins, dtype=float).transpose(1, 2, 0)
        return self._ref_mats_cols(mat_gb, has_heading, mat_s).transpose(2, 0, 1)

    def _ref_mat_nb(self, ref: RefSample, mat_nb_sins):
        return self._ref_mats_nb([ref], np.asarray(mat_nb_sins)[None])[0]

    def _update_attitude(self, traj, refs):
        """Gate every reference sample, then one update with the mean of the accepted ones.

        Measurement: z = unskew(I - C_b^n(SINS) C_b^n(ref)^T) = phi - psi - dtau w_nb^n at the
        reference's time, innovation e = z + psi + tau w. The Jacobian of one sample is
        H = [I, -I, -w] on (phi, psi, tau): with y = (phi - psi, tau) of covariance
        [[S0, u], [u^T, P_tt]], its innovation covariance is S0 - u w^T - w u^T + P_tt w w^T + R,
        formed per sample without the 22-state products."""
        if not refs:
            return
        c = self.cfg
        has_heading = [r.has_heading for r in refs]
        at = traj["at_query"]
        mat_s = at[:9].reshape(3, 3, -1)
        mat_r = self._ref_mats_cols(_stack_mat_gb(refs), has_heading, mat_s)
        # unskew of -C(SINS) C(ref)^T: the cross products of matching columns, summed
        prod = np.einsum("ikm,jkm->ijm", mat_s, mat_r).reshape(9, -1)
        w_all = at[9:12]
        e_all = (self._half_cross @ prod + self.psi[:, None] + self.tau * w_all).T
        w_all = w_all.T
        groups = [(3, None)] if all(has_heading) else [(3, np.array(has_heading)), (2, ~np.array(has_heading))]
        for nrows, sel in groups:
            if sel is None:
                e, w = e_all, w_all
            else:
                if not np.any(sel):
                    continue
                e, w = e_all[sel, :nrows], w_all[sel]
            y_cov = self._y_sel @ self.p @ self._y_sel.T          # cov of (phi - psi, tau)
            wr = w[:, :nrows]
            uw = y_cov[3, :nrows][None, :, None] * wr[:, None, :]
            s = (y_cov[:nrows, :nrows] + self._r_one[:nrows, :nrows]) - uw - uw.transpose(0, 2, 1) \
                + y_cov[3, 3] * (wr[:, :, None] * wr[:, None, :])
            nis = np.einsum("ni,ni->n", e, np.linalg.solve(s, e[:, :, None])[:, :, 0])
            ok = nis <= kalman.chi2_quantile(c.gate_probability, nrows)
            n = int(np.count_nonzero(ok))
            self.counters["ref_gated"] += len(ok) - n
            if n == 0:
                continue
            if n < len(ok):
                e, w = e[ok], w[ok]
            h_mean = self._h_att[:nrows].copy()
            h_mean[:, 21] = -(w[:, :nrows].sum(axis=0) / n)
            self.x, self.p = kalman.update(self.x, self.p, e.sum(axis=0) / n - h_mean @ self.x, h_mean,
                                           self._r_one[:nrows, :nrows] / n)
            self.counters["ref_used"] += n
            self.counters["updates"] += 1

    def _motion_mode(self, refs):
        mode = self.cfg.motion
        has_speed = False
        for r in refs:
            if r.speed_vessel is not None:
                has_speed = True
                break
        if mode == "auto":
            return "reference" if has_speed else "sway"
        if mode == "reference" and not has_speed:
            return "sway"
        return mode

    def _update_motion(self, traj, refs):
        c = self.cfg
        mode = self._motion_mode(refs)
        self.motion_used = mode
        if mode == "reference":
            with_speed = [r for r in refs if r.speed_vessel is not None]
            at = traj["at_query"]
            if len(with_speed) < len(refs):                     # (usually every sample has them)
                at = at[:, [i for i, r in enumerate(refs) if r.speed_vessel is not None]]
            surge, sway, heave = np.array([r.speed_vessel for r in with_speed]).T
            f0, f1 = at[1], at[4]                                  # forward axis, levelled
            norm = np.sqrt(f0 * f0 + f1 * f1)
            f0, f1 = f0 / norm, f1 / norm
            # z = mean of v^n - v_ref^n over the samples, v_ref^n = (surge f - sway f_perp, heave)
            dv_ref = at[12:15].copy()
            dv_ref[0] -= surge * f0 - sway * f1
            dv_ref[1] -= surge * f1 + sway * f0
            dv_ref[2] -= heave
            z = dv_ref.sum(axis=1) / len(with_speed)
            rows = DV
            r = self._r_motion["reference"] / len(with_speed)
        elif mode == "sway":
            z = self.p_n
            rows = DP
            r = self._r_motion["sway"]
        else:
            z = self.v_n
            rows = DV
            r = self._r_motion["zero"]
        # H selects three states (rows): H x and H P H^T are those entries
        e = z - self.x[rows]
        s = self.p[rows, rows] + r
        self.last_nis = kalman.nis(e, s)
        if self.last_nis > kalman.chi2_quantile(c.gate_probability, 3):
            self.counters["motion_gated"] += 1
            return
        self.x, self.p = kalman.update_selected(self.x, self.p, e, rows, r)

    def _feedback(self):
        """Apply the estimated errors to the nominal state and reset the error state."""
        x = self.x
        # C_n^i phi = rot_z(-w t)^T C_e^n^T phi
        v0, v1, v2 = (x[PHI] @ self.mat_ne).tolist()
        c, s = math.cos(earth.RATE * self.t), math.sin(earth.RATE * self.t)
        self.strap.correct([c * v0 - s * v1, s * v0 + c * v1, v2])
        self.v_n = self.v_n - x[DV]
        self.p_n = self.p_n - x[DP]
        self.bias_gyro = self.bias_gyro + x[EPS]
        self.bias_accel = self.bias_accel + x[NAB]
        self.psi = self.psi + x[PSI]
        self.eps_r = self.eps_r + x[EPSR]
        self.tau = self.tau + float(x[21])
        self.x = np.zeros(N_STATES)

    # ----- read-out --------------------------------------------------------------------------
    def attitude_cov_n(self):
        return self.p[PHI, PHI].copy()

    def mat_eb(self, mat_nb=None):
        """C_b^e of the current (or a given) C_b^n."""
        return self.mat_ne.T @ (self.mat_nb if mat_nb is None else mat_nb)


def _stack_mat_gb(refs):
    """The references' C_b^g as one stack (m, 3, 3)."""
    return np.array([r.mat_gb for r in refs]).reshape(-1, 3, 3)


def _mat_from_quat_scalar(q):
    """rotations.mat_from_quat of one quaternion (w, x, y, z), in plain floats."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _skew_scalar(v):
    """rotations.skew of one 3-vector, in plain floats."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


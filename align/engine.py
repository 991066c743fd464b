"""Streaming alignment engine: IMU and reference samples in, phase and attitude estimate out.

The same code serves live runs and replay. Samples are fed in time order; IMU samples are
buffered and processed in filter steps whose boundaries are fixed on the IMU timeline
(t0 + k * step_s), so the result depends only on the data, never on how the caller batches it.
A reference sample is used once the IMU timeline has passed its validity time.

Phases: waiting (no IMU data yet) -> coarse (inertial-frame coarse alignment, align.coarse) ->
fine (Kalman filter, align.fine) -> aligned (the filter's own sigma below the thresholds after the
minimum fine time) or failed (not converged within fine_s, or the mechanisation overflowed).
A long IMU gap restarts the coarse phase; a short one is bridged. Bad samples are rejected and
counted, never propagated.

References: seed paper (Yan et al., Sensors 2017, 17(12), 2709) secs. 3-4; PSINS CAligni0 (a
streaming coarse aligner).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from . import earth
from .coarse import CoarseAligner, coarse_cov_n, heading_bound
from .fine import DEG, DPH, UG, FineAligner, FineConfig, RefSample
from .navframes import make_frame
from .rotations import (cross, euler_from_mat, mat_from_euler_deg, mat_from_quat, quat_cumprod,
                        quat_from_mat, skew)
from .strapdown import Strapdown, propagate_attitude

PHASES = ("waiting", "coarse", "fine", "aligned", "failed")
# _sigma_deg's finite-difference step (rad); I, then the perturbed identities I + [eps e_i x]
_SIGMA_EPS = 1e-7
_SIGMA_PERTURBATIONS = np.concatenate([np.eye(3)[None], np.eye(3) + skew(_SIGMA_EPS * np.eye(3))])
_NORM_MARGIN = 1.0 - 1e-9                   # _clean_block: squared limits, shrunk by this
HEADING_POLICIES = ("auto", "always", "never")


@dataclass
class EngineConfig:
    """Site, method, durations and thresholds; angles in degrees, as configured."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0
    method: str = "polar"                    # polar | conventional | transversal
    coarse_s: float = 120.0
    fine_s: float = 480.0                    # the fine phase fails if not converged by then
    fine_min_s: float = 30.0
    coarse_form: str = "position"            # position | velocity (integral smoothing form)
    imu_rate_hz: float = 200.0
    imu_mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ref_mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    step_s: float = 2.0                      # filter step (covariance propagation and updates)
    ref_wait_s: float = 0.5                  # a step waits this long for late reference samples
    converge_level_deg: float = 0.015        # 1-sigma roll/pitch for 'aligned'
    converge_heading_deg: float = 0.05       # 1-sigma heading for 'aligned'
    heading_from_reference: str = "auto"     # auto | always | never (coarse-phase heading)
    ref_heading_sigma_deg: float = 0.05      # what the reference's heading is worth
    gap_bridge_s: float = 0.5                # IMU gaps up to this are bridged, longer restart
    max_rate_dps: float = 400.0
    max_accel_g: float = 20.0
    fine: FineConfig = field(default_factory=FineConfig)

    def validate(self):
        checks = [
            ("lat_deg", -90.0 <= self.lat_deg <= 90.0, "must be within [-90, 90]"),
            ("lon_deg", -180.0 <= self.lon_deg <= 360.0, "must be within [-180, 360]"),
            ("method", self.method in ("polar", "conventional", "transversal"), "polar | conventional | transversal"),
            ("coarse_s", self.coarse_s >= 10.0, "must be >= 10 s"),
            ("fine_s", self.fine_s > 0.0, "must be > 0"),
            ("coarse_form", self.coarse_form in ("position", "velocity"), "position | velocity"),
            ("imu_rate_hz", self.imu_rate_hz > 0.0, "must be > 0"),
            ("step_s", 0.05 <= self.step_s <= 10.0, "must be within [0.05, 10] s"),
            ("heading_from_reference", self.heading_from_reference in HEADING_POLICIES, "auto | always | never"),
            ("gap_bridge_s", self.gap_bridge_s >= 0.0, "must be >= 0"),
            ("ref_wait_s", 0.0 <= self.ref_wait_s <= 10.0, "must be within [0, 10] s"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"{name}: {why}, got {getattr(self, name)!r}")


@dataclass
class AlignState:
    """A snapshot of the engine: the polar.align.state/1 payload plus extensions."""

    phase: str
    method: str
    imu_time_ns: int | None
    elapsed_s: float
    lat_deg: float
    lon_deg: float
    grid_angle_deg: float
    q_b_to_G: list | None = None
    q_b_to_e: list | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
    heading_grid_deg: float | None = None
    heading_true_deg: float | None = None
    sigma_deg: dict = field(default_factory=lambda: {"roll": None, "pitch": None, "heading": None})
    gyro_bias_dph: list | None = None
    accel_bias_ug: list | None = None
    converged: bool = False
    heading_source: str | None = None       # extension: "sins" | "reference"
    coarse_form: str | None = None          # extension
    reason: str | None = None               # extension: why the phase is 'failed'

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _finite(x):
    return all(math.isfinite(v) for v in x)


def _good_reference(roll_deg, pitch_deg, heading_true_deg, speed) -> bool:
    """Angles present, finite and in range; speeds (when sent) three finite values."""
    try:
        if not (abs(roll_deg) <= 180.0 and abs(pitch_deg) <= 90.0):    # NaN fails too
            return False
        if heading_true_deg is not None and not -360.0 <= heading_true_deg <= 720.0:
            return False
    except TypeError:                                              # None or not a number
        return False
    if speed is None:
        return True
    if len(speed) != 3:
        return False
    surge, sway, heave = speed                     # (unrolled: this runs at the reference rate)
    return math.isfinite(surge) and math.isfinite(sway) and math.isfinite(heave)


class AlignmentEngine:
    """Feed IMU and reference samples in time order; read ``state()`` at any time."""

    def __init__(self, cfg: EngineConfig):
        cfg.validate()
        self.cfg = cfg
        self.lat, self.lon, self.alt = cfg.lat_deg * DEG, cfg.lon_deg * DEG, cfg.alt_m
        self.frame = make_frame(cfg.method)
        self.mat_ne_site = self.frame.mat_ne(self.lat, self.lon)       # C_e^n at the site (coarse phase)
        self.mat_Ge_site = earth.mat_Ge(self.lat, self.lon)
        self.mat_ge_site = earth.mat_ge(self.lat, self.lon)
        self.sigma = float(earth.grid_angle(self.lat, self.lon))
        self._grid_angle_deg = math.degrees(self.sigma)
        self._bias_lists = (None, None, None, None)  # fine biases (arrays) and their payload lists
        self.mat_bs = mat_from_euler_deg(cfg.imu_mounting_deg)          # C_s^b
        self._imu_mounted = not np.array_equal(self.mat_bs, np.eye(3))
        self.mat_b_ref = mat_from_euler_deg(cfg.ref_mounting_deg)       # C_dev^b
        self._ref_mounted = not np.array_equal(self.mat_b_ref, np.eye(3))
        self.dt_nominal = 1.0 / cfg.imu_rate_hz
        self._max_nominal_ns = int(1.5 * self.dt_nominal * 1e9)
        self._max_dtheta = cfg.max_rate_dps * DEG * self.dt_nominal
        self._max_dv = cfg.max_accel_g * earth.G0 * self.dt_nominal
        self.counters = {k: 0 for k in ("imu_samples", "imu_rejected", "imu_out_of_order", "imu_gaps_bridged",
                                        "restarts", "ref_samples", "ref_rejected", "ref_late", "ref_gated",
                                        "ref_used")}
        self._last_imu_ns = None
        self._last_ref_ns = None
        self._refs: deque[RefSample] = deque()
        self._last_state_phase = None            # add_block: the phase of the last state
        self._last_state_restarts = None         # add_block: the restart count at it
        self._recent_refs: deque[RefSample] = deque(maxlen=64)
        self._start(None)

    # ----- life cycle ------------------------------------------------------------------------
    def _start(self, t0_ns):
        """(Re)start the alignment with the inertial epoch at t0_ns (None: at the next sample)."""
        if getattr(self, "_marks", None):
            self._resolve_marks()              # states asked for before the restart
        self.t0_ns = t0_ns
        self.phase = "waiting"
        self.strap = Strapdown()
        self.coarse = CoarseAligner(self.lat, self.lon, self.alt, form=self.cfg.coarse_form)
        self.coarse_solution = None
        self.fine: FineAligner | None = None
        self.heading_source = None
        self.reason = None
        self.fine_start_s = None
        self.result_state = None
        self.coarse_report = None
        self._pending: list[tuple] = []
        self._scalar: list[tuple] = []
        self._pending_count = 0                  # samples in _pending (not counting _scalar)
        self._probe = None                       # (q, last dtheta, samples integrated, their last time)
        self._step_sigma = None                  # 1-sigma angles of the last filter step
        self._processed_s = 0.0
        self._next_boundary = self.cfg.step_s
        self._last_step_traj = None
        self._marks: list[tuple] = []            # add_block: states asked for, not yet computed
        self.last_block_clean = False            # add_block: was the last block clean (its fast path)

    def restart(self):
        """Start a new alignment from the next IMU sample (operator request)."""
        self.counters["restarts"] += 1
        self._refs.clear()
        self._start(None)

    # ----- input -----------------------------------------------------------------------------
    def add_imu(self, t_ns: int, dtheta_s, dv_s) -> None:
        """One IMU sample: sensor-frame increments over the interval ending at t_ns.

        The common case (good sample, nominal interval) stays in plain Python: a live gateway
        calls this at the IMU rate. Everything else takes the general path of add_imu_batch.
        """
        last = self._last_imu_ns
        try:
            t_ns = int(t_ns)
            th = [float(x) for x in dtheta_s]
            dv = [float(x) for x in dv_s]
        except (TypeError, ValueError):
            th = dv = None
        if (th is None or last is None or self.t0_ns is None or len(th) != 3 or len(dv) != 3
                or not 0 < t_ns - last <= self._max_nominal_ns
                or not _finite(th) or not _finite(dv)
                or math.sqrt(th[0] ** 2 + th[1] ** 2 + th[2] ** 2) > self._max_dtheta
                or math.sqrt(dv[0] ** 2 + dv[1] ** 2 + dv[2] ** 2) > self._max_dv):
            self.add_imu_batch([t_ns], [dtheta_s], [dv_s])
            return
        self.counters["imu_samples"] += 1
        self._last_imu_ns = t_ns
        t = (t_ns - self.t0_ns) * 1e-9
        self._scalar.append((t, (t_ns - last) * 1e-9, th, dv))
        if t > self._next_boundary + self.cfg.ref_wait_s + 1e-9:
            self._flush_scalar()
            while t > self._next_boundary + self.cfg.ref_wait_s + 1e-9:
                self._process_step()

    def _flush_scalar(self):
        """Move samples queued by add_imu's fast path into the pending arrays."""
        if self._scalar:
            t, dt, th, dv = zip(*self._scalar)
            self._pending.append((np.array(t), np.array(dt), np.array(th), np.array(dv)))
            self._pending_count += len(self._scalar)
            self._scalar = []

    def add_imu_batch(self, t_ns, dtheta_s, dv_s) -> None:
        """IMU samples in time order: t_ns (n,) int ns, increments (n, 3), sensor frame.

        Non-finite, out-of-range and out-of-order samples are rejected and counted; a gap up to
        gap_bridge_s is bridged, a longer one restarts the alignment at the sample after it.
        """
        try:
            t_ns = np.asarray(t_ns, dtype=np.int64).reshape(-1)
            th = np.asarray(dtheta_s, dtype=float).reshape(len(t_ns), 3)
            dv = np.asarray(dv_s, dtype=float).reshape(len(t_ns), 3)
        except (TypeError, ValueError):
            n = len(t_ns) if hasattr(t_ns, "__len__") else 1
            self.counters["imu_samples"] += n
            self.counters["imu_rejected"] += n
            return
        self.counters["imu_samples"] += len(t_ns)
        nominal = self.dt_nominal
        with np.errstate(invalid="ignore"):
            ok = (np.isfinite(th).all(axis=1) & np.isfinite(dv).all(axis=1)
                  & (np.linalg.norm(th, axis=1) <= self.cfg.max_rate_dps * DEG * nominal)
                  & (np.linalg.norm(dv, axis=1) <= self.cfg.max_accel_g * earth.G0 * nominal))
        self.counters["imu_rejected"] += int(np.sum(~ok))
        t_ns, th, dv = t_ns[ok], th[ok], dv[ok]
        last = np.iinfo(np.int64).min if self._last_imu_ns is None else self._last_imu_ns
        earlier_max = np.maximum.accumulate(np.concatenate([[last], t_ns[:-1]])) if len(t_ns) else t_ns
        in_order = t_ns > earlier_max
        self.counters["imu_out_of_order"] += int(np.sum(~in_order))
        t_ns, th, dv = t_ns[in_order], th[in_order], dv[in_order]
        while len(t_ns):
            t_ns, th, dv = self._accept_run(t_ns, th, dv)

    def _accept_run(self, t_ns, th, dv):
        """Accept samples up to the first long gap; return the samples from the gap on."""
        nominal = self.dt_nominal
        prev = np.concatenate([[t_ns[0] - int(round(nominal * 1e9)) if self._last_imu_ns is None
                                else self._last_imu_ns], t_ns[:-1]])
        dt = (t_ns - prev) * 1e-9
        long_gap = np.nonzero(dt > max(self.cfg.gap_bridge_s, 1.5 * nominal))[0]
        if len(long_gap) and long_gap[0] == 0 and self._last_imu_ns is not None:
            self.counters["restarts"] += 1
            self._start(None)
            self._last_imu_ns = None
            return t_ns, th, dv
        cut = long_gap[0] if len(long_gap) else len(t_ns)
        t_ns, th, dv, dt, rest = t_ns[:cut], th[:cut], dv[:cut], dt[:cut], (t_ns[cut:], th[cut:], dv[cut:])
        gap = dt > 1.5 * nominal
        if np.any(gap):
            # The lost samples are unknown: assume the rate of the sample after the gap held.
            self.counters["imu_gaps_bridged"] += int(np.sum(gap))
            scale = np.where(gap, dt / nominal, 1.0)[:, None]
            th, dv = th * scale, dv * scale
        if self.t0_ns is None:
            self.t0_ns = int(t_ns[0]) - int(round(dt[0] * 1e9))
        if self.phase == "waiting":
            self.phase = "coarse"
        self._last_imu_ns = int(t_ns[-1])
        self._append(((t_ns - self.t0_ns) * 1e-9), dt, th, dv)
        return rest

    def _append(self, t, dt, th, dv):
        """Queue samples; run a filter step once the timeline is ref_wait_s past its boundary,
        so that reference samples still on their way (latency, transmission) are in time."""
        self._flush_scalar()
        self._pending.append((t, dt, th, dv))
        self._pending_count += len(t)
        self._run_due_steps(t[-1])

    def _run_due_steps(self, t_last):
        """The filter steps whose wait the newest queued sample (at t_last) has passed."""
        while t_last > self._next_boundary + self.cfg.ref_wait_s + 1e-9:
            self._process_step()

    def add_block(self, t_ns, dtheta_s, dv_s, events=(), attitude: str = "all") -> list[tuple[AlignState, int]]:
        """IMU samples with reference samples, restarts and state requests between them.

        events: (k, item) in stream order, k = how many of the block's IMU samples come before
        the item; item is ("ref", t_ns, roll, pitch, heading, speed), ("restart",) or
        ("state",). Returns (state, restarts so far) for each state asked for, in order: what
        add_imu_batch / add_reference / restart / state() called in that order give (replay
        feeds whole seconds of a capture this way).

        A clean block (every sample good, in order, no gap, engine running) is validated once,
        and its states get their attitude later, all those of one filter interval together
        (_resolve_marks: one vectorised propagation): the last ``unresolved_states`` of the
        states returned so far are completed at the next filter step or by resolve_states().
        Their attitude equals state()'s to rounding (~1e-13 deg). With attitude="phase changes"
        only the states whose phase differs from the state before get one (a result is such a
        state): for a caller that publishes the states nowhere, the rest is wasted work. With
        attitude="phases" a state of a clean block whose phase and restart count are those of
        the state before is not made at all: its phase (a str) stands in for it.
        """
        t_ns = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        th = np.asarray(dtheta_s, dtype=float).reshape(len(t_ns), 3)
        dv = np.asarray(dv_s, dtype=float).reshape(len(t_ns), 3)
        self.last_block_clean = self._clean_block(t_ns, th, dv, events)
        if not self.last_block_clean:
            self.resolve_states()        # the unresolved states stay the last ones returned
            return self._block_in_order(t_ns, th, dv, events)
        self.counters["imu_samples"] += len(t_ns)
        t = (t_ns - self.t0_ns) * 1e-9
        dt = np.diff(t_ns, prepend=self._last_imu_ns) * 1e-9
        # The samples are queued lazily: only when a filter step must run before the next item
        # (its sample has come), not at every item; an item between two steps only needs the
        # sample count and time it stands after (one queued piece a step, not one an item).
        last_ns0 = self._last_imu_ns
        states: list = []
        fed = queued = 0                 # samples before the current item / already queued
        step_at = self._step_sample(t)   # the sample whose arrival runs the next filter step
        for k, item in events:
            if k > fed:
                fed = k
            while fed > step_at:         # that step comes before this item
                self._append_clean((t, dt, th, dv), queued, step_at + 1, t_ns[step_at])
                queued = step_at + 1
                step_at = self._step_sample(t)
            if item[0] == "ref":
                self.add_reference(*item[1:])
                continue
            restarts = self.counters["restarts"]
            if attitude == "phases" and (self.phase, restarts) == (self._last_state_phase,
                                                                  self._last_state_restarts):
                states.append((self.phase, restarts))
                continue
            st = self._state_shell(int(t_ns[fed - 1]) if fed else last_ns0)
            self._fill_step_fields(st)
            if attitude == "all" or st.phase != self._last_state_phase:
                self._marks.append((self._pending_count + fed - queued, st))
            self._last_state_phase, self._last_state_restarts = st.phase, restarts
            states.append((st, restarts))
        if queued < len(t_ns):
            self._append_clean((t, dt, th, dv), queued, len(t_ns), t_ns[-1])
        return states

    def _step_sample(self, t) -> int:
        """Index of the first sample of t (engine time, increasing) past the wait of the next
        filter step, i.e. whose arrival makes _append run it; len(t) if none is."""
        return int(np.searchsorted(t, self._next_boundary + self.cfg.ref_wait_s + 1e-9, side="right"))

    @property
    def unresolved_states(self) -> int:
        """How many of the states add_block returned still wait for their attitude."""
        return len(self._marks)

    @property
    def first_unresolved(self) -> AlignState | None:
        """The oldest state add_block returned that still waits for its attitude (the ones
        after it may be complete: with attitude="phase changes" most never wait)."""
        return self._marks[0][1] if self._marks else None

    def resolve_states(self) -> None:
        """Complete the states add_block returned (their attitude) now."""
        if self._marks:
            self._resolve_marks()

    def _clean_block(self, t_ns, th, dv, events) -> bool:
        """Every sample good, in order and at most 1.5 periods after the one before (no
        bridging, no restart), the engine past 'waiting', no restart requested."""
        if self.t0_ns is None or self._last_imu_ns is None or self.phase == "waiting" or self._scalar:
            return False
        if any(item[0] == "restart" for _, item in events):
            return False
        if len(t_ns) == 0:
            return True
        # The largest squared norm within the limit (a NaN or inf fails it too), with a margin
        # for the rounding of the squares: a sample that close to a limit takes the general
        # path, whose add_imu_batch decides on it exactly.
        with np.errstate(invalid="ignore", over="ignore"):
            ok = (np.einsum("ij,ij->i", th, th).max() <= self._max_dtheta ** 2 * _NORM_MARGIN
                  and np.einsum("ij,ij->i", dv, dv).max() <= self._max_dv ** 2 * _NORM_MARGIN)
        nominal = self.dt_nominal
        steps = np.diff(t_ns, prepend=self._last_imu_ns)
        return bool(ok and steps.min() > 0 and (steps * 1e-9).max() <= 1.5 * nominal)

    def _block_in_order(self, t_ns, th, dv, events) -> list[tuple[AlignState, int]]:
        """The general path of add_block: the calls it stands for, one after the other."""
        states, done = [], 0
        for k, item in events:
            if k > done:
                self.add_imu_batch(t_ns[done:k], th[done:k], dv[done:k])
                done = k
            if item[0] == "ref":
                self.add_reference(*item[1:])
            elif item[0] == "restart":
                self.restart()
            else:
                states.append((self.state(), self.counters["restarts"]))
                self._last_state_phase, self._last_state_restarts = states[-1][0].phase, states[-1][1]
        if done < len(t_ns):
            self.add_imu_batch(t_ns[done:], th[done:], dv[done:])
        return states

    def _append_clean(self, block, lo, hi, last_ns):
        """_append of samples lo..hi-1 of a clean block (t, dt, th, dv). Every sample of a clean
        block is queued, so the queued ones are the last ones fed: when they are all from this
        block, the queue becomes one slice of it (the filter step then joins no pieces)."""
        self._last_imu_ns = int(last_ns)
        back = self._pending_count
        if 0 < back <= lo:
            self._pending = [tuple(x[lo - back:hi] for x in block)]
            self._pending_count = back + hi - lo
            self._run_due_steps(block[0][hi - 1])
        else:
            self._append(*(x[lo:hi] for x in block))

    def add_reference(self, t_ns: int, roll_deg, pitch_deg, heading_true_deg=None, speed_vessel_mps=None) -> None:
        """An attitude-reference sample valid at t_ns (latency removed), our signs."""
        self.counters["ref_samples"] += 1
        t_ns = int(t_ns)
        if not _good_reference(roll_deg, pitch_deg, heading_true_deg, speed_vessel_mps):
            self.counters["ref_rejected"] += 1
            return
        if self._last_ref_ns is not None and t_ns <= self._last_ref_ns:
            self.counters["ref_rejected"] += 1
            return
        self._last_ref_ns = t_ns
        if self.t0_ns is None:
            return                              # nothing to compare with yet
        t = (t_ns - self.t0_ns) * 1e-9
        if t <= self._processed_s:
            self.counters["ref_late"] += 1
            return
        mat_gb = _mat_from_euler_scalar(roll_deg * DEG, pitch_deg * DEG, (heading_true_deg or 0.0) * DEG)
        if self._ref_mounted:                   # C_dev^g C_b^dev; an ideal mounting needs no product
            mat_gb = np.array(mat_gb).reshape(3, 3) @ self.mat_b_ref.T
        # the speeds as sent (three numbers): the filter stacks a step's samples with np.array;
        # positional: RefSample(t, mat_gb, has_heading, speed_vessel) (keywords cost as much again)
        self._refs.append(RefSample(t, mat_gb, heading_true_deg is not None,
                                    None if speed_vessel_mps is None else tuple(speed_vessel_mps)))

    # ----- processing ------------------------------------------------------------------------
    def _pending_after(self, skip):
        """The queued samples after the first `skip` (body frame), or None if there are none."""
        self._flush_scalar()
        need = self._pending_count - skip
        if need <= 0:
            return None
        tail = []
        for block in reversed(self._pending):          # newest first: usually one or two blocks
            n = len(block[0])
            tail.append(tuple(x[max(0, n - need):] for x in block))
            need -= n
            if need <= 0:
                break
        tail.reverse()
        t, dt, th, dv = (np.concatenate(x) for x in zip(*tail))
        return t, dt, self._to_body(th), self._to_body(dv)

    def _to_body(self, x_s):
        """Sensor-frame increments (n, 3) in the body frame; an ideal mounting needs no product."""
        return x_s @ self.mat_bs.T if self._imu_mounted else x_s

    def _merge_pending(self):
        """The queued samples as one block (they arrive in many small ones)."""
        self._flush_scalar()
        if len(self._pending) > 1:
            self._pending = [tuple(np.concatenate(x) for x in zip(*self._pending))]

    def _take_pending(self, t_end):
        """The queued samples up to t_end (body frame); later ones stay queued."""
        self._merge_pending()
        t, dt, th, dv = self._pending[0]
        k = int(np.searchsorted(t, t_end + 1e-9, side="right"))
        self._pending = [(t[k:], dt[k:], th[k:], dv[k:])] if k < len(t) else []
        self._pending_count = len(t) - k
        return t[:k], dt[:k], self._to_body(th[:k]), self._to_body(dv[:k])

    def _refs_until(self, t_end):
        out = []
        while self._refs and self._refs[0].t <= t_end + 1e-9:
            out.append(self._refs.popleft())
        return out

    def _process_step(self):
        if self._marks:
            self._merge_pending()
            self._resolve_marks()               # states asked for before this step changes them
        boundary = self._next_boundary
        self._next_boundary += self.cfg.step_s
        if not self._pending and not self._scalar:
            return
        t, dt, th, dv = self._take_pending(boundary)
        if len(t) == 0:
            return                              # a bridged gap spans this step
        refs = self._refs_until(boundary)
        self._recent_refs.extend(refs)
        fine_step = self.phase in ("fine", "aligned")
        if self.phase == "coarse":
            self._coarse_step(t, dt, th, dv, refs)
        elif fine_step:
            self._fine_step(t, dt, th, dv, refs)
        self._processed_s = float(t[-1])
        self._probe = None
        self._step_sigma = self._step_end_sigma()
        if fine_step and self.phase == "fine":          # (not at the hand-over from coarse)
            self._check_convergence(self._processed_s, self._step_sigma)
            if self.phase == "failed":
                self._step_sigma = None
        if self.phase == "aligned" and self.result_state is None:
            self.result_state = self.state()

    def _step_end_sigma(self):
        """1-sigma angles at the end of the step just run (the covariance only changes at steps)."""
        if self.phase == "coarse" and self.coarse_solution is not None:
            mat_ne = self.mat_ne_site
            mat_nb = mat_ne @ _mat_ie(self._processed_s) @ self.coarse_solution.mat_ib0 @ mat_from_quat(self.strap.q)
            return self._sigma_deg(mat_nb, self._coarse_cov_n(self.coarse.elapsed), mat_ne)
        if self.fine is not None and self.phase in ("fine", "aligned"):
            return self._sigma_deg(self.fine.mat_nb, self.fine.attitude_cov_n(), self.fine.mat_ne)
        return None

    def _coarse_step(self, t, dt, th, dv, refs):
        q, dv_b0 = self.strap.process(th, dv)
        self.coarse.add(dt, dv_b0)
        self._last_step_traj = (t, q)
        # An interim solution every few seconds, for the progress display.
        elapsed = self.coarse.elapsed
        if elapsed >= min(10.0, self.cfg.coarse_s) and (self.coarse_solution is None
                                                        or elapsed - self.coarse_solution.span_s >= 5.0 - 1e-9):
            self.coarse_solution = self.coarse.solve()
        if self.coarse.elapsed >= self.cfg.coarse_s - 1e-9:
            self._start_fine(refs)

    def _coarse_cov_n(self, span_s):
        """Coarse attitude covariance in n: the sensor error model plus what the sway leaves."""
        fc = self.cfg.fine
        cov = coarse_cov_n(self.lat, span_s, fc.gyro_bias_dph * DPH, fc.accel_bias_ug * UG,
                           fc.arw_dpsh * DEG / 60.0, fc.vrw_ug_rthz * UG, self.alt)
        level, heading = self.coarse.sway_sigma(fc.sway_amplitude_m, fc.sway_speed_mps)
        cov[0, 0] += level**2
        cov[1, 1] += level**2
        cov[2, 2] = min(cov[2, 2] + heading**2, np.pi**2)
        return cov

    def _start_fine(self, refs):
        t_s = self.coarse.elapsed
        sol = self.coarse.solve()
        self.coarse_solution = sol
        self.strap.rotate_frame(quat_from_mat(sol.mat_ib0))           # b0 -> i
        cov_n = self._coarse_cov_n(t_s)
        self.fine = FineAligner(self.frame, self.lat, self.lon, self.alt, self.strap, t_s, cov_n, self.cfg.fine)
        self.heading_source = "sins"
        self.coarse_report = self._coarse_report(cov_n)
        self._maybe_take_reference_heading(cov_n)
        self.phase = "fine"
        self.fine_start_s = t_s

    def _coarse_report(self, cov_n):
        """The SINS-only coarse result at hand-over, before any reference heading (diagnostics)."""
        fine = self.fine
        roll, pitch, hgrid = euler_from_mat(self.mat_Ge_site @ fine.mat_eb())
        fc = self.cfg.fine
        return {"t_s": fine.t, "roll_deg": math.degrees(roll), "pitch_deg": math.degrees(pitch),
                "heading_grid_deg": math.degrees(hgrid),
                "sigma_deg": self._sigma_deg(fine.mat_nb, cov_n, fine.mat_ne),
                "heading_bound_deg": math.degrees(heading_bound(self.lat, fc.gyro_bias_dph * DPH,
                                                                fc.accel_bias_ug * UG)),
                "form": self.coarse_solution.form}

    def _maybe_take_reference_heading(self, cov_n):
        policy = self.cfg.heading_from_reference
        sins_sigma = math.sqrt(cov_n[2, 2])
        want = policy == "always" or (policy == "auto" and sins_sigma > self.cfg.ref_heading_sigma_deg * DEG)
        if not want or self._last_step_traj is None:
            return
        t_step, q_b0 = self._last_step_traj
        # Only references inside the last step, where the per-sample SINS attitude is at hand.
        refs = [r for r in self._recent_refs if r.has_heading and t_step[0] <= r.t <= t_step[-1]]
        if not refs:
            return
        fine = self.fine
        diffs = []
        for r in refs:
            k = int(np.argmin(np.abs(t_step - r.t)))
            mat_nb_s = fine.mat_in(t_step[k]) @ self.coarse_solution.mat_ib0 @ mat_from_quat(q_b0[k])
            mat_nb_r = fine._ref_mat_nb(r, mat_nb_s)
            h_s = math.atan2(mat_nb_s[0, 1], mat_nb_s[1, 1])
            h_r = math.atan2(mat_nb_r[0, 1], mat_nb_r[1, 1])
            diffs.append(math.remainder(h_r - h_s, 2 * math.pi))
        dh = _median(diffs)
        # Heading + dh is Rz(-dh) on the left in n; as a rotation vector in i for the strapdown.
        fine.strap.correct(fine.mat_in(fine.t).T @ np.array([0.0, 0.0, -dh]))
        fine.mat_nb = fine.mat_in(fine.t) @ mat_from_quat(fine.strap.q)
        p = fine.p
        p[2, :] = 0.0
        p[:, 2] = 0.0
        p[2, 2] = (self.cfg.ref_heading_sigma_deg * DEG) ** 2
        self.heading_source = "reference"

    def _fine_step(self, t, dt, th, dv, refs):
        fine = self.fine
        fine.step(t, dt, th, dv, refs)
        self.counters["ref_gated"] = fine.counters["ref_gated"]
        self.counters["ref_used"] = fine.counters["ref_used"]
        if fine.failed_reason:
            self.phase, self.reason = "failed", fine.failed_reason

    def _check_convergence(self, t_s, sig):
        """After a fine step (t_s its end, sig its 1-sigma angles): aligned, failed or on."""
        fine_elapsed = t_s - self.fine_start_s
        ok = (sig["roll"] <= self.cfg.converge_level_deg and sig["pitch"] <= self.cfg.converge_level_deg
              and sig["heading"] <= self.cfg.converge_heading_deg)
        if ok and fine_elapsed >= self.cfg.fine_min_s:
            self.phase = "aligned"
        elif fine_elapsed >= self.cfg.fine_s:
            self.phase = "failed"
            self.reason = (f"not converged after {self.cfg.fine_s:g} s of fine alignment "
                           f"(sigma roll {sig['roll']:.4f}, pitch {sig['pitch']:.4f}, heading {sig['heading']:.4f} deg)")

    # ----- output ----------------------------------------------------------------------------
    def _sigma_deg(self, mat_nb, cov_n, mat_ne):
        """1-sigma roll/pitch/heading (deg) from the attitude covariance in n, via the Euler Jacobian."""
        mat_Gn = self.mat_Ge_site @ mat_ne.T
        mat_Gb = mat_Gn @ mat_nb
        cov_G = mat_Gn @ cov_n @ mat_Gn.T
        # Jacobian by forward differences: column i from the small rotation eps about G axis i;
        # the angles of C_b^G and of the three perturbed matrices from one stacked product (the
        # same bits as one at a time: the identity's product is exact)
        angles = np.array(euler_from_mat(_SIGMA_PERTURBATIONS @ mat_Gb))       # (angle, 1 + i)
        diff = angles[:, 1:] - angles[:, :1]
        diff[2] = [math.remainder(d, 2 * math.pi) for d in diff[2].tolist()]
        jac = diff / _SIGMA_EPS
        roll, pitch, heading = (math.degrees(math.sqrt(max(v, 0.0))) for v in np.diag(jac @ cov_G @ jac.T).tolist())
        return {"roll": roll, "pitch": pitch, "heading": min(heading, 180.0)}

    def _current_attitude(self):
        """(t_s, C_b^n, C_e^n) at the newest IMU sample, or None before a coarse solution."""
        base = self._attitude_base()
        if base is None:
            return None
        strap, t_s, mat_ne, mat_right, bias_g = base
        # Extrapolate over the samples not yet in a filter step, without touching the state. The
        # probe keeps what it integrated until the next step, so each call adds only new samples.
        q, prev, done, t_probe = self._probe or (strap.q, strap.last_dtheta, 0, t_s)
        tail = self._pending_after(done)
        if tail is not None:
            t, dt, th, _ = tail
            q, prev = propagate_attitude(q, prev, (th - bias_g * dt[:, None]).tolist())
            done, t_probe = done + len(t), float(t[-1])
        self._probe = (q, prev, done, t_probe)
        mat_nb = mat_ne @ _mat_ie(t_probe) @ mat_right @ mat_from_quat(q)
        return t_probe, mat_nb, mat_ne

    def _resolve_marks(self):
        """Give the states add_block was asked for since the last filter step their attitude,
        together: the step's attitude propagated over the samples that were queued when each
        was asked for (what state() does one at a time), in one vectorised propagation."""
        marks, self._marks = self._marks, []
        base = self._attitude_base() if self.phase != "failed" else None
        if base is None:
            return
        strap, t_s, mat_ne, mat_right, bias_g = base
        need = max(npend for npend, _ in marks)
        qs, ts = strap.q[None, :], np.array([t_s])
        if need:
            t, dt, th, _ = self._pending_after(0)
            t, dt, th = t[:need], dt[:need], th[:need]
            qs = np.concatenate([qs, _propagate_all(strap.q, strap.last_dtheta, th - bias_g * dt[:, None])])
            ts = np.concatenate([ts, t])
        rows = np.array([npend for npend, _ in marks])
        mat_nb = mat_ne @ _mat_ie_stack(ts[rows]) @ mat_right @ mat_from_quat(qs[rows])
        mat_eb = mat_ne.T @ mat_nb
        mat_Gb = self.mat_Ge_site @ mat_eb
        roll, pitch, hgrid = (np.degrees(a).tolist() for a in euler_from_mat(mat_Gb))
        q_e, q_G = quat_from_mat(mat_eb).tolist(), quat_from_mat(mat_Gb).tolist()
        htrue = [None] * len(marks)
        if abs(self.cfg.lat_deg) <= 89.999:
            htrue = np.degrees(euler_from_mat(self.mat_ge_site @ mat_eb)[2]).tolist()
        for j, (_, st) in enumerate(marks):
            st.q_b_to_e, st.q_b_to_G = q_e[j], q_G[j]
            st.roll_deg, st.pitch_deg, st.heading_grid_deg = roll[j], pitch[j], hgrid[j]
            st.heading_true_deg = htrue[j]

    def _attitude_base(self):
        """(strapdown, its time, C_e^n, right factor, gyro bias) the attitude is propagated
        from, or None before a coarse solution."""
        if self.phase == "coarse" and self.coarse_solution is not None:
            return (self.strap, self._processed_s, self.mat_ne_site,
                    self.coarse_solution.mat_ib0, np.zeros(3))
        if self.fine is not None and self.phase in ("fine", "aligned"):
            return self.fine.strap, self.fine.t, self.fine.mat_ne, np.eye(3), self.fine.bias_gyro
        return None

    def _state_shell(self, last_imu_ns) -> AlignState:
        """The state's fields that need no attitude."""
        cfg = self.cfg
        return AlignState(phase=self.phase, method=cfg.method, imu_time_ns=last_imu_ns,
                          elapsed_s=0.0 if self.t0_ns is None or last_imu_ns is None
                          else (last_imu_ns - self.t0_ns) * 1e-9,
                          lat_deg=cfg.lat_deg, lon_deg=cfg.lon_deg, grid_angle_deg=self._grid_angle_deg,
                          converged=self.phase == "aligned", heading_source=self.heading_source,
                          coarse_form=cfg.coarse_form, reason=self.reason)

    def _fill_step_fields(self, st: AlignState) -> None:
        """Sigma and biases: they change only at filter steps."""
        if self._step_sigma is not None:
            st.sigma_deg = dict(self._step_sigma)
        if self.fine is not None and self.phase in ("fine", "aligned"):
            gyro_dph, accel_ug = self._bias_payload(self.fine)
            st.gyro_bias_dph, st.accel_bias_ug = list(gyro_dph), list(accel_ug)

    def _bias_payload(self, fine):
        """The fine filter's biases in deg/h and ug as lists, converted once per new estimate
        (the filter replaces its bias arrays at each feedback; a state a tenth of a second)."""
        gyro, accel, gyro_dph, accel_ug = self._bias_lists
        if gyro is not fine.bias_gyro or accel is not fine.bias_accel:
            gyro, accel = fine.bias_gyro, fine.bias_accel
            gyro_dph, accel_ug = (gyro / DPH).tolist(), (accel / UG).tolist()
            self._bias_lists = (gyro, accel, gyro_dph, accel_ug)
        return gyro_dph, accel_ug

    def state(self) -> AlignState:
        st = self._state_shell(self._last_imu_ns)
        if self.phase == "failed":
            return st
        cur = self._current_attitude()
        if cur is None:
            return st
        t_s, mat_nb, mat_ne = cur
        mat_eb = mat_ne.T @ mat_nb
        mat_Gb = self.mat_Ge_site @ mat_eb
        roll, pitch, hgrid = euler_from_mat(mat_Gb)
        st.q_b_to_e = quat_from_mat(mat_eb).tolist()
        st.q_b_to_G = quat_from_mat(mat_Gb).tolist()
        st.roll_deg, st.pitch_deg = math.degrees(roll), math.degrees(pitch)
        st.heading_grid_deg = math.degrees(hgrid)
        if abs(self.cfg.lat_deg) <= 89.999:
            st.heading_true_deg = math.degrees(euler_from_mat(self.mat_ge_site @ mat_eb)[2])
        self._fill_step_fields(st)
        return st

    def flush(self) -> None:
        """Process every buffered sample now (end of a replay or a test)."""
        self._flush_scalar()
        while self._pending:
            self._process_step()
        self.resolve_states()


def _median(xs: list[float]) -> float:
    """np.median of finite floats, bit for bit (even count: (a + b) / 2 of the middle two, as
    np.mean computes it), without its NaN check, which imports numpy.ma: 13 ms once per
    alignment, in the replay's engine process where it is on the critical path."""
    s = sorted(xs)
    m = len(s) // 2
    return s[m] if len(s) % 2 else (s[m - 1] + s[m]) / 2


def _mat_from_euler_scalar(r, p, h):
    """rotations.mat_from_euler for one angle triple, in plain floats (it runs per sample), as
    a row-major 9-tuple: the filter step stacks a step's references into one array anyway."""
    cr, sr, cp, sp, ch, sh = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(h), math.sin(h)
    return (ch * cr + sh * sp * sr, sh * cp, ch * sr - sh * sp * cr,
            -sh * cr + ch * sp * sr, ch * cp, -sh * sr - ch * sp * cr,
            -cp * sr, sp, cp * cr)


def _propagate_all(q, prev_dtheta, dthetas):
    """The attitude after each of the increments dthetas (n, 3): strapdown.propagate_attitude's
    coning-corrected update, vectorised, every intermediate kept (n, 4). One scan instead of n
    Python steps; equal to the sequential result to rounding."""
    th = np.asarray(dthetas, dtype=float)
    before = np.concatenate([[prev_dtheta if prev_dtheta is not None else th[0]], th[:-1]])
    a = th + cross(before, th) / 12.0
    if prev_dtheta is None:
        a[0] = th[0]
    a2 = np.einsum("ij,ij->i", a, a)
    big = a2 >= 1e-12
    half = 0.5 * np.sqrt(a2)
    k = np.where(big, np.sin(half) / np.where(big, 2.0 * half, 1.0), 0.5 - a2 / 48.0)
    c = np.where(big, np.cos(half), 1.0 - a2 / 8.0)
    steps = np.concatenate([np.asarray(q, dtype=float)[None, :],
                            np.column_stack([c, k[:, None] * a])])
    return quat_cumprod(steps)[1:]


def _mat_ie_stack(t_s):
    """C_i^e at each of the times t_s (n,): a stack (n, 3, 3)."""
    a = earth.RATE * np.asarray(t_s, dtype=float)
    out = np.zeros(a.shape + (3, 3))
    out[:, 0, 0] = out[:, 1, 1] = np.cos(a)
    out[:, 0, 1] = np.sin(a)
    out[:, 1, 0] = -out[:, 0, 1]
    out[:, 2, 2] = 1.0
    return out


def _mat_ie(t_s):
    """C_i^e at t_s after the inertial epoch."""
    c, s = math.cos(earth.RATE * t_s), math.sin(earth.RATE * t_s)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])

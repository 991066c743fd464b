"""Scenario runs: the simulator fed through the engine, with errors against the simulator's truth.

One routine serves the tests, the accuracy benchmark and the demo's final table, so that every
accuracy number comes from the same path the product uses (the streaming engine API, samples
in time order, one-second feeding blocks by default).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .engine import AlignmentEngine, EngineConfig
from .rotations import mat_from_quat, unskew
from .simulator import Scenario, Simulator

EPOCH_NS = 1_780_000_000_000_000_000     # an arbitrary CLOCK_REALTIME origin for simulated runs


@dataclass
class RunResult:
    """Errors (estimate minus truth, deg) and sigmas at the checkpoints of one run."""

    times_s: list = field(default_factory=list)
    phases: list = field(default_factory=list)
    errors_deg: list = field(default_factory=list)      # [roll, pitch, heading_grid]
    sigmas_deg: list = field(default_factory=list)      # [roll, pitch, heading] (None while unknown)
    coarse_report: dict | None = None
    coarse_error_deg: list | None = None                # SINS-only coarse result at hand-over
    final_state: dict | None = None
    counters: dict | None = None
    aligned_at_s: float | None = None

    def at(self, t_s):
        """Index of the checkpoint at (or just after) t_s."""
        return int(np.searchsorted(np.asarray(self.times_s), t_s - 1e-6))


def attitude_error_deg(state: dict, truth: dict, k: int = 0):
    """Roll, pitch, grid-heading error (deg) of a state against truth sample k."""
    return [state["roll_deg"] - truth["roll_deg"][k], state["pitch_deg"] - truth["pitch_deg"][k],
            math.remainder(state["heading_grid_deg"] - truth["heading_grid_deg"][k], 360.0)]


def rotation_error_deg(q_est, q_true):
    """Small-angle rotation error vector (deg) between two q_b_to_e."""
    return np.degrees(unskew(mat_from_quat(np.asarray(q_est)) @ mat_from_quat(np.asarray(q_true)).T))


def make_config(sc: Scenario, **overrides) -> EngineConfig:
    cfg = EngineConfig(lat_deg=sc.lat_deg, lon_deg=sc.lon_deg, alt_m=sc.alt_m, imu_rate_hz=sc.imu_rate_hz,
                       imu_mounting_deg=sc.imu_mounting_deg, ref_mounting_deg=sc.ref_mounting_deg)
    fine_over = overrides.pop("fine", None)
    cfg = replace(cfg, **overrides)
    if fine_over:
        cfg = replace(cfg, fine=replace(cfg.fine, **fine_over))
    return cfg


def run_scenario(sc: Scenario, seed: int, duration_s: float, cfg: EngineConfig | None = None,
                 checkpoint_s: float = 10.0, block_s: float = 1.0, use_reference: bool = True,
                 send_speeds: bool = False, ref_time_offset_s: float = 0.0) -> RunResult:
    """Simulate, feed the engine in time order, and record errors every checkpoint_s.

    ref_time_offset_s shifts the reference time stamps (e.g. to feed arrival times instead of
    validity times, as a gateway that forgot the latency would).
    """
    sim = Simulator(sc, seed)
    eng = AlignmentEngine(cfg or make_config(sc))
    out = RunResult()
    n_blocks = int(round(duration_s / block_s))
    next_check = checkpoint_s
    for b in range(n_blocks):
        t0, t1 = b * block_s, (b + 1) * block_s
        if use_reference:
            _feed_reference(eng, sim.reference(t0, t1), send_speeds, ref_time_offset_s)
        imu = sim.imu(t0, t1)
        eng.add_imu_batch(EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s)
        if out.aligned_at_s is None and eng.phase == "aligned":
            out.aligned_at_s = t1
        if out.coarse_report is None and eng.coarse_report is not None:
            _record_coarse(out, eng, sim)
        if t1 >= next_check - 1e-9:
            next_check += checkpoint_s
            _checkpoint(out, eng, sim, t1)
    out.final_state = eng.state().to_dict()
    out.counters = dict(eng.counters)
    return out


def _feed_reference(eng, ref, send_speeds, offset_s):
    for j in range(len(ref.t_valid)):
        speeds = ((ref.surge_speed_mps[j], ref.sway_speed_mps[j], ref.heave_speed_mps[j])
                  if send_speeds else None)
        eng.add_reference(EPOCH_NS + int(round((ref.t_valid[j] + offset_s) * 1e9)), float(ref.roll_deg[j]),
                          float(ref.pitch_deg[j]), float(ref.heading_true_deg[j]), speeds)


def _record_coarse(out, eng, sim):
    rep = eng.coarse_report
    truth = sim.truth(rep["t_s"])
    out.coarse_report = rep
    out.coarse_error_deg = attitude_error_deg(rep, truth)


def _checkpoint(out, eng, sim, t1):
    st = eng.state().to_dict()
    out.times_s.append(t1)
    out.phases.append(st["phase"])
    if st["q_b_to_e"] is None:
        out.errors_deg.append(None)
        out.sigmas_deg.append(None)
        return
    truth = sim.truth((st["imu_time_ns"] - EPOCH_NS) * 1e-9)
    out.errors_deg.append(attitude_error_deg(st, truth))
    sig = st["sigma_deg"]
    out.sigmas_deg.append([sig["roll"], sig["pitch"], sig["heading"]])

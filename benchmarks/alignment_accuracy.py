"""Accuracy and speed of the alignment engine; writes docs/accuracy.md and its PNG plots.

Run:  python3 benchmarks/alignment_accuracy.py            (20 seeds, about 10 minutes on 2 cores)
      python3 benchmarks/alignment_accuracy.py --seeds 5  (a quick look)
Needs the bench extra (pip install -e '.[bench]') for the plots and the pyins comparison.

Every number is computed by align.evaluation.run_scenario: the simulator of align.simulator fed
through the streaming engine in one-second blocks, errors against the simulator's truth.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from align import earth  # noqa: E402
from align.coarse import heading_bound  # noqa: E402
from align.engine import AlignmentEngine  # noqa: E402
from align.evaluation import EPOCH_NS, make_config, run_scenario  # noqa: E402
from align.simulator import DPH, UG, Scenario, Simulator  # noqa: E402
from align.strapdown import Strapdown  # noqa: E402

S85 = Scenario()
DOCS = ROOT / "docs"


def pct(x, q):
    return float(np.percentile(np.asarray(x), q))


def fmt(x, nd=4):
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


# ----- experiments ---------------------------------------------------------------------------
def s85_runs(seeds):
    """Coarse at 120 s (SINS only) and fine at 300 s, per seed."""
    rows = []
    for seed in range(seeds):
        r = run_scenario(S85, seed, 300.0)
        rows.append(r)
    return rows


def coarse_forms(seeds, lat=85.0, span=120.0):
    out = {}
    for form in ("position", "velocity"):
        sc = replace(S85, lat_deg=lat)
        errs = []
        for seed in range(seeds):
            r = run_scenario(sc, seed, span + 1.0, make_config(sc, coarse_form=form, coarse_s=span))
            errs.append(r.coarse_error_deg)
        out[form] = np.array(errs)
    noise_free = {}
    for form in ("position", "velocity"):
        sc = S85.noise_free()
        noise_free[form] = np.array([run_scenario(sc, s, span + 1.0, make_config(sc, coarse_form=form,
                                                                                   coarse_s=span)).coarse_error_deg
                                     for s in range(seeds)])
    return out, noise_free


def latitude_sweep(seeds, lats, lons=(10.0,)):
    rows = {}
    for lat in lats:
        for lon in lons:
            sc = replace(S85, lat_deg=lat, lon_deg=lon)
            rows[(lat, lon)] = [run_scenario(sc, seed, 300.0) for seed in range(seeds)]
    return rows


def method_sweep(seeds, lats):
    rows = {}
    for method in ("polar", "conventional", "transversal"):
        for lat in lats:
            sc = replace(S85, lat_deg=lat)
            rows[(method, lat)] = [run_scenario(sc, seed, 300.0, make_config(sc, method=method))
                                   for seed in range(seeds)]
    return rows


def self_alignment(seeds, lats, span=600.0):
    rows = {}
    for lat in lats:
        sc = replace(S85, lat_deg=lat)
        rows[lat] = [run_scenario(sc, seed, span, make_config(sc, fine_s=1e6), use_reference=False)
                     for seed in range(seeds)]
    return rows


def motion_models(seeds):
    rows = {}
    for lat, use_ref in ((85.0, True), (45.0, False), (85.0, False)):
        sc = replace(S85, lat_deg=lat)
        for motion in ("zero", "sway", "reference"):
            span = 300.0 if use_ref else 600.0
            rows[(lat, use_ref, motion)] = [
                run_scenario(sc, seed, span, make_config(sc, fine_s=1e6, fine={"motion": motion}),
                             use_reference=use_ref, send_speeds=motion == "reference")
                for seed in range(seeds)]
    return rows


def speed(minutes=10.0, repeats=3):
    """Engine CPU time for a 200 Hz IMU + 10 Hz OCTANS alignment, fed in 1 s blocks."""
    sim = Simulator(S85, 1)
    span = minutes * 60.0
    blocks = []
    for s in range(int(span)):
        ref, imu = sim.reference(s, s + 1.0), sim.imu(s, s + 1.0)
        blocks.append((ref, EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s))
    times = []
    for _ in range(repeats):
        eng = AlignmentEngine(make_config(S85, fine_s=1e6))
        t0 = time.process_time()
        for ref, t_ns, th, dv in blocks:
            for j in range(len(ref.t_valid)):
                eng.add_reference(EPOCH_NS + int(round(ref.t_valid[j] * 1e9)), float(ref.roll_deg[j]),
                                  float(ref.pitch_deg[j]), float(ref.heading_true_deg[j]))
            eng.add_imu_batch(t_ns, th, dv)
        times.append(time.process_time() - t0)
    imu_all = np.concatenate([b[2] for b in blocks]), np.concatenate([b[3] for b in blocks])
    t0 = time.process_time()
    Strapdown().process(*imu_all)
    ours_strapdown = time.process_time() - t0
    return {"span_s": span, "engine_s": min(times), "engine_runs": times, "strapdown_s": ours_strapdown,
            "pyins_s": pyins_strapdown(imu_all, sim)}


def pyins_strapdown(imu_all, sim):
    """pyins' batched strapdown on the same increments (NED / FRD), or None if not installed."""
    try:
        import pandas as pd
        from pyins import strapdown as ps
    except ImportError:
        return None
    dth, dv = imu_all
    to_frd = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])   # RFU -> FRD
    dth, dv = dth @ to_frd.T, dv @ to_frd.T
    n = len(dth)
    index = np.arange(n + 1) * sim.dt
    imu = pd.DataFrame(np.vstack([np.zeros((1, 6)), np.hstack([dth, dv])]), index=index,
                       columns=ps.GYRO_COLS + ps.ACCEL_COLS)
    truth = sim.truth(0.0)
    pva = pd.Series({"lat": S85.lat_deg, "lon": S85.lon_deg, "alt": 0.0, "VN": 0.0, "VE": 0.0, "VD": 0.0,
                     "roll": float(truth["roll_deg"][0]), "pitch": float(truth["pitch_deg"][0]),
                     "heading": float(truth["heading_true_deg"][0])})
    ps.Integrator(pva).integrate(ps.compute_increments_from_imu(imu.iloc[:200], "increment"))  # JIT warm-up
    t0 = time.process_time()
    ps.Integrator(pva).integrate(ps.compute_increments_from_imu(imu, "increment"))
    return time.process_time() - t0


def _rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 1e6


def memory(hours=1.0):
    """Python heap and resident set size while an hour of data streams through the engine.

    Runs in a fresh interpreter (``--memory-json``) so that the RSS is the engine's own."""
    out = subprocess.run([sys.executable, __file__, "--memory-json", str(hours)], capture_output=True,
                         text=True, check=True)
    return [tuple(x) for x in json.loads(out.stdout)]


def _memory_run(hours):
    sim = Simulator(S85, 2)
    eng = AlignmentEngine(make_config(S85, fine_s=1e6))
    tracemalloc.start()
    samples = []
    for s in range(int(hours * 3600)):
        ref, imu = sim.reference(s, s + 1.0), sim.imu(s, s + 1.0)
        for j in range(len(ref.t_valid)):
            eng.add_reference(EPOCH_NS + int(round(ref.t_valid[j] * 1e9)), float(ref.roll_deg[j]),
                              float(ref.pitch_deg[j]), float(ref.heading_true_deg[j]))
        eng.add_imu_batch(EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s)
        if s % 600 == 599:
            cur, _ = tracemalloc.get_traced_memory()
            samples.append((s + 1, cur / 1e6, _rss_mb()))
    tracemalloc.stop()
    return samples


# ----- report --------------------------------------------------------------------------------
def summarize(runs, k=-1):
    err = np.array([r.errors_deg[k] for r in runs if r.errors_deg[k] is not None])
    sig = np.array([r.sigmas_deg[k] for r in runs if r.sigmas_deg[k] is not None])
    within = np.mean(np.abs(err) <= 3 * sig, axis=0) if len(err) else np.full(3, np.nan)
    aligned = [r.aligned_at_s for r in runs]
    return {"n": len(runs), "abs_max": np.max(np.abs(err), axis=0) if len(err) else np.full(3, np.nan),
            "rms": np.sqrt(np.mean(err**2, axis=0)) if len(err) else np.full(3, np.nan),
            "sigma_mean": np.mean(sig, axis=0) if len(sig) else np.full(3, np.nan), "within3": within,
            "aligned": sum(a is not None and a <= 300 for a in aligned),
            "aligned_at_max": max((a for a in aligned if a is not None), default=None),
            "failed": sum(r.final_state["phase"] == "failed" for r in runs)}


def plot(path, fn):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(7, 4))
    fn(ax)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--out", default=str(DOCS / "accuracy.md"))
    ap.add_argument("--memory-json", type=float, metavar="HOURS", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_json:
        print(json.dumps(_memory_run(args.memory_json)))
        return
    n = args.seeds
    t_start = time.time()
    lines = ["# Alignment accuracy and speed\n",
             f"Generated by `python3 benchmarks/alignment_accuracy.py --seeds {n}` "
             f"({time.strftime('%Y-%m-%d')}, this repository's simulator and engine). Errors are estimate "
             "minus truth; heading is grid heading. Scenario S85 unless stated: latitude 85 deg, longitude 10 deg; "
             "roll 5 deg/15 s, pitch 3 deg/12 s, yaw 2 deg/30 s; heave 0.3 m/9 s, sway 0.2 m/7 s, random phases "
             "(every run starts mid-sway) and random mean heading; IMU 200 Hz, gyro bias 0.01 deg/h and "
             "accelerometer bias 100 micro-g per axis (random signs), ARW 0.001 deg/sqrt(h), VRW 10 micro-g/sqrt(Hz); "
             "OCTANS 10 Hz, heading bias 0.02 deg, roll/pitch bias 0.005 deg (random signs), white noise "
             "0.01 deg, latency 10 ms (removed by the time stamps, as the gateway does). Engine defaults: "
             "coarse 120 s (position-integral form), fine until converged (sigma roll/pitch <= 0.015 deg, "
             "heading <= 0.05 deg, at least 30 s).\n"]

    # S85
    runs = s85_runs(n)
    coarse = np.array([r.coarse_error_deg for r in runs])
    csig = np.array([[r.coarse_report["sigma_deg"][k] for k in ("roll", "pitch", "heading")] for r in runs])
    bound_true = math.degrees(heading_bound(math.radians(85.0), 0.01 * DPH, 100 * UG))
    noise_floor = math.degrees(0.001 * math.pi / 180 / 60 / (earth.RATE * math.cos(math.radians(85)) * math.sqrt(120)))
    lines += ["## S85: coarse alignment after 120 s (SINS only, before any reference heading)\n",
              "| | roll | pitch | heading |\n|---|---|---|---|",
              f"| max abs error (deg) | {fmt(np.max(abs(coarse[:, 0])))} | {fmt(np.max(abs(coarse[:, 1])))} | {fmt(np.max(abs(coarse[:, 2])), 3)} |",
              f"| rms error (deg) | {fmt(np.sqrt(np.mean(coarse[:, 0]**2)))} | {fmt(np.sqrt(np.mean(coarse[:, 1]**2)))} | {fmt(np.sqrt(np.mean(coarse[:, 2]**2)), 3)} |",
              f"| reported 1-sigma (mean) | {fmt(csig[:, 0].mean())} | {fmt(csig[:, 1].mean())} | {fmt(csig[:, 2].mean(), 3)} |",
              f"| runs with abs error <= 3 sigma | {np.mean(abs(coarse[:, 0]) <= 3 * csig[:, 0]):.0%} | {np.mean(abs(coarse[:, 1]) <= 3 * csig[:, 1]):.0%} | {np.mean(abs(coarse[:, 2]) <= 3 * csig[:, 2]):.0%} |",
              f"| runs within target (0.05 / 0.05 / 1 deg) | {np.mean(abs(coarse[:, 0]) <= 0.05):.0%} | {np.mean(abs(coarse[:, 1]) <= 0.05):.0%} | {np.mean(abs(coarse[:, 2]) <= 1.0):.0%} |\n",
              f"Theoretical heading bound for these sensors: eps/(w_ie cos L) + nabla tan L / g = "
              f"**{bound_true:.3f} deg** (bias terms, alignment-math.md 6), plus the white-noise floor "
              f"ARW/(w_ie cos L sqrt(T)) = {noise_floor:.3f} deg and the VRW term. "
              "At 85 deg the SINS heading after 120 s is therefore worse than the OCTANS, so the engine "
              "(heading_from_reference = auto) hands the OCTANS heading to the fine filter and says so "
              "(`heading_source: reference`).\n"]
    s = summarize(runs)
    lines += ["## S85: after fine alignment (300 s in all)\n",
              "| | roll | pitch | heading |\n|---|---|---|---|",
              "| max abs error (deg) | " + " | ".join(fmt(x) for x in s["abs_max"]) + " |",
              "| rms error (deg) | " + " | ".join(fmt(x) for x in s["rms"]) + " |",
              "| reported 1-sigma (mean) | " + " | ".join(fmt(x) for x in s["sigma_mean"]) + " |",
              "| runs with abs error <= 3 sigma | " + " | ".join(f"{x:.0%}" for x in s["within3"]) + " |\n",
              f"Aligned (converged) within 300 s in {s['aligned']} of {s['n']} runs; latest at "
              f"{s['aligned_at_max']} s. Targets: heading 0.05 deg, roll/pitch 0.015 deg.\n"]
    if plot(DOCS / "accuracy_s85.png", lambda ax: _plot_convergence(ax, runs)):
        lines.append("![S85 convergence](accuracy_s85.png)\n")

    # coarse forms
    forms, forms_nf = coarse_forms(n)
    lines += ["## Velocity-integral vs position-integral coarse alignment (85 deg, 120 s)\n",
              "| form | heading rms, S85 (deg) | heading max, S85 | heading rms, noise-free with sway | heading max, noise-free |",
              "|---|---|---|---|---|"]
    for form in ("velocity", "position"):
        e, enf = forms[form][:, 2], forms_nf[form][:, 2]
        lines.append(f"| {form} | {fmt(np.sqrt(np.mean(e**2)), 3)} | {fmt(np.max(abs(e)), 3)} | "
                     f"{fmt(np.sqrt(np.mean(enf**2)), 5)} | {fmt(np.max(abs(enf)), 5)} |")
    lines += ["\nBoth forms project the initial-sway nuisance out (a constant for V, a constant and a ramp for P) "
              "and low-pass both sides alike before the Wahba fit. The position form is the default: on the same "
              "noise-free mid-sway data it leaves the smaller sway residual, because integrating once more "
              "divides the sway term by its angular frequency. With sensor noise the two are close.\n"]

    # latitude sweep
    lats = [88.0, 89.5, 89.9, 89.99, 90.0]
    sweep = latitude_sweep(n, lats)
    sweep_lon = latitude_sweep(max(3, n // 4), [89.9, 90.0], lons=(-135.0, 170.0))
    lines += ["## Fine alignment near the pole (polar method, 300 s)\n",
              "| latitude | longitude | runs | aligned <= 300 s | heading max err | roll max | pitch max | heading sigma | within 3 sigma (r/p/h) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for (lat, lon), rs in list(sweep.items()) + list(sweep_lon.items()):
        s = summarize(rs)
        lines.append(f"| {lat} | {lon} | {s['n']} | {s['aligned']} | {fmt(s['abs_max'][2])} | {fmt(s['abs_max'][0])} | "
                     f"{fmt(s['abs_max'][1])} | {fmt(s['sigma_mean'][2])} | "
                     + "/".join(f"{x:.0%}" for x in s["within3"]) + " |")
    lines.append("")

    # methods
    mlats = [80.0, 85.0, 88.0, 89.0, 89.5, 89.9, 89.99, 90.0]
    ms = method_sweep(max(3, n // 4), mlats)
    lines += ["## Polar, conventional and transversal methods, 80 to 90 deg (300 s)\n",
              "Heading rms error (deg) after 300 s; `failed` counts runs whose phase ended `failed`.\n",
              "| latitude | polar | conventional | transversal |", "|---|---|---|---|"]
    for lat in mlats:
        cells = []
        for m in ("polar", "conventional", "transversal"):
            s = summarize(ms[(m, lat)])
            cells.append(f"{fmt(s['rms'][2])}" + (f" ({s['failed']} failed)" if s["failed"] else ""))
        lines.append(f"| {lat} | " + " | ".join(cells) + " |")
    lines += ["\nThe conventional method carries omega_en,U = v_E tan L / R_N in its mechanisation and error "
              "model; at exactly 90 deg tan L overflows and the engine reports `failed` (reason: transport rate "
              "overflowed). Below that, with an OCTANS heading every 0.1 s, the tan L coupling of the sway "
              "velocity is still observable and the damage is small; it grows as the latitude approaches 90.\n"]
    if plot(DOCS / "accuracy_methods.png", lambda ax: _plot_methods(ax, ms, mlats)):
        lines.append("![methods](accuracy_methods.png)\n")

    # self alignment
    slats = [45.0, 70.0, 80.0, 85.0, 88.0, 89.0]
    sa = self_alignment(max(3, n // 4), slats)
    lines += ["## Self-alignment without OCTANS (600 s, sway-aware velocity model)\n",
              "| latitude | heading rms err (deg) | heading max | reported sigma | bound eps_E/(w cos L) + nabla_E tan L/g |",
              "|---|---|---|---|---|"]
    for lat in slats:
        s = summarize(sa[lat])
        b = math.degrees(heading_bound(math.radians(lat), 0.01 * DPH, 100 * UG))
        lines.append(f"| {lat} | {fmt(s['rms'][2])} | {fmt(s['abs_max'][2])} | {fmt(s['sigma_mean'][2])} | {fmt(b)} |")
    lines += ["\nThe bound uses the full per-axis bias magnitude; the east components that actually matter "
              "are a random projection of it, so most runs fall below it.\n"]
    if plot(DOCS / "accuracy_self.png", lambda ax: _plot_self(ax, sa, slats)):
        lines.append("![self-alignment](accuracy_self.png)\n")

    # motion models
    mm = motion_models(max(3, n // 4))
    lines += ["## The anchored vehicle still moves: velocity models compared\n",
              "`zero`: the paper's zero-velocity measurement (0.01 m/s); `sway`: the sway-aware "
              "zero-displacement model (the vehicle stays within its sway amplitude of the anchor); "
              "`reference`: the OCTANS surge/sway/heave speeds as the velocity reference.\n",
              "| case | model | heading rms (deg) | roll rms | pitch rms |", "|---|---|---|---|---|"]
    for (lat, use_ref, motion), rs in mm.items():
        s = summarize(rs)
        case = f"{lat} deg, {'with OCTANS' if use_ref else 'no OCTANS'}"
        if motion == "reference" and not use_ref:
            continue
        lines.append(f"| {case} | {motion} | {fmt(s['rms'][2])} | {fmt(s['rms'][0])} | {fmt(s['rms'][1])} |")
    lines.append("")

    # speed and memory
    sp = speed()
    ratio = f"{sp['pyins_s'] / sp['strapdown_s']:.1f}x" if sp["pyins_s"] else "n/a (python-ins not installed)"
    lines += ["## Speed and memory\n",
              f"- Engine, {sp['span_s'] / 60:.0f}-minute alignment, 200 Hz IMU + 10 Hz OCTANS fed in 1 s blocks, "
              f"one core (CPU time, best of {len(sp['engine_runs'])}): **{sp['engine_s']:.2f} s**, i.e. "
              f"**{sp['span_s'] / sp['engine_s']:.0f}x real time** (runs: "
              + ", ".join(f"{x:.2f}" for x in sp["engine_runs"]) + " s).",
              f"- Our batched strapdown alone on the same {int(sp['span_s'] * 200)} increments: {sp['strapdown_s']:.3f} s; "
              f"pyins (python-ins 1.0, numba) `compute_increments_from_imu` + `Integrator.integrate`: "
              f"{fmt(sp['pyins_s'], 3)} s; pyins / ours = {ratio}."]
    mem = memory()
    lines += ["- One hour of data streamed through the engine in a fresh process (after alignment it keeps "
              "filtering), every 10 minutes: Python heap (tracemalloc) " + ", ".join(f"{m:.2f}" for _, m, _ in mem)
              + " MB; resident set " + ", ".join(f"{r:.0f}" for _, _, r in mem) + " MB.\n"]
    lines.append(f"Benchmark wall time: {time.time() - t_start:.0f} s.\n")
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))


def _plot_convergence(ax, runs):
    for r in runs:
        t = np.array(r.times_s)
        e = np.array([x[2] if x else np.nan for x in r.errors_deg])
        ax.plot(t, np.abs(e), color="C0", alpha=0.4, lw=0.8)
    sig = np.array([[x[2] if x else np.nan for x in r.sigmas_deg] for r in runs])
    known = ~np.all(np.isnan(sig), axis=0)
    ax.plot(np.asarray(runs[0].times_s)[known], 3 * np.nanmean(sig[:, known], axis=0), "k--",
            label="3 sigma (mean reported)")
    ax.set_yscale("log")
    ax.set_xlabel("time since start (s)")
    ax.set_ylabel("|heading error| (deg)")
    ax.set_title("S85: heading error of every run (coarse until 120 s, then fine)")
    ax.legend()


def _plot_methods(ax, ms, lats):
    x = np.arange(len(lats))
    for i, m in enumerate(("polar", "conventional", "transversal")):
        y = [summarize(ms[(m, lat)])["rms"][2] for lat in lats]
        y = [v if np.isfinite(v) else np.nan for v in y]
        ax.plot(x, y, "o-", label=m)
        for xi, lat in zip(x, lats):
            if summarize(ms[(m, lat)])["failed"]:
                ax.annotate("failed", (xi, 0.05), color=f"C{i}", ha="center")
    ax.set_xticks(x, [str(v) for v in lats])
    ax.set_xlabel("latitude (deg)")
    ax.set_ylabel("heading rms error after 300 s (deg)")
    ax.set_title("Polar vs conventional vs transversal")
    ax.legend()


def _plot_self(ax, sa, lats):
    rms = [summarize(sa[lat])["rms"][2] for lat in lats]
    bound = [math.degrees(heading_bound(math.radians(lat), 0.01 * DPH, 100 * UG)) for lat in lats]
    ax.semilogy(lats, rms, "o-", label="heading rms error (engine, no OCTANS)")
    ax.semilogy(lats, bound, "k--", label="bound eps/(w cos L) + nabla tan L / g")
    ax.set_xlabel("latitude (deg)")
    ax.set_ylabel("deg")
    ax.set_title("Self-alignment heading error vs latitude")
    ax.legend()


if __name__ == "__main__":
    main()

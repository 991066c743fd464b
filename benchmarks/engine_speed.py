"""CPU time of the alignment engine on a 10-minute S85 run fed in one-second blocks.

Run:  python3 benchmarks/engine_speed.py [--repeat N] [--seconds S] [--profile]
      python3 benchmarks/engine_speed.py --capture FILE.mcap [--repeat N]

The simulated data is made first, outside the timing; then the whole run (reference samples and
IMU blocks through the streaming API, every filter step) is timed with time.process_time, best of
N (the machine is shared: the best run is the one least disturbed). Prints the CPU seconds and
the real-time factor (seconds of data per CPU second). --profile prints the cProfile hot spots of
one more run. --digest FILE writes the run's final state (attitude, sigma, biases, covariance,
counters) as JSON, to compare two trees' results.

--capture FILE times the engine inside ``polar-gateway replay FILE --speed max`` instead (the
block replay: AlignmentEngine.add_block with blocks of ~5000 records): the CPU seconds spent in
the engine's entry points, best of N, beside the replay's wall time. The engine runs in this
process for it (the replay may otherwise fork it onto a second core, out of the count).
Make a capture with ``python3 -m gateway simulate --out FILE.mcap --duration 600 --seed 3``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from align.engine import AlignmentEngine  # noqa: E402
from align.evaluation import EPOCH_NS, _feed_reference, make_config  # noqa: E402
from align.simulator import Scenario, Simulator  # noqa: E402


def make_blocks(sc, seed, seconds):
    sim = Simulator(sc, seed)
    blocks = []
    for b in range(seconds):
        ref = sim.reference(b, b + 1)
        imu = sim.imu(b, b + 1)
        blocks.append((ref, EPOCH_NS + np.rint(imu.t * 1e9).astype(np.int64), imu.dtheta_s, imu.dv_s))
    return blocks


def run(sc, blocks):
    eng = AlignmentEngine(make_config(sc))
    for ref, t, th, dv in blocks:
        _feed_reference(eng, ref, False, 0.0)
        eng.add_imu_batch(t, th, dv)
    return eng


ENTRY_POINTS = ("add_block", "add_imu", "add_imu_batch", "add_reference", "state", "flush",
                "resolve_states", "restart")


def time_replay(capture, repeat):
    """(engine CPU seconds, replay wall seconds) of each of `repeat` block replays of a capture."""
    from gateway import replay_blocks
    from gateway.replay import replay
    if hasattr(replay_blocks.BlockReplay, "_engine_apart"):
        replay_blocks.BlockReplay._engine_apart = lambda self: False       # the engine here
    spent = {"cpu": 0.0, "depth": 0}

    def timed(method):
        def wrapper(self, *args, **kwargs):
            if spent["depth"]:                      # an entry point called by another one
                return method(self, *args, **kwargs)
            spent["depth"] += 1
            t0 = time.process_time()
            try:
                return method(self, *args, **kwargs)
            finally:
                spent["cpu"] += time.process_time() - t0
                spent["depth"] -= 1
        return wrapper

    saved = {name: getattr(AlignmentEngine, name) for name in ENTRY_POINTS}
    for name, method in saved.items():
        setattr(AlignmentEngine, name, timed(method))
    runs = []
    try:
        for _ in range(repeat):
            spent["cpu"] = 0.0
            w0 = time.perf_counter()
            replay(str(capture), speed=None)
            runs.append((spent["cpu"], time.perf_counter() - w0))
    finally:
        for name, method in saved.items():
            setattr(AlignmentEngine, name, method)
    return runs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed runs, the best is reported (default 3)")
    ap.add_argument("--seconds", type=int, default=600, help="seconds of data (default 600)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--profile", action="store_true", help="also print the cProfile hot spots")
    ap.add_argument("--digest", metavar="FILE", help="write the final state as JSON")
    ap.add_argument("--capture", metavar="FILE", help="time the engine in a block replay of this capture")
    args = ap.parse_args(argv)
    if args.capture:
        runs = time_replay(args.capture, args.repeat)
        best = min(runs)
        print(f"engine in replay --speed max of {args.capture} (best of {args.repeat})")
        print(f"engine_cpu_s {best[0]:.3f} ({' '.join(f'{c:.3f}' for c, _ in runs)})")
        print(f"replay_wall_s {min(w for _, w in runs):.3f} (engine in-process)")
        return
    sc = Scenario()
    blocks = make_blocks(sc, args.seed, args.seconds)
    times = []
    for _ in range(args.repeat):
        t0 = time.process_time()
        eng = run(sc, blocks)
        times.append(time.process_time() - t0)
    best = min(times)
    st = eng.state()
    print(f"engine: {args.seconds} s of S85 data (seed {args.seed}, 1-s blocks), phase {st.phase}")
    print(f"cpu_s {best:.3f} (best of {args.repeat}: {' '.join(f'{t:.3f}' for t in times)})")
    print(f"real_time_factor {args.seconds / best:.0f}x")
    if args.digest:
        d = st.to_dict()
        d["P"] = eng.fine.p.tolist() if eng.fine is not None else None
        d["fine_counters"] = dict(eng.fine.counters) if eng.fine is not None else None
        d["counters"] = dict(eng.counters)
        Path(args.digest).write_text(json.dumps(d, indent=1))
    if args.profile:
        import cProfile
        import pstats
        pr = cProfile.Profile()
        pr.enable()
        run(sc, blocks)
        pr.disable()
        pstats.Stats(pr).sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()

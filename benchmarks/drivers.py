"""Driver throughput: frames per second per driver, beside pynmea2 and cantools on the same bytes.

Run: python3 benchmarks/drivers.py [--scale 0.2]
- STIM300: 1 M datagrams 0x93 decoded from one buffer (vectorised ``feed_arrays``), and the
  streaming ``feed`` path that builds ImuSample objects.
- NMEA: HDT-family sentences (HEHDT, GPHDT, GNHDT, HEROT) in 4096-byte reads through our
  streaming path (framer + parser + cycle assembly into AttitudeSample objects) and our
  vectorised bulk path (``feed_arrays``: same checks and counters, column arrays); and OCTANS
  cycles (``encode_cycle`` "octans_std1": HEHDT PHTRO PHLIN PHSPD PHINF, about 125 bytes) one
  read per cycle, as the simulator writes them and a replay feeds them (also with an idle
  ``flush()`` after each read). Both against
  ``pynmea2.parse(check=True)`` on the same sentences (already split into strings for it).
  And the replay's per-read loop over 6000 such reads (a flush before each, samples paired
  with their reads) against ``feed_reads`` on the same reads, in us per read.
- CAN: our assembler (cantools decode + sample assembly) against cantools' own
  ``Database.decode_message`` on the same frames.
Best of 3 runs each (5 for NMEA), process CPU time (the machine is shared: CPU time moves less
than wall time under other people's load). Numbers depend on the machine; record them with the
command in docs/drivers.md.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from drivers.imu_can import ImuCanEncoder, ImuCanParser  # noqa: E402
from drivers.kvh1750 import Kvh1750Encoder, Kvh1750Parser  # noqa: E402
from drivers.octans_nmea import OctansNmeaParser, encode_cycle, sentence  # noqa: E402
from drivers.octans_stdbin import OctansStdbinParser  # noqa: E402
from drivers.samples import AttitudeSample  # noqa: E402
from drivers.stim300 import Stim300Encoder, Stim300Parser  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data")


def best(fn, repeat=3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return min(times)


def row(name: str, frames: int, seconds: float, note: str = "") -> float:
    rate = frames / seconds
    print(f"{name:<44} {frames:>9d} {rate:>14,.0f} /s  {note}")
    return rate


def bench_stim300(n: int) -> None:
    rng = np.random.default_rng(0)
    enc = Stim300Encoder(datagram=0x93)
    data = enc.encode_batch(rng.normal(0, 1e-4, (n, 3)), rng.normal(0, 1e-3, (n, 3)))

    def bulk():
        out = Stim300Parser(datagram=0x93).feed_arrays(data)
        assert len(out["counter"]) == n

    row("stim300 0x93 vectorised feed_arrays", n, best(bulk), "target >= 1,000,000/s")
    m = min(n, 50_000)
    part = data[:m * 38]

    def stream():
        p = Stim300Parser(datagram=0x93)
        k = 0
        for i in range(0, len(part), 4096):
            k += len(p.feed(part[i:i + 4096]))
        assert k == m

    row("stim300 0x93 streaming feed (ImuSample)", m, best(stream))


def bench_kvh(n: int) -> None:
    enc = Kvh1750Encoder()
    data = b"".join(enc.encode((1e-5, 2e-5, 3e-5), (0.001, 0.002, 0.0098), i) for i in range(n))

    def run():
        p = Kvh1750Parser()
        k = sum(len(p.feed(data[i:i + 4096])) for i in range(0, len(data), 4096))
        assert k == n

    row("kvh1750 streaming feed", n, best(run))


def bench_nmea(n: int) -> None:
    # pynmea2 1.19.0 knows HDT and ROT but not THS, so THS is left out of the comparison.
    bodies = ["HEHDT,{:.3f},T", "GPHDT,{:.2f},T", "HEROT,{:.1f},A", "GNHDT,{:.2f},T"]
    lines = [sentence(bodies[i % 4].format((i * 0.37) % 360)) for i in range(n)]
    data = b"".join(lines)
    text = [ln.decode().strip() for ln in lines]

    def ours():
        p = OctansNmeaParser(cycle_leader="HDT")
        for i in range(0, len(data), 4096):
            p.feed(data[i:i + 4096])
        p.flush()
        assert p.counters["frames"] == n

    r_stream = row("octans-nmea feed: framing+parse+cycles", n, best(ours, 5),
                   "4096-byte reads, AttitudeSample objects")

    def bulk():
        p = OctansNmeaParser()
        cols = p.feed_arrays(data)
        assert len(cols["sentence"]) == n

    r_bulk = row("octans-nmea feed_arrays: vectorised bulk", n, best(bulk, 5), "column arrays")
    try:
        import pynmea2
    except ImportError:
        print("pynmea2 not installed: pip install pynmea2")
        return

    def theirs(lines_text):
        def run():
            for t in lines_text:
                pynmea2.parse(t, check=True)
        return run

    r_ref = row("pynmea2.parse(check=True), same lines", n, best(theirs(text), 5))
    print(f"{'':<44} streaming / pynmea2 = {r_stream / r_ref:.2f}x (target >= 5x); "
          f"bulk / pynmea2 = {r_bulk / r_ref:.1f}x")

    # One read per OCTANS cycle, as gateway.simulate writes a capture and the replay feeds it:
    # the parser sees whole cycles of 5 sentences, never the 4096-byte reads above.
    reads = []
    for i in range(max(n // 8, 10)):
        t = i / 10
        reads.append(encode_cycle(AttitudeSample(
            roll_deg=3.0 * np.sin(0.7 * t), pitch_deg=1.5 * np.sin(0.4 * t + 1.0),
            heading_true_deg=(40.0 + 5.0 * np.sin(0.05 * t)) % 360,
            surge_speed_mps=0.2 * np.sin(0.3 * t), sway_speed_mps=0.1 * np.cos(0.3 * t),
            heave_speed_mps=0.3 * np.sin(0.9 * t)), "octans_std1"))
    cycle_text = [ln for r in reads for ln in r.decode().split("\r\n") if ln]
    k = len(cycle_text)

    def per_cycle():
        p = OctansNmeaParser()
        got = sum(len(p.feed(r)) for r in reads) + len(p.flush())
        assert got == len(reads) and p.counters["frames"] == k

    t_cycle = best(per_cycle, 5)
    r_cycle = row("octans-nmea feed: one read per cycle", k, t_cycle,
                  f"{sum(map(len, reads)) / len(reads):.0f}-byte reads of 5 sentences: "
                  f"{t_cycle / len(reads) * 1e6:.1f} us/read, {t_cycle / k * 1e6:.2f} us/sentence")

    def per_cycle_flush():            # the replay's idle flush after each read
        p = OctansNmeaParser()
        got = sum(len(p.feed(r)) + len(p.flush()) for r in reads)
        assert got == len(reads) and p.counters["frames"] == k

    t_flush = best(per_cycle_flush, 5)
    row("octans-nmea feed + flush: one read per cycle", k, t_flush,
        f"{t_flush / len(reads) * 1e6:.1f} us/read (an idle flush after each read)")
    t_ref = best(theirs(cycle_text), 5)
    r_cref = row("pynmea2.parse(check=True), same sentences", k, t_ref,
                 f"{t_ref / k * 1e6:.2f} us/sentence (PH* only split, not converted)")
    print(f"{'':<44} per-cycle reads / pynmea2 = {r_cycle / r_cref:.2f}x")


def octans_reads(n: int) -> list[bytes]:
    """n OCTANS cycles (octans_std1, ~124 bytes), one read each, as gateway.simulate writes them."""
    reads = []
    for i in range(n):
        t = i / 10
        reads.append(encode_cycle(AttitudeSample(
            roll_deg=3.0 * np.sin(0.7 * t), pitch_deg=1.5 * np.sin(0.4 * t + 1.0),
            heading_true_deg=(40.0 + 5.0 * np.sin(0.05 * t)) % 360,
            surge_speed_mps=0.2 * np.sin(0.3 * t), sway_speed_mps=0.1 * np.cos(0.3 * t),
            heave_speed_mps=0.3 * np.sin(0.9 * t)), "octans_std1"))
    return reads


def bench_feed_reads(n: int) -> None:
    """The replay's loop over a device's reads (a flush before each read, each sample paired
    with its read: gateway/pipeline.py DeviceRunner.on_data) against ``feed_reads`` on the
    same reads (6000: a 10-minute capture at 10 Hz)."""
    reads = octans_reads(n)
    data = b"".join(reads)
    ends = np.cumsum([len(r) for r in reads])
    flush_before = [True] * n

    def per_read():
        p = OctansNmeaParser()
        out, at = [], []
        for i, r in enumerate(reads):
            got = p.flush()
            out += got
            at += [i - 1] * len(got)
            got = p.feed(r)
            out += got
            at += [i] * len(got)
        assert len(out) == n - 1

    def bulk():
        samples, at, _ = OctansNmeaParser().feed_reads(data, ends, flush_before)
        assert len(samples) == n - 1 and at[-1] == n - 2

    t_loop = best(per_read, 5)
    row("octans-nmea per-read loop, flush + feed", n, t_loop,
        f"reads: {t_loop / n * 1e6:.2f} us/read (one cycle a read, flush before each)")
    t_bulk = best(bulk, 5)
    row("octans-nmea feed_reads, one cycle a read, flush before each", n, t_bulk,
        f"reads: {t_bulk / n * 1e6:.2f} us/read (the same reads)")
    print(f"{'':<44} feed_reads / loop = {t_loop / t_bulk:.2f}x faster per read (target >= 3x)")


def bench_stdbin(repeat: int) -> None:
    with open(os.path.join(DATA, "ixblue-stdbin", "log_STDBIN_V3.log"), "rb") as f:
        data = f.read() * repeat

    def run():
        p = OctansStdbinParser()
        k = sum(len(p.feed(data[i:i + 8192])) for i in range(0, len(data), 8192))
        assert k == 17 * repeat

    row("octans-stdbin V3 capture (17 frames x repeat)", 17 * repeat, best(run))


def bench_can(n: int) -> None:
    for variant in ("classic", "fd"):
        enc = ImuCanEncoder(variant=variant)
        msgs = [m for i in range(n) for m in enc.encode((1e-6, 2e-6, 3e-6), (0, 0, 0.05), i)]
        db = enc._p.db

        def ours():
            p = ImuCanParser(variant=variant)
            assert len(p.feed_messages(msgs)) == n

        def theirs():
            decode = db.decode_message
            for arb, data, _ in msgs:
                decode(arb, data)

        r_ours = row(f"imu-can {variant} (decode+assemble), frames", len(msgs), best(ours),
                     f"{n} samples")
        r_ref = row(f"cantools decode_message {variant}, frames", len(msgs), best(theirs))
        print(f"{'':<44} ours / cantools = {r_ours / r_ref:.2f}x")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the default sizes")
    args = ap.parse_args()
    s = args.scale
    print(f"{'driver / path':<44} {'frames':>9} {'rate':>17}")
    bench_stim300(int(1_000_000 * s))
    bench_kvh(int(50_000 * s))
    bench_nmea(int(50_000 * s))
    bench_feed_reads(max(int(6000 * s), 10))
    bench_stdbin(max(1, int(200 * s)))
    bench_can(int(20_000 * s))
    return 0


if __name__ == "__main__":
    sys.exit(main())

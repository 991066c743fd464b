"""Reading a capture's raw records: `Capture.records()` against `Capture.record_arrays()`.

For each capture: the complete file (mcap's indexed reader for records()), a copy without its
summary (every chunk, but truncated: the streaming path of both), and a copy cut at 2/3 of its
bytes (a crash: the chunks before the cut). Each reader is timed in this process,
after import and one warm-up run, as the best of --repeat runs; records() is consumed to the
end (list()). Prints records/s and ms; checks once that both give the same records.

Run: `python3 benchmarks/capture_read.py [CAPTURE ...] [--repeat 5]`. Without a capture it
simulates the one docs/capture.md reports: `simulate --duration 600 --seed 3` (126 000 records).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gateway.capture import pack_can, read_capture  # noqa: E402


def best(fn, repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def same(capture) -> bool:
    records = list(capture.records())
    arrays = capture.record_arrays()
    if len(records) != len(arrays) or arrays.truncated != capture.truncated:
        return False
    payloads = [r.payload if r.kind == "serial" else pack_can(r.payload) for r in records]
    return (arrays.data == b"".join(payloads)
            and arrays.log_time_ns.tolist() == [r.log_time_ns for r in records]
            and [arrays.devices[d] for d in arrays.device.tolist()] == [r.device for r in records])


def bench(path: Path, label: str, repeat: int) -> None:
    capture = read_capture(path)
    n = len(capture.record_arrays())
    slow = best(lambda: list(capture.records()), repeat)
    fast = best(capture.record_arrays, repeat)
    print(f"{label:<40} {n:>8d} records   records() {slow * 1e3:8.1f} ms {n / slow:>12,.0f} /s"
          f"   record_arrays() {fast * 1e3:6.1f} ms {n / fast:>12,.0f} /s   x{slow / fast:.0f}"
          f"   same: {same(capture)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("captures", nargs="*", type=Path)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        captures = args.captures
        if not captures:
            from gateway.simulate import simulate
            captures = [Path(tmp) / "s600.mcap"]
            simulate(str(captures[0]), duration_s=600.0, seed=3)
        for path in captures:
            data = path.read_bytes()
            bench(path, f"{path.name} ({len(data) / 1e6:.1f} MB)", args.repeat)
            # Footer: opcode, length, summary_start (u64), summary_offset_start, crc; magic.
            summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
            for label, size in (("  without its summary", summary_start),
                                ("  cut at 2/3", len(data) * 2 // 3)):
                if 0 < size < len(data):
                    cut = Path(tmp) / f"cut_{path.name}"
                    cut.write_bytes(data[:size])
                    bench(cut, f"{label} (truncated={read_capture(cut).truncated})", args.repeat)


if __name__ == "__main__":
    main()

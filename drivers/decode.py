"""`polar-gateway decode --driver NAME FILE|-`: raw bytes through one driver, samples as JSON lines.

Contract (../shared/spec/interfaces.md, "Command line"): one JSON object per sample per line
(null for missing values, NaN never printed), then one summary line with the driver's counters.
Exit 0 on any input bytes, garbage included; 2 on a usage error, with one line naming the bad
argument and no traceback. For ``imu-can``, FILE is a CAN log python-can reads (candump ``.log``,
``.asc``, ``.blf``), or else a stream of ``polar.raw.can`` records.
"""
from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import os
import sys

from . import registry
from .samples import AttitudeSample

CHUNK = 1 << 16
CAN_LOG_SUFFIXES = (".log", ".asc", ".blf")


class UsageError(Exception):
    """A bad command-line argument; the message names it."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):   # argparse would print usage + exit; we want one line
        raise UsageError(message)


def _argparser() -> _Parser:
    p = _Parser(prog="polar-gateway decode",
                description="Decode a raw byte file (or - for stdin) with one driver.")
    p.add_argument("--driver", required=True, help=", ".join(registry.DRIVERS))
    p.add_argument("file", metavar="FILE", help="raw byte file, a CAN log for imu-can, or -")
    p.add_argument("--rate-hz", type=float, help="nominal sample rate")
    p.add_argument("--output", choices=("increment", "rate"), help="stim300/kvh1750 output")
    p.add_argument("--accel-range-g", type=int, choices=(5, 10, 30, 80), help="stim300")
    p.add_argument("--datagram", help="stim300 datagram id, e.g. 0x93")
    p.add_argument("--product", choices=("octans", "phins"), help="octans-nmea PHINF table")
    p.add_argument("--cycle-leader", help="octans-nmea sentence that starts a cycle, e.g. HDT")
    p.add_argument("--variant", choices=("classic", "fd"), help="imu-can shipped DBC")
    p.add_argument("--dbc", help="imu-can DBC file")
    return p


def _config(args) -> dict:
    cfg = {}
    for key in ("rate_hz", "output", "accel_range_g", "datagram", "product", "cycle_leader",
                "variant", "dbc"):
        value = getattr(args, key)
        if value is not None:
            cfg[key] = value
    return cfg


def _clean(value):
    """JSON-safe: tuples to lists, non-finite floats to None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, bytes):
        return value.hex()
    return value


def sample_to_json(sample) -> str:
    """One sample as a JSON line (with "type": "imu" or "attitude")."""
    record = {"type": "attitude" if isinstance(sample, AttitudeSample) else "imu"}
    record.update({f.name: getattr(sample, f.name) for f in dataclasses.fields(sample)})
    return json.dumps(_clean(record), allow_nan=False)


def _emit(samples, out) -> None:
    for s in samples:
        out.write(sample_to_json(s) + "\n")


def _decode_bytes(parser, stream, out) -> None:
    while True:
        chunk = stream.read(CHUNK)
        if not chunk:
            break
        _emit(parser.feed(chunk), out)
    _emit(parser.flush(), out)


def _decode_can_log(parser, path: str, out) -> None:
    import can
    if path.endswith(".log") or path == "-":
        # Line by line, so that one malformed line costs one count, not the rest of the file.
        text = sys.stdin if path == "-" else open(path, encoding="latin-1", errors="replace")
        with text:
            for line in text:
                if not line.strip():
                    continue
                try:
                    msgs = list(can.io.CanutilsLogReader(io.StringIO(line)))
                except Exception:
                    msgs = []
                if not msgs:
                    parser.counters["framing_errors"] += 1
                    parser.counters.setdefault("bad_log_lines", 0)
                    parser.counters["bad_log_lines"] += 1
                    continue
                _emit(parser.feed_messages(msgs), out)
    else:
        parser.counters.setdefault("bad_log_lines", 0)
        try:
            reader = iter(can.LogReader(path))
            while True:
                try:
                    msg = next(reader)
                except StopIteration:
                    break
                _emit(parser.feed_message(msg), out)
        except Exception:   # a damaged .asc/.blf: keep what was read, count the failure
            parser.counters["bad_log_lines"] += 1
    _emit(parser.flush(), out)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    out = sys.stdout
    try:
        try:
            args = _argparser().parse_args(argv)
        except SystemExit as exc:   # --help
            return int(exc.code or 0)
        if args.driver not in registry.DRIVERS:
            raise UsageError(f"--driver: unknown driver {args.driver!r} "
                             f"(known: {', '.join(registry.DRIVERS)})")
        try:
            parser = registry.create(args.driver, _config(args))
        except (ValueError, TypeError, OSError) as exc:
            raise UsageError(f"bad driver option: {exc}") from None
        if args.file != "-" and not os.path.isfile(args.file):
            raise UsageError(f"FILE: no such file: {args.file}")
    except UsageError as exc:
        print(f"polar-gateway decode: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    is_can = registry.DRIVERS[args.driver].input == "can"
    if is_can and (args.file == "-" or args.file.endswith(CAN_LOG_SUFFIXES)):
        _decode_can_log(parser, args.file, out)
    elif args.file == "-":
        _decode_bytes(parser, sys.stdin.buffer, out)
    else:
        with open(args.file, "rb") as stream:
            _decode_bytes(parser, stream, out)
    out.write(json.dumps({"type": "summary", "driver": args.driver,
                          "counters": parser.counters}) + "\n")
    out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())

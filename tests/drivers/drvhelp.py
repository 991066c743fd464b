"""Shared helpers for the driver tests: vector paths, chunked feeding."""
from __future__ import annotations

from pathlib import Path

DATA = Path(__file__).resolve().parent.parent / "data"


def read(relpath: str) -> bytes:
    return (DATA / relpath).read_bytes()


def feed_chunks(parser, data: bytes, cuts) -> list:
    """Feed ``data`` split at the sorted positions ``cuts``, then flush."""
    out, prev = [], 0
    for cut in sorted(set(cuts)) + [len(data)]:
        out += parser.feed(data[prev:cut])
        prev = cut
    out += parser.flush()
    return out

"""`polar-gateway replay`: captured bytes through the same drivers, timesync and engine."""
from __future__ import annotations

import sys


def main(args) -> int:
    print("polar-gateway: replay: not implemented yet", file=sys.stderr)
    return 1

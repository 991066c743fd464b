"""`polar-gateway demo`: emulated devices on ptys, the whole pipeline, live progress."""
from __future__ import annotations

import sys


def main(args) -> int:
    print("polar-gateway: demo: not implemented yet (needs drivers.emulators)", file=sys.stderr)
    return 1

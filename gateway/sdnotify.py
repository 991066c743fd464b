"""systemd notifications (READY, STATUS, WATCHDOG, STOPPING) without a dependency.

sd_notify(3): one datagram on the AF_UNIX socket named by NOTIFY_SOCKET ("@name" is an abstract
socket). Without NOTIFY_SOCKET every call is a no-op that returns False, so the service runs the
same outside systemd. The watchdog interval is half of WATCHDOG_USEC, as sd_watchdog_enabled(3)
recommends, and only for the process WATCHDOG_PID names (when set).
"""
from __future__ import annotations

import os
import socket


def sd_notify(state: str) -> bool:
    """Send one notification, e.g. "READY=1" or "STATUS=aligning\\nREADY=1"."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr[0] == "@":
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(state.encode())
    except OSError:
        return False   # systemd gone or socket wrong: the service must keep running
    return True


def watchdog_interval_s() -> float | None:
    """Seconds between WATCHDOG=1 pings, or None when no watchdog is asked for."""
    usec, pid = os.environ.get("WATCHDOG_USEC"), os.environ.get("WATCHDOG_PID")
    if not usec or not usec.isdigit() or int(usec) == 0:
        return None
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    return int(usec) / 2e6

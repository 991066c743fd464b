"""Shared fixtures: free loopback ports, real pty pairs, real Zenoh client sessions."""
import os
import socket
import tty

import pytest
import zenoh

from gateway.zenoh_io import client_config


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (bind 0, read, close)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def port():
    return free_port()


@pytest.fixture
def client():
    """Open a consumer session to tcp/127.0.0.1:<port>; every session is closed at teardown."""
    sessions = []

    def open_client(port):
        s = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
        sessions.append(s)
        return s

    yield open_client
    for s in sessions:
        s.close()


@pytest.fixture
def pty_pair():
    """A raw pseudo-terminal: (master fd, slave path). The test may close the master itself."""
    master, slave = os.openpty()
    tty.setraw(slave)
    fds = {"master": master}
    yield fds, os.ttyname(slave)
    for fd in (fds["master"], slave):
        try:
            os.close(fd)
        except OSError:
            pass

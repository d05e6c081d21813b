"""Small network helpers shared by the benchmarks and the tests: a free TCP port to listen on."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np

_GIVEN: set[int] = set()  # ports this process handed out: two callers never get the same one


def free_port() -> int:
    """A free TCP port, chosen below the kernel's ephemeral range.

    A port found by binding port 0 comes from the range the kernel also gives outgoing
    connections, so between choosing it and a service listening on it, any client (a Zenoh
    session connecting out) may take it as its local port.  Ports below the range are never
    given out that way.
    """
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 0
    rng = np.random.default_rng()
    for _ in range(200 if low > 12_000 else 0):
        port = int(rng.integers(10_000, low))
        if port in _GIVEN:
            continue
        with socket.socket() as s:
            try:
                s.bind(("", port))
            except OSError:
                continue
        _GIVEN.add(port)
        return port
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

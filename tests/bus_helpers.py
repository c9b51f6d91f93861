"""Helpers shared by the bus tests (imported as a plain module from tests/)."""
from __future__ import annotations

import time

import can


def recv_all(bus: can.BusABC, n: int, timeout: float = 5.0) -> list[can.Message]:
    """Up to ``n`` frames, waiting at most ``timeout`` seconds in all."""
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None:
            got.append(msg)
    return got

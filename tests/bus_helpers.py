"""Helpers shared by the bus tests (imported as a plain module from tests/)."""
from __future__ import annotations

import os
import select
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


def pty_command(fd: int, text: str, timeout: float = 2.0) -> bytes:
    """Write one slcan command (CR-terminated) to a pty and read its reply (up to CR or BEL)."""
    os.write(fd, text.encode() + b"\r")
    out = b""
    deadline = time.monotonic() + timeout
    while not out.endswith((b"\r", b"\a")) and time.monotonic() < deadline:
        if select.select([fd], [], [], 0.05)[0]:
            out += os.read(fd, 100)
    return out

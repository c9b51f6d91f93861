"""The socketcand hub's resource policy and default address (protocol/socketcand_hub.py), in
one place, importable without python-can (`hil bus --help` shows them).

* **Per client**: its pending output (frames *and* replies) is bounded by
  ``max_queue_bytes``. A frame that does not fit is dropped for that client and
  counted; a reply that does not fit means the client does not read at all, and it
  is disconnected. A client whose queue stays full for ``stall_timeout_s`` is
  disconnected (a CAN node that never empties its receive FIFO is off the bus).
* **All clients**: at most ``max_clients`` connections (more are refused with
  ``< error too many clients >``), and at most ``max_total_bytes`` of output queued
  in all; beyond that a client with ``BACKLOGGED`` bytes or more already queued gets
  no more frames, so the clients that read keep theirs.
* **Input**: each client may send at most ``max_rate`` frames/s (a token bucket of
  ``max_rate / 10`` frames, 100 ms at that rate: about what one classic CAN bus at
  1 Mbit/s carries). A faster client is *throttled*, not dropped: the hub stops
  reading its socket until the bucket refills, so TCP backpressure slows the sender
  and none of its frames are lost. And each turn of the loop serves at most
  ``COMMANDS_PER_TURN`` commands of one client, so one busy sender cannot hold the
  others' frames behind its own.
* **Accept failures** (e.g. out of file descriptors): the listener is paused for
  ``accept_backoff_s`` and the failure logged once per interval with a count.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536  # socketcand's default port
DEFAULT_CHANNEL = "vcan0"

COMMANDS_PER_TURN = 64
BACKLOGGED = 64 * 1024


@dataclass
class HubLimits:
    max_queue_bytes: int = 1 << 20
    max_clients: int = 256
    max_total_bytes: int = 16 << 20
    max_rate: float = 20_000.0  # frames/s a client may send; 0: no limit
    stall_timeout_s: float = 10.0
    accept_backoff_s: float = 1.0


class TokenBucket:
    """``rate`` tokens/s up to ``burst``; ``take()`` one, or False when empty."""

    __slots__ = ("rate", "burst", "tokens", "stamp")

    def __init__(self, rate: float, burst: float | None = None):
        self.rate = rate
        self.burst = burst if burst is not None else max(1.0, rate / 10.0)
        self.tokens = self.burst
        self.stamp = time.monotonic()

    def take(self, now: float) -> bool:
        if self.rate <= 0:
            return True
        if self.tokens < 1.0:
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now
            if self.tokens < 1.0:
                return False
        self.tokens -= 1.0
        return True

    def ready_at(self) -> float:
        """When one token will be there."""
        return self.stamp + max(0.0, 1.0 - self.tokens) / self.rate if self.rate > 0 else self.stamp


class RateLimitedLog:
    """One log line per ``interval_s`` per key, with how many were held back."""

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0):
        self.logger, self.interval_s = logger, interval_s
        self._next: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def warning(self, key: str, message: str, *args) -> None:
        now = time.monotonic()
        if now < self._next.get(key, 0.0):
            self._held[key] = self._held.get(key, 0) + 1
            return
        held = self._held.pop(key, 0)
        suffix = f" ({held} more like it in the last {self.interval_s:g} s)" if held else ""
        self.logger.warning(message + suffix, *args)
        self._next[key] = now + self.interval_s

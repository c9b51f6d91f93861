"""``LockstepBus``: an in-process python-can bus without per-frame copies.

python-can's ``virtual`` interface deep-copies every frame for every receiver (about
20 us per frame here), which was a quarter of a lockstep cycle. This bus hands the same
``can.Message`` object to every receiver on the channel instead. The contract that makes
that safe: a sender does not change a message after ``send()``, and receivers do not
change what they receive (python-can's readers, writers and notifiers do not).

It is a python-can plugin (entry point ``can.interface`` = ``hil-lockstep``), so code that
talks to it is plain python-can: ``can.Bus(interface="hil-lockstep", channel="x")``.
Everything else behaves as ``virtual``: reliable, ordered, no arbitration, a blocking
``recv(timeout)`` for threads, filters applied by ``BusABC.recv``.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable, Optional

import can
from can import BusABC, CanOperationError, Message

INTERFACE_NAME = "hil-lockstep"

_channels: dict[Any, list["LockstepBus"]] = {}
# Per channel, callables ``tap(msg, sender)`` that see every frame sent with the bus that
# sent it (a logger that must know each frame's direction); empty lists cost one test per send.
_taps: dict[Any, list[Callable[[Message, "LockstepBus"], None]]] = {}
_channels_lock = threading.Lock()


def add_tap(channel: Any, tap: Callable[[Message, "LockstepBus"], None]) -> None:
    """Call ``tap(msg, sender_bus)`` for every frame sent on ``channel`` from now on, in send order."""
    with _channels_lock:
        _taps.setdefault(channel, []).append(tap)


def remove_tap(channel: Any, tap: Callable[[Message, "LockstepBus"], None]) -> None:
    with _channels_lock:
        taps = _taps.get(channel, [])
        if tap in taps:
            taps.remove(tap)
        if not taps and channel not in _channels:
            _taps.pop(channel, None)


class LockstepBus(BusABC):
    """Zero-copy in-process bus; every instance on the same ``channel`` sees the others' frames."""

    def __init__(self, channel: Any = "lockstep-0", receive_own_messages: bool = False,
                 preserve_timestamps: bool = False, **kwargs: Any) -> None:
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)
        self.channel_id = channel
        self.channel_info = f"hil lockstep bus channel {channel}"
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self._queue: deque[Message] = deque()
        self._arrived = threading.Event()  # set by senders only while a recv blocks
        self._waiting = False
        self._open = True
        with _channels_lock:
            self._peers = _channels.setdefault(channel, [])
            self._peers.append(self)
            self._taps = _taps.setdefault(channel, [])

    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        if not self.preserve_timestamps:
            msg.timestamp = time.time()
        msg.channel = self.channel_id
        for peer in self._peers:
            if peer is self and not self.receive_own_messages:
                continue
            peer._queue.append(msg)
            if peer._waiting:
                peer._arrived.set()
        if self._taps:
            for tap in self._taps:
                tap(msg, self)

    def recv(self, timeout: Optional[float] = None) -> Optional[Message]:
        # The lockstep loop polls with a frame waiting and no filters set: hand it over
        # without BusABC.recv's clock reads and per-frame debug-log call; a poll of an
        # empty queue answers None at once, as BusABC.recv would.
        if self._open:
            if self._queue:
                if self._filters is None:
                    return self._queue.popleft()
            elif timeout is not None and timeout <= 0.0:
                return None  # the poll that ends a drain: nothing waits, nothing to filter
        return super().recv(timeout)

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[Message], bool]:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        queue = self._queue
        if queue:
            return queue.popleft(), False
        if timeout is not None and timeout <= 0.0:
            return None, False
        self._waiting = True
        try:
            deadline = None if timeout is None else time.monotonic() + timeout
            while not queue:
                self._arrived.clear()
                if queue:
                    break
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0.0:
                    return None, False
                self._arrived.wait(left)
        finally:
            self._waiting = False
        return queue.popleft(), False

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            with _channels_lock:
                self._peers.remove(self)
                if not self._peers:
                    del _channels[self.channel_id]
                    if not self._taps:
                        _taps.pop(self.channel_id, None)


def open_pair(channel: Any, **kwargs: Any) -> tuple[can.BusABC, can.BusABC]:
    """Two ends of one lockstep channel (rig side, supervisor side)."""
    return can.Bus(interface=INTERFACE_NAME, channel=channel, **kwargs), can.Bus(interface=INTERFACE_NAME, channel=channel, **kwargs)

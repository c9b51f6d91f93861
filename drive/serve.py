"""Real-time serving of emulated drives on a python-can bus.

- ``bus_sender(bus) -> send`` : a ``send`` callable for ``EmulatedDrive`` that
  writes to ``bus`` (``can.CanError`` is re-raised to the drive, which counts
  it in ``counters.tx_errors``).
- ``serve(bus, drives, *, stop_event=None, duration_s=None, advance_torque=True,
  poll_s=0.0005, clock=time.monotonic, lock=None) -> int`` : the loop, in the
  calling thread: receive each frame and pass it to every drive's
  ``on_message(msg, now_s)``, call ``tick(now_s)`` and (if ``advance_torque``)
  ``advance(dt_s)`` of every drive, until ``stop_event`` is set or
  ``duration_s`` elapsed.  Returns the number of frames received.  ``now_s``
  is ``clock()``.  If ``lock`` is given, it is held while the drives run (a
  rig that also calls ``advance``/``set_encoder`` from another thread uses the
  same lock).
- ``ServeThread(bus, drives, **serve_kwargs)`` : the same loop in a daemon
  thread; ``start()``, ``stop()`` (joins), usable as a context manager.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Optional, Sequence

import can


def bus_sender(bus: can.BusABC) -> Callable[[can.Message], None]:
    def send(msg: can.Message) -> None:
        bus.send(msg)
    return send


class _NoLock:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def serve(bus: can.BusABC, drives: Sequence, *, stop_event: Optional[threading.Event] = None,
          duration_s: Optional[float] = None, advance_torque: bool = True,
          poll_s: float = 0.0005, clock: Callable[[], float] = time.monotonic,
          lock=None) -> int:
    drives = list(drives)
    guard = lock if lock is not None else _NoLock()
    t_start = clock()
    last_s = t_start
    received = 0
    with guard:
        for d in drives:
            d.start(t_start)
    while True:
        if stop_event is not None and stop_event.is_set():
            break
        now_s = clock()
        if duration_s is not None and now_s - t_start >= duration_s:
            break
        msg = bus.recv(timeout=poll_s)
        now_s = clock()
        with guard:
            if msg is not None:
                received += 1
                for d in drives:
                    d.on_message(msg, now_s)
            for d in drives:
                d.tick(now_s)
            if advance_torque and now_s > last_s:
                dt_s = now_s - last_s
                for d in drives:
                    d.advance(dt_s)
        last_s = now_s
    return received


class ServeThread:
    """``serve()`` in a daemon thread."""

    def __init__(self, bus: can.BusABC, drives: Sequence, **serve_kwargs):
        self.stop_event = threading.Event()
        self.received = 0
        self._error: Optional[BaseException] = None

        def run():
            try:
                self.received = serve(bus, drives, stop_event=self.stop_event, **serve_kwargs)
            except BaseException as exc:  # reported by stop()
                self._error = exc

        self._thread = threading.Thread(target=run, name="drive-serve", daemon=True)

    def start(self) -> "ServeThread":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self.stop_event.set()
        self._thread.join(timeout_s)
        if self._error is not None:
            raise RuntimeError("drive serve loop failed") from self._error

    def __enter__(self) -> "ServeThread":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

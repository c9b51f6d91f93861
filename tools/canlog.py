"""A CAN log file written by python-can's writer for its extension, on one channel and one clock.

``CanLog(path, channel="can0", start_epoch_s=None)`` takes frames (``write(msg, t_s=None,
is_rx=None)``, thread-safe) and writes a copy of each with

- the log's ``channel`` (the name a viewer shows; the in-process bus has an internal name),
- ``is_rx`` from the point of view of the node that logs, when given,
- with ``t_s`` (a run clock in seconds): the timestamp ``start_epoch_s + t_s`` on integer
  microseconds, and at least 1 µs after the frame before, so frames sent within one instant of
  the run clock (the boot, one cycle) keep their send order on the time axis. Without ``t_s``
  the frame keeps its own timestamp.

Formats (by extension): ``.log`` (candump -L), ``.asc``, ``.blf``, ``.csv``, ``.mf4`` (needs
asammdf: ``pip install 'redundant-hil[mf4]'``), and whatever else ``can.Logger`` knows.
Nothing is lost on a failure: the file is flushed at least every ``flush_interval_s`` of wall
time and by :meth:`flush`; see docs/logs.md for what a killed process leaves.
"""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import can

DEFAULT_CHANNEL = "can0"
FORMATS = (".log", ".asc", ".blf", ".csv", ".mf4")
_CAN_FILE_BUFFER = 8 << 20         # bytes; > CAN traffic between two flushes
_BLF_UNIX_EPOCH_MIN = 631152000   # 1990-01-01: below this python-can's BLF code sees no date
_NUMBERED_CHANNELS = (".asc", ".blf", ".mf4")  # these keep the digits of the channel name (can0 -> 0)
_MAX_CHANNEL_NUMBER = 254                      # BLF: 16 bits, 1-based; MF4 BusChannel: 8 bits


class CanLogError(ValueError):
    """A log that cannot be written (unknown format, missing optional dependency)."""


def check_log_path(path: Path | str, channel: str | None = None) -> Path:
    """``path`` if python-can can write it there: a known extension, an existing folder, and
    a ``channel`` name without spaces whose number the format can hold.

    Raises :class:`CanLogError` (one line) otherwise; nothing is created."""
    path = Path(path)
    if channel is not None:
        check_channel(str(channel), path.suffix.lower())
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes[-1:] == [".gz"]:  # can.Logger compresses any text format
        suffixes.pop()
    if not suffixes or suffixes[-1] not in can.io.MESSAGE_WRITERS:
        raise CanLogError(f"{path}: unknown log format {path.suffix or '(no extension)'!r}; expected one of {', '.join(FORMATS)}")
    if path.suffix.lower() == ".mf4":
        _require_asammdf(path)
    if not path.parent.is_dir():
        raise CanLogError(f"{path}: folder {path.parent} does not exist")
    return path


def check_channel(channel: str, suffix: str = "") -> None:
    """Raise :class:`CanLogError` for a channel name a log of extension ``suffix`` cannot carry."""
    if not channel or any(c.isspace() for c in channel):
        raise CanLogError(f"channel {channel!r}: expected a name without spaces, e.g. can0")
    number = can.util.channel2int(channel)
    if suffix in _NUMBERED_CHANNELS and number is not None and number > _MAX_CHANNEL_NUMBER:
        raise CanLogError(f"channel {channel!r}: {suffix} stores the channel's number, at most {_MAX_CHANNEL_NUMBER}")


def _require_asammdf(path: Path) -> None:
    try:
        import asammdf  # noqa: F401  (python-can's MF4 writer needs it)
    except ImportError:
        raise CanLogError(f"{path}: .mf4 needs asammdf: pip install 'redundant-hil[mf4]' (or asammdf)") from None


class CanLog:
    """One CAN log file; see the module docstring."""

    def __init__(self, path: Path | str, channel: str = DEFAULT_CHANNEL, start_epoch_s: float | None = None,
                 flush_interval_s: float = 0.5) -> None:
        self.path = check_log_path(path, str(channel))
        self.channel = str(channel)
        self.start_epoch_s = start_epoch_s
        self.flush_interval_s = float(flush_interval_s)
        self.frames = 0
        self.closed = False
        self._origin_us = 0 if start_epoch_s is None else int(round(start_epoch_s * 1e6))
        self._last_us: int | None = None
        self._last_flush = time.monotonic()
        self._lock = threading.Lock()
        self._writer = _open_can_writer(self.path)
        self._blf_start_pending = isinstance(self._writer, can.BLFWriter)

    def write(self, msg: can.Message, t_s: float | None = None, is_rx: bool | None = None) -> None:
        """Log a copy of ``msg`` (see the module docstring); ``msg`` is not modified."""
        with self._lock:
            if self.closed:
                return
            if t_s is None:
                timestamp = msg.timestamp
            else:
                stamp_us = self._origin_us + int(round(t_s * 1e6))
                if self._last_us is not None and stamp_us <= self._last_us:
                    stamp_us = self._last_us + 1
                self._last_us = stamp_us
                timestamp = stamp_us / 1e6
            copy = _copy(msg, timestamp, self.channel, msg.is_rx if is_rx is None else is_rx)
            if self._blf_start_pending:
                self._blf_start_pending = False
                if timestamp < _BLF_UNIX_EPOCH_MIN:
                    # A run clock, not a Unix time: BLF's header cannot hold it (it stores a date)
                    # and python-can would make every timestamp relative to the first frame's
                    # millisecond.  Start at 0 so that run-clock timestamps read back unchanged.
                    self._writer.start_timestamp = 0.0
            self._writer.on_message_received(copy)
            self.frames += 1
            if time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._flush_locked()

    def flush(self) -> None:
        with self._lock:
            if not self.closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        _flush_can_writer(self._writer)
        self._last_flush = time.monotonic()

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.stop()


def _open_can_writer(path: Path) -> can.io.MessageWriter:
    """python-can's writer for the file's extension (as ``can.Logger(path)`` picks it).

    For the text formats and BLF the file is opened here with a buffer far larger than what
    arrives between two flushes, so that the OS only ever receives what a flush pushes: a killed
    process then leaves whole lines / whole BLF containers, never half a frame.  Other extensions
    (.mf4, .db, .gz ...) go through ``can.Logger`` unchanged.
    """
    suffix = path.suffix.lower()
    if suffix in (".log", ".asc", ".csv"):
        return can.io.MESSAGE_WRITERS[suffix](open(path, "w", encoding="utf-8", buffering=_CAN_FILE_BUFFER))
    if suffix == ".blf":
        return can.BLFWriter(open(path, "wb", buffering=_CAN_FILE_BUFFER))
    return can.Logger(path)


def _copy(msg: can.Message, timestamp: float, channel: str, is_rx: bool) -> can.Message:
    return can.Message(
        timestamp=float(timestamp),
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=channel,
        dlc=msg.dlc,
        data=msg.data,
        is_fd=msg.is_fd,
        is_rx=is_rx,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
        check=False,
    )


def _flush_can_writer(writer: can.io.MessageWriter) -> None:
    """Push a python-can writer's buffered frames to the OS without closing it.

    BLFWriter keeps frames in memory until a 128 KiB container is full, and writes the file
    header (with the start time every frame's timestamp is relative to) only in ``stop()``.  Here
    the pending container is written out and the header rewritten, which is what ``stop()`` does,
    so that a .blf file of a killed process reads back with correct timestamps up to the last flush.
    This uses BLFWriter's internal ``_flush``/``_write_header`` (python-can 4.4-4.6).
    """
    if isinstance(writer, can.BLFWriter):
        f = writer.file
        if f.closed:
            return
        writer._flush()
        if f.seekable():
            end = f.tell()
            f.seek(0)
            writer._write_header(end)
            f.seek(end)
        f.flush()
        return
    f = getattr(writer, "file", None)
    if f is not None and not f.closed:
        f.flush()


def epoch_now_s() -> float:
    """The wall clock on whole milliseconds (BLF's header keeps milliseconds)."""
    return math.floor(time.time() * 1000.0) / 1000.0

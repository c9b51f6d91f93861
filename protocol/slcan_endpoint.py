"""Expose any python-can bus as an slcan (Lawicel ASCII) device on a pseudo-terminal.

    endpoint = SlcanEndpoint(bus).start()
    client = can.Bus(interface="slcan", channel=endpoint.device_path, sleep_after_open=0)
    ...
    endpoint.stop()

The endpoint plays the USB-serial adapter: what a program writes to the pty
slave (``endpoint.device_path``) is parsed as slcan commands and frames go out
on ``bus``; frames received on ``bus`` are written back as slcan lines while
the channel is open.  Commands (each terminated by CR; replies: CR = ok,
BEL = error), matching python-can's can/interfaces/slcan.py:

    O / L / C        open / open listen-only / close the channel (O when open: ok)
    Sn  (n = 0..9)   bitrate 10k 20k 50k 100k 125k 250k 500k 750k 1M 83.3k (channel closed)
    sXXYY            BTR0/BTR1 bit timing (channel closed)
    Yn               CAN FD data bitrate (accepted, no effect)
    V / v / N        hardware+software version "Vhhss" / "vhhss" / serial number "Nxxxx"
    F                status flags "Fxx" (bit 3: frames were dropped since the last F)
    Z0 / Z1          timestamps off / on (4 hex digits, milliseconds modulo 60000)
    Mxxxxxxxx mxxxxxxxx  acceptance code / mask (accepted, no filtering)
    tIIILDD..  TIIIIIIIILDD..  standard / extended data frame  (reply z / Z)
    rIIIL      RIIIIIIIIL      standard / extended remote frame (reply z / Z)
    dIIIL.. DIIIIIIIIL.. bIIIL.. BIIIIIIIIL..  CAN FD frames, L = DLC code in hex

A remote or FD frame the bridged bus cannot carry (``carries_remote``, ``carries_fd``:
from the bus, or given) is answered with BEL and counted in ``bad_commands``.

Received frames go out in the same t/T/r/R/d/D/b/B format.  The bitrate is
recorded (``.bitrate``) but does not change the bridged bus.  The slave side
is put in raw mode (no echo, no CR/LF translation); the endpoint keeps it
open, so programs can open and close the device any number of times.
"""
from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty

import can
from can.util import CAN_FD_DLC, len2dlc

log = logging.getLogger(__name__)

OK = b"\r"
ERROR = b"\a"

BITRATES = {
    "0": 10_000, "1": 20_000, "2": 50_000, "3": 100_000, "4": 125_000,
    "5": 250_000, "6": 500_000, "7": 750_000, "8": 1_000_000, "9": 83_300,
}
_MAX_LINE = 200
_OVERRUN_FLAG = 0x08  # Lawicel status: data overrun


class SlcanError(ValueError):
    """An slcan command the endpoint rejects (answered with BEL)."""


def parse_frame(cmd: str) -> can.Message:
    """Parse an slcan transmit command (t/T/r/R/d/D/b/B) into a Message."""
    kind = cmd[0]
    extended = kind in "TRDB"
    id_len = 8 if extended else 3
    try:
        can_id = int(cmd[1:1 + id_len], 16)
        dlc_code = int(cmd[1 + id_len], 16 if kind in "dDbB" else 10)
    except (ValueError, IndexError):
        raise SlcanError(f"bad id or length in {cmd!r}") from None
    if len(cmd[1:1 + id_len]) != id_len:
        raise SlcanError(f"short id in {cmd!r}")
    if can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise SlcanError(f"id out of range in {cmd!r}")
    hex_data = cmd[2 + id_len:]
    if kind in "rR":
        if dlc_code > 8:
            raise SlcanError(f"dlc > 8 in {cmd!r}")
        return can.Message(arbitration_id=can_id, is_extended_id=extended,
                           is_remote_frame=True, dlc=dlc_code)
    if kind in "tT":
        if dlc_code > 8:
            raise SlcanError(f"dlc > 8 in {cmd!r}")
        length, fd = dlc_code, False
    else:
        if dlc_code > 15:
            raise SlcanError(f"bad FD dlc in {cmd!r}")
        length, fd = CAN_FD_DLC[dlc_code], True
    if len(hex_data) < 2 * length:
        raise SlcanError(f"{length} data bytes announced, {len(hex_data) // 2} given in {cmd!r}")
    try:
        data = bytes.fromhex(hex_data[:2 * length])
    except ValueError:
        raise SlcanError(f"bad hex data in {cmd!r}") from None
    return can.Message(arbitration_id=can_id, is_extended_id=extended, data=data,
                       is_fd=fd, bitrate_switch=kind in "bB")


def format_frame(msg: can.Message) -> str | None:
    """The slcan line (without CR) for a received Message; None for error frames."""
    if msg.is_error_frame:
        return None
    ext = msg.is_extended_id
    ident = f"{msg.arbitration_id & 0x1FFFFFFF:08X}" if ext else f"{msg.arbitration_id & 0x7FF:03X}"
    if msg.is_remote_frame:
        return f"{'R' if ext else 'r'}{ident}{min(msg.dlc, 8):d}"
    data = bytes(msg.data)
    if msg.is_fd:
        kind = ("B" if ext else "b") if msg.bitrate_switch else ("D" if ext else "d")
        code = len2dlc(len(data))
        return f"{kind}{ident}{code:X}{data[:CAN_FD_DLC[code]].hex().upper()}"
    data = data[:8]
    return f"{'T' if ext else 't'}{ident}{len(data):d}{data.hex().upper()}"


class SlcanEndpoint:
    """Bridge between a python-can ``bus`` and an slcan device on a new pty.

    The bus stays the caller's: ``stop()`` does not shut it down unless
    ``own_bus=True``.  ``link`` optionally creates a symlink (e.g.
    ``/tmp/ttyHIL0``) to the pty for a stable device name.
    """

    def __init__(self, bus: can.BusABC, *, version: str = "1013", serial_number: str = "HIL0",
                 link: str | None = None, own_bus: bool = False, fd: bool | None = None, remote: bool | None = None):
        if len(version) != 4 or not version.isdigit():
            raise ValueError("version must be 4 decimal digits (hardware hh, software ss)")
        self.bus = bus
        self.version = version
        self.serial_number = serial_number
        self.link = link
        self.own_bus = own_bus
        # What the bridged bus carries: a frame it cannot is answered with BEL, not dropped.
        self.carries_fd = _carries_fd(bus) if fd is None else fd
        self.carries_remote = _carries_remote(bus) if remote is None else remote

        self.is_open = False
        self.listen_only = False
        self.timestamps = False
        self.bitrate: int | None = None
        self.frames_to_bus = 0
        self.frames_from_bus = 0
        self.frames_dropped = 0   # could not be written to the pty (nobody reading)
        self.bad_commands = 0
        self._overrun = False

        self._master: int | None = None
        self._slave: int | None = None
        self.device_path: str | None = None
        self._write_lock = threading.Lock()
        self._pending = b""  # unwritten tail of a line the pty took only in part
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------- lifecycle

    def start(self) -> "SlcanEndpoint":
        master, slave = os.openpty()
        tty.setraw(slave)      # no echo, no CR->LF: bytes pass unchanged
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.device_path = os.ttyname(slave)
        if self.link:
            if os.path.islink(self.link):
                os.unlink(self.link)
            os.symlink(self.device_path, self.link)
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._pty_loop, name="slcan-pty", daemon=True),
            threading.Thread(target=self._bus_loop, name="slcan-bus", daemon=True),
        ]
        for t in self._threads:
            t.start()
        log.info("slcan endpoint on %s", self.device_path)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self._threads = []
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)
        if self.own_bus:
            self.bus.shutdown()

    def __enter__(self) -> "SlcanEndpoint":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------- pty -> bus

    def _pty_loop(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:  # EIO: no slave open (cannot happen while we hold it)
                log.debug("pty read: %s", exc)
                time.sleep(0.05)
                continue
            buf += chunk
            while True:
                cut = buf.find(b"\r")  # LF is tolerated as whitespace (stripped)
                if cut < 0:
                    if len(buf) > _MAX_LINE:
                        log.warning("slcan: discarding %d bytes without CR", len(buf))
                        self.bad_commands += 1
                        buf.clear()
                    break
                line = bytes(buf[:cut])
                del buf[:cut + 1]
                self._write(self._command(line))

    def _command(self, line: bytes) -> bytes:
        try:
            cmd = line.decode("ascii").strip()
        except UnicodeDecodeError:
            self.bad_commands += 1
            return ERROR
        try:
            return self._execute(cmd)
        except SlcanError as exc:
            self.bad_commands += 1
            log.warning("slcan: %s", exc)
            return ERROR

    def _execute(self, cmd: str) -> bytes:
        if cmd == "":
            return OK
        c, arg = cmd[0], cmd[1:]
        if c in "tTrRdDbB":
            if not self.is_open or self.listen_only:
                raise SlcanError(f"transmit {cmd!r} while the channel is {'listen-only' if self.is_open else 'closed'}")
            msg = parse_frame(cmd)
            if msg.is_fd and not self.carries_fd:
                raise SlcanError(f"{cmd!r}: the bridged bus carries no CAN FD frames")
            if msg.is_remote_frame and not self.carries_remote:
                raise SlcanError(f"{cmd!r}: the bridged bus carries no remote frames")
            try:
                self.bus.send(msg)
            except (can.CanError, ValueError, TypeError) as exc:
                raise SlcanError(f"bus send failed: {exc}") from None
            self.frames_to_bus += 1
            return (b"Z" if msg.is_extended_id else b"z") + OK
        if c in "OL" and arg == "":
            # Re-opening an open channel is accepted: python-can sends O twice
            # when given a bitrate (set_bitrate() then open()).
            self.is_open, self.listen_only = True, c == "L"
            return OK
        if c == "C" and arg == "":
            self.is_open = self.listen_only = False
            return OK
        if c == "S":
            if self.is_open or arg not in BITRATES:
                raise SlcanError(f"bitrate {cmd!r} (channel must be closed, S0..S9)")
            self.bitrate = BITRATES[arg]
            return OK
        if c == "s":
            if self.is_open or len(arg) != 4 or not _is_hex(arg):
                raise SlcanError(f"bit timing {cmd!r} (channel must be closed, sXXYY)")
            return OK
        if c == "Y" and len(arg) == 1 and arg.isdigit():
            return OK
        if c in "Vv" and arg == "":
            return f"{c}{self.version}".encode() + OK
        if c == "N" and arg == "":
            return f"N{self.serial_number}".encode() + OK
        if c == "F" and arg == "":
            flags = _OVERRUN_FLAG if self._overrun else 0
            self._overrun = False
            return f"F{flags:02X}".encode() + OK
        if c == "Z" and arg in ("0", "1"):
            if self.is_open:
                raise SlcanError("timestamp setting needs the channel closed")
            self.timestamps = arg == "1"
            return OK
        if c in "Mm" and len(arg) == 8 and _is_hex(arg):
            return OK
        raise SlcanError(f"unknown command {cmd!r}")

    # ------------------------------------------------------------- bus -> pty

    def _bus_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError as exc:
                log.warning("slcan: bus receive failed: %s", exc)
                time.sleep(0.1)
                continue
            if msg is None:
                self._write(b"")  # retry a pending line tail
                continue
            if not self.is_open:
                continue
            line = format_frame(msg)
            if line is None:
                continue
            if self.timestamps:
                line += f"{int(time.monotonic() * 1000) % 60000:04X}"
            if self._write(line.encode("ascii") + OK):
                self.frames_from_bus += 1

    def _write(self, line: bytes) -> bool:
        """Write one reply/frame line to the pty without blocking; drop it if nobody reads.

        The reader only ever sees whole lines: when the pty takes part of a
        line, the rest is kept and written first next time; while that rest
        cannot be written, new lines are dropped (counted, and reported as
        overrun by ``F``).  ``_write(b"")`` just retries the pending rest.
        """
        with self._write_lock:
            if self._pending:
                self._pending = self._pending[self._raw_write(self._pending):]
            if not line:
                return True
            if self._pending:
                self.frames_dropped += 1
                self._overrun = True
                return False
            written = self._raw_write(line)
            if written == 0:
                self.frames_dropped += 1
                self._overrun = True
                return False
            self._pending = line[written:]
            return True

    def _raw_write(self, data: bytes) -> int:
        try:
            return os.write(self._master, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            log.debug("pty write: %s", exc)
            return 0


_NO_REMOTE_BUSES = ("SocketCanDaemonBus", "HostedBus")  # the socketcand text protocol has no RTR


def _carries_fd(bus: can.BusABC) -> bool:
    protocol = getattr(bus, "protocol", None)
    return protocol in (can.CanProtocol.CAN_FD, getattr(can.CanProtocol, "CAN_FD_NON_ISO", None)) or \
        bool(getattr(bus, "fd", False)) or type(bus).__name__ == "VirtualBus"


def _carries_remote(bus: can.BusABC) -> bool:
    return type(bus).__name__ not in _NO_REMOTE_BUSES


def _is_hex(text: str) -> bool:
    try:
        int(text, 16)
        return True
    except ValueError:
        return False

"""The options of `hil rig` / `hil supervisor`; their bus options follow python-can's own CLI conventions.

``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--data-bitrate`` and
``--bus-kwargs key=value ...`` mean what they mean for ``python -m can.logger``; the bus is
opened by python-can's public ``can.cli.create_bus_from_namespace``, so options left out
fall back to python-can's configuration (environment, ``~/.canrc``) as there.

python-can's ``add_bus_arguments`` cannot be reused as is: it also defines ``--timing``
(bit timing), which these commands use for lockstep / real time. Bit timing, where an
interface needs it, goes through ``--bus-kwargs``.

python-can is imported when a bus is opened or an option is checked, not to build the
parser (`hil --help` does not wait for it).
"""
from __future__ import annotations

import argparse
import re
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import can

TIMINGS = ("lockstep", "realtime")


class _Interfaces:
    """``choices`` of ``--interface``: python-can's interface names, looked up when argparse
    first checks a value or writes the help."""

    def _names(self) -> list[str]:
        import can

        return sorted(can.VALID_INTERFACES)

    def __contains__(self, name) -> bool:
        return name in self._names()

    def __iter__(self):
        return iter(self._names())


class _BusKwargs(argparse.Action):
    """``key=value`` words -> dict; values cast as python-can casts them (int, float, bool)."""

    def __call__(self, parser, namespace, values, option_string=None):
        from can.util import cast_from_string

        kwargs = {}
        for word in values:
            m = re.match(r"^(?P<name>[_a-zA-Z][_a-zA-Z0-9-]*)=(?P<value>\S*)$", word)
            if not m:
                raise argparse.ArgumentError(self, f"cannot parse bus keyword argument {word!r}: expected key=value")
            kwargs[m["name"].replace("-", "_")] = cast_from_string(m["value"])
        setattr(namespace, self.dest, kwargs)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bus arguments (as python -m can.logger)")
    group.add_argument("-c", "--channel", default=argparse.SUPPRESS, metavar="CHANNEL",
                       help='channel, e.g. "vcan0" (socketcand hub of `hil bus`, socketcan) or a serial port (slcan)')
    group.add_argument("-i", "--interface", default=argparse.SUPPRESS, choices=_Interfaces(), metavar="INTERFACE",
                       help="python-can interface: %(choices)s (left out: python-can's configuration file / environment)")
    group.add_argument("-b", "--bitrate", type=int, default=argparse.SUPPRESS, metavar="BITRATE", help="CAN bitrate")
    group.add_argument("--fd", action="store_true", default=argparse.SUPPRESS, help="CAN FD")
    group.add_argument("--data-bitrate", type=int, default=argparse.SUPPRESS, metavar="DATA_BITRATE", help="CAN FD data-phase bitrate")
    group.add_argument("--bus-kwargs", action=_BusKwargs, nargs="+", default=argparse.SUPPRESS, metavar="KEY=VALUE",
                       help="keyword arguments for the bus, e.g. --bus-kwargs host=127.0.0.1 port=29536 tcp_tune=True")


def open_bus(args: argparse.Namespace) -> can.BusABC:
    """The bus named by the options (python-can's ``create_bus_from_namespace``)."""
    from can.cli import create_bus_from_namespace

    if getattr(args, "interface", None) == "socketcand":
        from redundant_hil.protocol.socketcand_hub import quiet_python_can_socketcand_logging

        quiet_python_can_socketcand_logging()  # routine read-boundary warnings under load
    return create_bus_from_namespace(args)


def describe(args: argparse.Namespace) -> str:
    parts = [f"{k}={getattr(args, k)}" for k in ("interface", "channel", "bitrate") if k in args]
    parts += [f"{k}={v}" for k, v in getattr(args, "bus_kwargs", {}).items()]
    return " ".join(parts) or "python-can configuration"


class LoggedBus:
    """A bus whose traffic -- frames received (Rx) and frames sent (Tx) -- also goes to a
    python-can log file (``tools.canlog``: ``.log``, ``.asc``, ``.blf``, ``.csv``, ``.mf4``) on
    the channel ``channel``, each frame at its wall-clock time. Only ``send``/``recv``/``shutdown``
    are used by the rig and the master."""

    def __init__(self, bus: can.BusABC, path: str, channel: str):
        import can

        from .canlog import CanLog

        self._message = can.Message
        self.bus = bus
        self.channel_info = getattr(bus, "channel_info", "")
        try:
            self.log = CanLog(path, channel)
        except Exception:
            bus.shutdown()
            raise

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        sent = self._message(timestamp=time.time(), arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                           is_remote_frame=msg.is_remote_frame, dlc=msg.dlc, data=msg.data, check=False)
        self.log.write(sent, is_rx=False)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.log.write(msg, is_rx=True)
        return msg

    def shutdown(self) -> None:
        try:
            self.log.close()
        finally:
            self.bus.shutdown()


def add_log_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log", metavar="FILE", help="log the CAN traffic this process receives (Rx) and sends (Tx) "
                                                      "(.log candump, .asc, .blf, .csv, .mf4 by extension; the folder must exist)")
    parser.add_argument("--log-channel", metavar="NAME", help="channel name in the log (default: the bus channel if it "
                                                              "is a name like vcan0, else can0)")


def log_channel(args: argparse.Namespace) -> str:
    """The channel name of ``--log``: ``--log-channel``, or the bus channel when it reads like
    an interface name (``vcan0``, ``can1``), or ``can0``."""
    if getattr(args, "log_channel", None):
        return args.log_channel
    channel = str(getattr(args, "channel", ""))
    return channel if re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", channel) else "can0"


def check_log(args: argparse.Namespace) -> None:
    """Refuse a ``--log`` that cannot be written (``canlog.CanLogError``) before the bus opens."""
    if getattr(args, "log", None):
        from .canlog import CanLogError, check_log_path

        try:
            check_log_path(args.log, log_channel(args))
        except CanLogError as exc:
            raise CanLogError(f"--log {exc}") from None


def open_logged_bus(args: argparse.Namespace):
    bus = open_bus(args)
    return LoggedBus(bus, args.log, log_channel(args)) if getattr(args, "log", None) else bus


def add_common_arguments(p) -> None:
    """The arguments `hil rig` and `hil supervisor` share: scenario, python-can bus, log, priority."""
    p.add_argument("scenario", nargs="?", help="a scenario .toml file, or the name of a shipped scenario")
    p.add_argument("--machine", metavar="M.toml", help="a machine file (docs/machine.md) instead of a scenario: hold the start "
                                                       "pose until stopped (SIGINT/SIGTERM); its [bus] unless bus arguments are given")
    add_bus_arguments(p)
    add_log_argument(p)
    p.add_argument("--rt-priority", type=int, metavar="N", help="run at SCHED_FIFO priority N (1..99; Linux, needs CAP_SYS_NICE)")
    p.add_argument("--spin", action="store_true",
                   help="busy-poll the bus (and in real time the clock) instead of sleeping. A process that sleeps "
                        "every cycle wakes up with cold caches (2x slower on a VM) and a wake-up latency; spinning costs "
                        "a whole core, so give each spinning process its own")

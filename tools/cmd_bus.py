"""`hil bus`: run the userspace CAN hub (socketcand protocol) in the foreground.

    hil bus [--host 127.0.0.1] [--port 29536] [-c vcan0] [--slcan] [--stats-interval S] [-v]

Any python-can program then joins with
``can.Bus(interface="socketcand", host=HOST, port=PORT, channel=CHANNEL)``.
``--port 0`` picks a free port; the first line printed always names the
address.  Ctrl-C or SIGTERM stops it cleanly and prints the bus statistics.
See protocol/socketcand_hub.py and docs/buses.md.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time

from redundant_hil.protocol.hub_limits import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, HubLimits


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bus",
        help="run a userspace CAN hub (socketcand protocol) for cross-process runs",
        description=(
            "Run a CAN hub on TCP speaking the socketcand protocol: every frame a client sends "
            "is forwarded to all other clients on the same channel. Join it from python-can with "
            "interface='socketcand'. Stops on Ctrl-C / SIGTERM."
        ),
    )
    p.add_argument("--host", default=DEFAULT_HOST, help=f"address to bind (default {DEFAULT_HOST}, loopback only)")
    p.add_argument("--port", "-p", type=int, default=DEFAULT_PORT,
                   help=f"TCP port (default {DEFAULT_PORT}, socketcand's; 0 = pick a free one)")
    p.add_argument("--channel", "-c", action="append", metavar="NAME",
                   help=f"channel name clients may open; repeat or comma-separate for several (default {DEFAULT_CHANNEL})")
    p.add_argument("--any-channel", action="store_true", help="accept any channel name clients open")
    p.add_argument("--max-queue", type=int, default=1 << 20, metavar="BYTES",
                   help="per-client send queue limit; beyond it frames to that client are dropped (default 1 MiB)")
    p.add_argument("--max-clients", type=int, default=HubLimits.max_clients, metavar="N",
                   help=f"connections served at once; more are refused (default {HubLimits.max_clients})")
    p.add_argument("--max-total", type=int, default=HubLimits.max_total_bytes, metavar="BYTES",
                   help="output queued for all clients; beyond it backlogged clients get no more frames (default 16 MiB)")
    p.add_argument("--max-rate", type=float, default=HubLimits.max_rate, metavar="FRAMES_PER_S",
                   help=f"frames/s one client may send; a faster one is throttled, not dropped (default {HubLimits.max_rate:g}; 0: no limit)")
    p.add_argument("--stall-timeout", type=float, default=HubLimits.stall_timeout_s, metavar="S",
                   help=f"a client whose queue stays full this long is disconnected (default {HubLimits.stall_timeout_s:g} s)")
    p.add_argument("--slcan", action="store_true",
                   help="also expose the (first) channel as an slcan device on a pseudo-terminal")
    p.add_argument("--stats-interval", type=float, default=0, metavar="S",
                   help="print a statistics line every S seconds (default: only at exit)")
    p.add_argument("--json-stats", action="store_true", help="print the final statistics as JSON")
    p.add_argument("--verbose", "-v", action="count", default=0, help="log connections (-v) or everything (-vv)")
    p.set_defaults(func=run)


def _channels(args: argparse.Namespace) -> list[str] | None:
    if args.any_channel:
        return None
    names = [n.strip() for item in (args.channel or [DEFAULT_CHANNEL]) for n in item.split(",") if n.strip()]
    return names or [DEFAULT_CHANNEL]


def run(args: argparse.Namespace) -> int:
    from redundant_hil.protocol.socketcand_hub import SocketcandHub

    level = logging.WARNING if args.verbose == 0 else logging.INFO if args.verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    channels = _channels(args)
    hub = SocketcandHub(host=args.host, port=args.port, channels=channels, max_queue_bytes=args.max_queue,
                        max_clients=args.max_clients, max_total_bytes=args.max_total, max_rate=args.max_rate,
                        stall_timeout_s=args.stall_timeout)
    try:
        hub.bind()
    except OSError as exc:
        print(f"hil bus: error: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    host, port = hub.address
    shown = ",".join(channels) if channels else "any"
    print(f"hil bus: socketcand hub listening on {host}:{port} channels {shown}", flush=True)
    first = channels[0] if channels else DEFAULT_CHANNEL
    print(f'  join with: can.Bus(interface="socketcand", host="{host}", port={port}, channel="{first}")', flush=True)

    stop = threading.Event()

    def on_signal(signum, frame):  # runs in the main thread
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    endpoint = bridge = None
    hub.start()  # the hub's loop runs in its own thread; this one waits for a signal
    try:
        if args.slcan:
            endpoint, bridge = _start_slcan(host, port, first)
            print(f"  slcan endpoint: {endpoint.device_path}", flush=True)
        last = time.monotonic()
        while not stop.wait(0.2):
            if args.stats_interval > 0 and time.monotonic() - last >= args.stats_interval:
                last = time.monotonic()
                print("hil bus: " + _summary(hub.stats()), flush=True)
    finally:
        if endpoint is not None:
            endpoint.stop()
        if bridge is not None:
            bridge.shutdown()
        hub.stop()
        for s, handler in old.items():
            signal.signal(s, handler)
    stats = hub.stats()
    if args.json_stats:
        print(json.dumps(stats, indent=2), flush=True)
    else:
        print("hil bus: stopped: " + _summary(stats), flush=True)
    return 0


def _summary(stats: dict) -> str:
    return ("frames received {frames_received}, forwarded {frames_forwarded}, dropped {frames_dropped}, "
            "bad commands {bad_commands}, clients {clients_total}".format(**stats)
            + f" ({len(stats['clients'])} connected)")


def _start_slcan(host: str, port: int, channel: str):
    """Expose the hub on a pty: a socketcand client of the hub wrapped in an SlcanEndpoint."""
    import can

    from redundant_hil.protocol.slcan_endpoint import SlcanEndpoint
    from redundant_hil.protocol.socketcand_hub import quiet_python_can_socketcand_logging

    quiet_python_can_socketcand_logging()
    bus = can.Bus(interface="socketcand", host=host, port=port, channel=channel, tcp_tune=True)
    return SlcanEndpoint(bus).start(), bus


def main(argv: list[str] | None = None) -> int:
    """Standalone entry point (``python -m redundant_hil.tools.cmd_bus``), same options as ``hil bus``."""
    parser = argparse.ArgumentParser(prog="hil")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["bus", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

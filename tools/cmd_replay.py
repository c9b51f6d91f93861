"""`hil replay LOG [--dbc F | --scenario S | --machine M.toml] [--limit N] [--id ID ...]`: a
recorded CAN log (any format ``can.LogReader`` reads) printed frame by frame, decoded with a
DBC: one line per frame, time (s from the first frame), channel, Rx/Tx, id, message name and
signals. Without ``--dbc``/``--scenario``/``--machine`` the DBC is that of the emulated drive
(EDS defaults for the units) on the node ids found in the log. Frames the DBC does not know
are printed raw, marked ``?``; a summary line goes to stderr.
"""
from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("replay", help="print a recorded CAN log decoded with a DBC (python-can LogReader + cantools)")
    p.add_argument("log", help="a CAN log: .log (candump), .asc, .blf, .csv, .mf4, ...")
    p.add_argument("--dbc", metavar="FILE", help="DBC (or any database cantools reads) to decode with")
    p.add_argument("--scenario", metavar="S", help="decode with the DBC of this scenario (`hil export dbc --scenario`)")
    p.add_argument("--machine", metavar="M.toml", help="decode with the DBC of this machine file")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="print the first N frames only")
    p.add_argument("--id", dest="ids", action="append", default=None, metavar="ID",
                   help="only frames with this CAN id (e.g. 0x181); repeat for more")
    p.set_defaults(func=run)


def nodes_in_log(messages) -> list[int]:
    """CANopen node ids seen in frames: heartbeats (0x700+n) and TPDO1s (0x180+n), less the master's."""
    from redundant_hil.protocol.dbc import MASTER_NODE_ID

    nodes = set()
    for msg in messages:
        fid = msg.arbitration_id
        if not msg.is_extended_id and (0x701 <= fid <= 0x77F or 0x181 <= fid <= 0x1FF):
            nodes.add(fid & 0x7F)
    nodes.discard(MASTER_NODE_ID)
    return sorted(nodes)


def _database(args, messages):
    import cantools

    if args.dbc:
        try:
            return cantools.database.load_file(args.dbc)
        except Exception as exc:  # cantools raises many kinds (ParseError, UnsupportedDatabaseFormatError, OSError)
            raise SystemExit(f"hil replay: error: cannot load --dbc {args.dbc}: {' '.join(str(exc).split()) or type(exc).__name__}")
    if args.scenario or args.machine:
        from .cmd_export import _load, scenario_database

        return scenario_database(_load(args, "hil replay"))
    from redundant_hil.protocol.dbc import build_database

    nodes = nodes_in_log(messages)
    return build_database(nodes or [1])


_HEX_SIGNALS = ("SdoIndex", "SdoData", "EmcyErrorCode", "EmcyErrorRegister")


def _signals_text(spec, decoded: dict) -> str:
    """``name=value unit`` per signal; the controlword's / statusword's bits as the set ones:
    ``SW[ReadyToSwitchOn,SwitchedOn,...]``."""
    words: dict[str, list[str]] = {}
    parts = []
    for name, v in decoded.items():
        prefix, _, bit = name.partition("_")
        if prefix in ("SW", "CW") and bit:
            words.setdefault(prefix, [])
            if v:
                words[prefix].append(bit if v == 1 else f"{bit}={v}")
            continue
        if isinstance(v, float):
            text = f"{v:.6g}"
        elif isinstance(v, int) and name in _HEX_SIGNALS:
            text = f"0x{v:X}"
        else:
            text = str(v)
        unit = spec.get_signal_by_name(name).unit
        parts.append(f"{name}={text}{' ' + unit if unit else ''}")
    return " ".join([f"{w}[{','.join(bits)}]" for w, bits in words.items()] + parts)


def frame_line(msg, t0: float, db) -> tuple[str, bool]:
    """One printed line for ``msg`` and whether ``db`` decoded it."""
    direction = "Rx" if msg.is_rx else "Tx"
    fid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    channel = f"can{msg.channel}" if isinstance(msg.channel, int) else msg.channel or "-"  # .asc/.blf/.mf4 store a number
    head = f"{msg.timestamp - t0:12.6f}  {channel}  {direction}  {fid}"
    data = bytes(msg.data)
    try:
        spec = db.get_message_by_frame_id(msg.arbitration_id)
        decoded = spec.decode(data)
    except Exception:  # unknown id (KeyError), wrong length (DecodeError)
        return f"{head}  ?  [{len(data)}] {data.hex(' ')}", False
    return f"{head}  {spec.name}  {_signals_text(spec, decoded)}".rstrip(), True


def run(args) -> int:
    import os

    import can

    try:
        ids = None if args.ids is None else {int(x, 0) for x in args.ids}
    except ValueError:
        print(f"hil replay: error: --id wants CAN ids like 0x181, got {args.ids}", file=sys.stderr)
        return 2
    try:
        messages = list(can.LogReader(args.log))
    except (OSError, ValueError) as exc:
        print(f"hil replay: error: cannot read {args.log}: {getattr(exc, 'strerror', None) or exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # .mf4 without asammdf
        print(f"hil replay: error: cannot read {args.log}: {exc} (pip install 'redundant-hil[mf4]')", file=sys.stderr)
        return 2
    db = _database(args, messages)
    t0 = messages[0].timestamp if messages else 0.0
    shown = decoded = 0
    try:
        for msg in messages:
            if ids is not None and msg.arbitration_id not in ids:
                continue
            if args.limit is not None and shown >= args.limit:
                break
            line, ok = frame_line(msg, t0, db)
            print(line)
            shown += 1
            decoded += ok
        sys.stdout.flush()
    except BrokenPipeError:  # `hil replay LOG | head`: stop quietly (Python's documented way)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    print(f"hil replay: {len(messages)} frames in {args.log}; {shown} shown, {decoded} decoded, {shown - decoded} not in the DBC",
          file=sys.stderr)
    return 0

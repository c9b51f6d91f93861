"""``hil export dbc [-o FILE] [--nodes 1,2,3] [--master 127]``: DBC of the drives' CANopen traffic."""
from __future__ import annotations

import sys


def _parse_nodes(text: str) -> list[int]:
    try:
        nodes = [int(part, 0) for part in text.split(",") if part.strip()]
    except ValueError:
        raise SystemExit(f"hil export dbc: --nodes wants a comma list of node ids, got {text!r}")
    if not nodes or any(not 1 <= n <= 127 for n in nodes):
        raise SystemExit(f"hil export dbc: node ids must be 1..127, got {text!r}")
    return nodes


def _run_dbc(args) -> int:
    from redundant_hil.protocol.dbc import dbc_string
    nodes = _parse_nodes(args.nodes)
    master = None if args.master == 0 else args.master
    if master is not None and (not 1 <= master <= 127 or master in nodes):
        raise SystemExit(f"hil export dbc: --master must be 1..127 and not a drive's node id, got {args.master}")
    text = dbc_string(nodes, master_node_id=master)
    if args.output in (None, "-"):
        sys.stdout.write(text)
    else:
        try:
            with open(args.output, "w") as fh:
                fh.write(text)
        except OSError as exc:
            raise SystemExit(f"hil export dbc: cannot write {args.output}: {exc.strerror or exc}")
        print(f"wrote {args.output}", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("export", help="export bus descriptions (DBC)")
    sub = parser.add_subparsers(dest="export_what", metavar="WHAT")
    sub.required = True
    dbc = sub.add_parser("dbc", help="DBC built from the drives' PDO mapping")
    dbc.add_argument("-o", "--output", default=None, help="output file (default: stdout)")
    dbc.add_argument("--nodes", default="1,2,3", help="comma list of drive node ids (default 1,2,3)")
    dbc.add_argument("--master", type=int, default=127, metavar="ID",
                     help="node id of the master's heartbeat (default 127, the supervisor's; 0: leave it out)")
    dbc.set_defaults(func=_run_dbc)

"""``hil export dbc|eds``: bus descriptions for CAN tools.

- ``hil export dbc [-o FILE] [--scenario S | --machine M.toml | --nodes 1,2,3] [--master ID]``:
  DBC of a scenario's or machine's drives (node ids, rated torque and encoder of each line),
  or of the emulated drive's defaults on the given nodes (see protocol/dbc.py).
- ``hil export eds [-o FILE] [--node N]``: the emulated drive's EDS; with ``--node`` the
  node-id dependent defaults (``$NODEID+0x180`` ...) resolved for node N.
"""
from __future__ import annotations

import re
import sys


def _parse_nodes(text: str) -> list[int]:
    try:
        nodes = [int(part, 0) for part in text.split(",") if part.strip()]
    except ValueError:
        raise SystemExit(f"hil export dbc: --nodes wants a comma list of node ids, got {text!r}")
    if not nodes or any(not 1 <= n <= 127 for n in nodes):
        raise SystemExit(f"hil export dbc: node ids must be 1..127, got {text!r}")
    return nodes


def drive_units(mechanism, node_ids, profiles=None) -> dict:
    """``protocol.dbc.DriveUnits`` per node id of ``mechanism``'s lines (with the rig's drive
    profiles, which may scale 0x6076 and set their own encoder)."""
    from redundant_hil.protocol.dbc import DriveUnits
    from redundant_hil.protocol.profiles import profile

    out = {}
    for i, (nid, line) in enumerate(zip(node_ids, mechanism.lines)):
        p = None if profiles is None else profile(profiles[i])
        rated = line.rated_torque_nm * (1.0 if p is None else p.rated_torque_scale)
        cpr = line.encoder_counts_per_rev if p is None or p.encoder_counts_per_rev is None else p.encoder_counts_per_rev
        out[nid] = DriveUnits.of_drive(rated, cpr)
    return out


def scenario_database(sc, master_node_id: int | None = None):
    """The cantools database of scenario ``sc``'s traffic (also a ``tools.machine.Machine``'s
    scenario): its nodes, their units, its master's heartbeat."""
    from redundant_hil.protocol.dbc import MASTER_NODE_ID, build_database

    master = sc.master.get("master_node_id", MASTER_NODE_ID) if master_node_id is None else master_node_id
    return build_database(sc.node_ids, master_node_id=master or None,
                          units=drive_units(sc.mechanism, sc.node_ids, sc.drive_profiles))


def _load(args, prog: str):
    """The scenario of ``--scenario`` or ``--machine``, or None; exits with one line on bad input."""
    from .scenario import ScenarioError, load_scenario

    try:
        if args.scenario is not None:
            from .cmd_run import resolve

            return load_scenario(resolve(args.scenario))
        if args.machine is not None:
            from .machine import load_machine

            return load_machine(args.machine).scenario()
    except ScenarioError as exc:
        raise SystemExit(f"{prog}: error: {exc}")
    return None


def _write(text: str, output: str | None, prog: str) -> int:
    if output in (None, "-"):
        sys.stdout.write(text)
        return 0
    try:
        with open(output, "w") as fh:
            fh.write(text)
    except OSError as exc:
        raise SystemExit(f"{prog}: cannot write {output}: {exc.strerror or exc}")
    print(f"wrote {output}", file=sys.stderr)
    return 0


def _run_dbc(args) -> int:
    from redundant_hil.protocol.dbc import MASTER_NODE_ID, build_database

    prog = "hil export dbc"
    if sum(x is not None for x in (args.scenario, args.machine, args.nodes)) > 1:
        raise SystemExit(f"{prog}: error: give one of --scenario, --machine, --nodes")
    sc = _load(args, prog)
    nodes = list(sc.node_ids) if sc is not None else _parse_nodes(args.nodes or "1,2,3")
    master = args.master
    if master is None:
        master = sc.master.get("master_node_id", MASTER_NODE_ID) if sc is not None else MASTER_NODE_ID
    if master != 0 and (not 1 <= master <= 127 or master in nodes):
        raise SystemExit(f"{prog}: --master must be 1..127 and not a drive's node id, got {master}")
    if sc is not None:
        db = scenario_database(sc, master_node_id=master)
    else:
        db = build_database(nodes, master_node_id=master or None)
    return _write(db.as_dbc_string(), args.output, prog)


def eds_for_node(text: str, node_id: int) -> str:
    """The EDS ``text`` with ``$NODEID`` and ``$NODEID+value`` resolved for ``node_id``."""
    def value(m: re.Match) -> str:
        return f"0x{node_id + (int(m[1], 0) if m[1] else 0):X}"

    return re.sub(r"\$NODEID(?:\s*\+\s*(0x[0-9A-Fa-f]+|\d+))?", value, text)


def _run_eds(args) -> int:
    from redundant_hil.protocol.od import EDS_PATH

    text = EDS_PATH.read_text()
    if args.node is not None:
        if not 1 <= args.node <= 127:
            raise SystemExit(f"hil export eds: --node must be 1..127, got {args.node}")
        text = eds_for_node(text, args.node)
    return _write(text, args.output, "hil export eds")


def register(subparsers) -> None:
    parser = subparsers.add_parser("export", help="export bus descriptions (DBC, EDS)")
    sub = parser.add_subparsers(dest="export_what", metavar="WHAT")
    sub.required = True
    dbc = sub.add_parser("dbc", help="DBC of the drives' CANopen traffic in physical units (cantools)")
    dbc.add_argument("-o", "--output", default=None, help="output file (default: stdout)")
    dbc.add_argument("--scenario", metavar="S", help="the nodes and drive units of a scenario (.toml or shipped name)")
    dbc.add_argument("--machine", metavar="M.toml", help="the nodes and drive units of a machine file (docs/machine.md)")
    dbc.add_argument("--nodes", default=None, help="comma list of node ids of emulated drives with the EDS defaults (default 1,2,3)")
    dbc.add_argument("--master", type=int, default=None, metavar="ID",
                     help="node id of the master's heartbeat (default: the scenario's, else 127; 0: leave it out)")
    dbc.set_defaults(func=_run_dbc)
    eds = sub.add_parser("eds", help="the emulated drive's EDS")
    eds.add_argument("-o", "--output", default=None, help="output file (default: stdout)")
    eds.add_argument("--node", type=int, default=None, metavar="N", help="resolve the node-id dependent defaults for node N")
    eds.set_defaults(func=_run_eds)

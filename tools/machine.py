"""Machine files (TOML): the real hardware apart from any scenario (docs/machine.md).

A machine names the mechanism (built-in or file), the bus, the period, the heartbeat and
consumer times, the 0x6007 choice, and per line the node ID, preload sense, torque
limits, units, polarity and expected identity the boot checks (``supervisor.boot``).
Every error names the file, the key and what was expected; unknown keys are errors.

``Machine.scenario()`` is the machine as a run: holding the start pose for as long as it
runs, with no fault and no criteria but the end. This module imports neither drive/ nor
plant/ (the supervisor side loads machines).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from redundant_hil.mechanism.files import read_toml
from redundant_hil.mechanism.schema import MAX_TORQUE_NM
from redundant_hil.protocol.profiles import SHIPPED as PROFILES
from redundant_hil.supervisor.boot import DriveExpectation
from redundant_hil.supervisor.control import Hold
from redundant_hil.supervisor.master import ABORT_CONNECTION_QUICK_STOP

from . import schema
from .scenario import Scenario, ScenarioError, _angles, _Table, load_mechanism_key

FOREVER_S = 1.0e7  # a machine runs until it is stopped
_torque = schema.bounded(0.0, MAX_TORQUE_NM, lo_open=True)


class MachineError(ScenarioError):
    pass


@dataclass(frozen=True)
class Machine:
    name: str
    path: Path | None
    mechanism: mechanism.Mechanism
    node_ids: tuple[int, ...]
    bus: dict
    period_s: float = 1e-3
    home_rad: tuple[float, ...] | None = None
    master: dict = field(default_factory=dict)  # MasterConfig keyword arguments
    expectations: dict = field(default_factory=dict)  # node -> DriveExpectation
    eds: dict = field(default_factory=dict)  # node -> EDS/DCF path
    drive_profiles: tuple[str, ...] | None = None  # for an emulated rig of this machine

    def scenario(self, duration_s: float = FOREVER_S) -> Scenario:
        """This machine holding its start pose for ``duration_s``."""
        n = self.mechanism.n
        q0 = self.home_rad or (0.0,) * n
        return Scenario(
            name=self.name, path=self.path, mechanism=self.mechanism, model=self.mechanism, bus=dict(self.bus),
            period_s=self.period_s, timing_mode="realtime", duration_s=duration_s, trajectory=Hold(tuple(q0)),
            kp_per_s2=(400.0,) * n, kd_per_s=(40.0,) * n, q0_rad=tuple(q0), node_ids=self.node_ids,
            drive_profiles=self.drive_profiles, master=dict(self.master), expectations=dict(self.expectations),
        )  # fmt: skip


def _int(lo: int, hi: int):
    return lambda v: v if isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi else None


def load_machine(path: str | Path) -> Machine:
    path = Path(path)
    return parse_machine(read_toml(path, "machine file", MachineError), path)


def parse_machine(data: dict, path: Path | None = None) -> Machine:
    try:
        return _parse(data, path)
    except ScenarioError as exc:
        raise MachineError(str(exc)) from None


def _parse(data: dict, path: Path | None) -> Machine:
    top = _Table(data, "", path)
    name = top.get("name", path.stem if path else "machine", lambda v: v if isinstance(v, str) and v else None, "a non-empty string")
    mech = load_mechanism_key(top, path)
    period_s = top.get("period_s", 1e-3, schema.period, schema.PERIOD_EXPECTED)
    home = top.get("home_rad", None, _angles(mech.n), f"{mech.n} joint angles (rad): the pose the machine is homed at")

    bus_t = top.table("bus")
    bus = {
        "interface": bus_t.get("interface", None, lambda v: v if isinstance(v, str) and v else None, "a python-can interface name"),
        "channel": bus_t.get("channel", None, lambda v: v if isinstance(v, (str, int)) else None, "a channel name"),
        "bitrate": bus_t.get("bitrate", 1_000_000, lambda v: v if isinstance(v, int) and 10_000 <= v <= 1_000_000 else None, "an integer bitrate 10000..1000000"),
        "kwargs": bus_t.get("kwargs", {}, lambda v: v if isinstance(v, dict) else None, "a table of python-can keyword arguments"),
    }
    bus_t.finish()

    hb = top.table("heartbeat")
    master = {
        "period_s": period_s,
        "heartbeat_producer_ms": hb.get("producer_ms", 10, _int(1, 0xFFFF), "the drives' heartbeat period 0x1017 in ms, 1..65535"),
        "heartbeat_consumer_ms": hb.get("consumer_ms", 50, _int(1, 0xFFFF), "the drives' consumer time 0x1016 for the master in ms, 1..65535"),
        "master_heartbeat_ms": hb.get("master_ms", 10, _int(1, 0xFFFF), "the master's heartbeat period in ms, 1..65535"),
        "master_node_id": hb.get("master_node_id", 0x7F, _int(1, 127), "the master's node ID 1..127"),
    }
    if master["master_heartbeat_ms"] >= master["heartbeat_consumer_ms"]:
        raise hb.fail("consumer_ms", master["heartbeat_consumer_ms"], f"more than master_ms = {master['master_heartbeat_ms']}")
    hb.finish()
    stop = top.table("stop")
    master["abort_connection_option"] = stop.get("abort_connection_option", ABORT_CONNECTION_QUICK_STOP, _int(0, 3),
                                                 "the 0x6007 code each drive gets: 0 none, 1 fault, 2 disable voltage, 3 quick stop")
    stop.finish()

    top.used.add("lines")
    raw_lines = data.get("lines")
    if not isinstance(raw_lines, list) or len(raw_lines) != mech.k:
        raise top.fail("lines", raw_lines if not isinstance(raw_lines, list) else f"{len(raw_lines)} tables",
                       f"{mech.k} tables [[lines]], one per line of {mech.name} ({[l.name for l in mech.lines]}), in that order")
    lines, nodes, expectations, eds, profiles = [], [], {}, {}, []
    for i, (raw, line) in enumerate(zip(raw_lines, mech.lines)):
        t = _Table(raw, f"lines[{i}]", path)
        t.get("name", line.name, lambda v: v if v == line.name else None, f'"{line.name}" (the mechanism\'s line {i + 1})')
        nid = t.get("node_id", None, _int(1, 127), "a node ID 1..127")
        if nid is None:
            raise t.fail("node_id", None, "a node ID 1..127")
        if nid in nodes:
            raise t.fail("node_id", nid, f"a node ID no other line has (line {nodes.index(nid) + 1} has {nid})")
        if nid == master["master_node_id"]:
            raise t.fail("node_id", nid, f"a node ID other than the master's ({nid})")
        nodes.append(nid)
        sense = t.get("sense", line.preload_sense, lambda v: v if v in (-1, 0, 1) and not isinstance(v, bool) else None, "-1, 0 or +1")
        max_nm = t.get("max_torque_nm", line.max_torque_nm, _torque, f"a motor torque in N m > 0, at most {MAX_TORQUE_NM:g}")
        rated = t.get("rated_torque_nm", None, _torque, f"a motor torque in N m > 0, at most {MAX_TORQUE_NM:g} (left out: read from 0x6076)")
        cpr = t.get("encoder_counts_per_rev", None, _int(1, 2**31), "encoder increments per motor revolution (left out: read from 0x608F)")
        polarity = t.get("polarity", 0, lambda v: v if isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 0xFF and not v & 0x3F else None,
                         "a 0x607E value: 0, 0x40 (torque and velocity inverted), 0x80 (position inverted) or 0xC0")
        ident = t.table("identity")
        identity = tuple(ident.get(key, None, _int(0, 0xFFFFFFFF), f"a 32-bit {key.replace('_', ' ')} (0x1018:{sub})")
                         for sub, key in ((1, "vendor_id"), (2, "product_code"), (3, "revision")))
        ident.finish()
        eds_file = t.get("eds", None, lambda v: v if isinstance(v, str) and v else None, "the path of the drive's EDS or DCF")
        if eds_file is not None:
            eds_path = Path(eds_file) if path is None or Path(eds_file).is_absolute() else path.parent / eds_file
            if not eds_path.is_file():
                raise t.fail("eds", eds_file, f"an existing EDS/DCF file ({eds_path} does not exist)")
            eds[nid] = eds_path
        profile = t.get("profile", None, lambda v: v if v in PROFILES else None, f"a drive profile of the emulated rig, one of {sorted(PROFILES)}")
        t.finish()
        profiles.append(profile)
        lines.append(dataclasses.replace(line, preload_sense=sense, max_torque_nm=max_nm,
                                         **({"rated_torque_nm": rated} if rated is not None else {}),
                                         **({"encoder_counts_per_rev": cpr} if cpr is not None else {})))
        expectations[nid] = DriveExpectation(identity=None if identity == (None, None, None) else identity, polarity=polarity,
                                             rated_torque_nm=rated, encoder_counts_per_rev=cpr)
    top.finish()
    mech = dataclasses.replace(mech, lines=tuple(lines))
    if home is not None and not all(math.isfinite(v) for v in home):
        raise top.fail("home_rad", home, "finite angles")
    return Machine(name=name, path=path, mechanism=mech, node_ids=tuple(nodes), bus=bus, period_s=period_s, home_rad=home,
                   master=master, expectations=expectations, eds=eds,
                   drive_profiles=None if all(p is None for p in profiles) else tuple(p or "ideal" for p in profiles))

"""The master's waits on the bus (``WaitBounds``): plain data, importable without the
CANopen master (``hil supervisor --help`` shows the defaults)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class WaitBounds:
    """Every wait of the master on the bus, in wall-clock seconds: the one place they are set."""

    sdo_s: float = 0.5  # one SDO answer
    boot_s: float = 2.0  # the boot-up messages after NMT reset communication
    # Lockstep across processes: a cycle's first TPDO (longer than the rig's worst period on a
    # loaded machine; three of these in a row with nothing in are a lost link, LinkLost), then
    # the others of the same burst once the first is in (what a silent drive costs per cycle).
    first_tpdo_s: float = 0.25
    other_tpdos_s: float = 0.1
    # ... and each wait after a cycle with nothing at all: a rig stalled by a loaded host
    # (0.3-0.6 s seen at load average 5) is given 0.65 s in all; one that is gone is then
    # found within 0.65 s.
    silent_tpdo_s: float = 0.1
    send_s: float = 0.05  # one frame handed to the bus (a full adapter queue)
    # Real time: a lost link also needs this long without any TPDO on the wall clock (a loaded
    # host stalls a rig for several 1 ms SYNCs now and then; the run must not end on that).
    link_lost_s: float = 0.25
    # Boot: one CiA 402 state transition (also NOT READY TO SWITCH ON, a fault reset), awaited
    # while polling 0x6041; real drives take 10-100 ms per transition.
    transition_s: float = 1.0
    # Real time: a powered drive answers a liveness probe (an SDO upload) within this long; until
    # then an unanswered probe is no sign of a power loss (FdirConfig.probe_answer_cycles).
    probe_answer_s: float = 0.005

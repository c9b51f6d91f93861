"""The production boot of a CiA 402 drive by the CANopen master (``CanopenMaster.boot``).

Only standard services (NMT addressed per node, expedited SDO, heartbeat), in this order:

1. NMT reset communication to each node; its boot-up message awaited (``WaitBounds.boot_s``).
2. Identity: device type 0x1000 (CiA 402), 0x1018:1..3 (vendor ID, product code, revision)
   checked against the expected identity where one is given; 0x6502 lists cyclic
   synchronous torque.
3. Units and polarity from the drive's own objects: rated torque 0x6076, encoder resolution
   0x608F:1/:2 (increments per motor revolution); 0x607E written and read back. Where a
   drive has no such object the configured value stands; where both exist they must agree.
4. PDOs by the CiA 301 procedure (invalidate, clear the mapping, map, count, transmission
   type, validate), every entry read back; heartbeat producer 0x1017 and consumer 0x1016,
   0x6007 (read back), 0x6072, the torque window 0x60E0/0x60E1, mode 0x6060.
5. NMT start to each node, then the CiA 402 state machine walked over SDO to OPERATION
   ENABLED: each transition awaited on the wall clock (``WaitBounds.transition_s``), NOT
   READY TO SWITCH ON and FAULT REACTION ACTIVE waited out, a drive in FAULT reset (a rising
   edge of controlword bit 7) after its error code (0x603F) and error history (0x1003) have
   been reported (``CanopenMaster.boot_notes``, ``on_boot_note``).

Every refusal is a ``BootError`` of one line naming the node, the object and the value seen.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from redundant_hil.protocol import cia301, cia402, pdo, units

if TYPE_CHECKING:
    from .master import CanopenMaster

IDENTITY_FIELDS = ((1, "vendor ID"), (2, "product code"), (3, "revision number"))
S = cia402.State402
MAX_TRANSITIONS = 8  # FAULT -> OPERATION ENABLED is four; a drive that keeps falling back is refused
POLL_S = 0.002  # between two reads of 0x6041 while a transition is awaited


@dataclass(frozen=True)
class DriveExpectation:
    """What the machine says one drive is; None: not checked, or taken from the drive."""

    identity: tuple[int | None, int | None, int | None] | None = None  # 0x1018:1..3
    polarity: int = 0  # 0x607E written at boot
    rated_torque_nm: float | None = None  # 0x6076 (read when None)
    encoder_counts_per_rev: float | None = None  # 0x608F:1 / 0x608F:2 (read when None)


def _missing(exc) -> bool:
    from .master import SdoAbortError

    return isinstance(exc, SdoAbortError) and exc.code in (
        cia301.SdoAbort.OBJECT_DOES_NOT_EXIST, cia301.SdoAbort.SUBINDEX_DOES_NOT_EXIST)


def read_optional(m: "CanopenMaster", nid: int, index: int, sub: int, fmt: str) -> int | None:
    """An object the drive may not have: None when it aborts with 'does not exist'."""
    from .master import SdoAbortError

    try:
        return m.sdo_read(nid, index, sub, fmt)
    except SdoAbortError as exc:
        if _missing(exc):
            return None
        raise


def check_identity(m: "CanopenMaster", nid: int, expected: DriveExpectation) -> tuple[int, int, int]:
    from .master import BootError

    seen = tuple(m.sdo_read(nid, 0x1018, sub, "<L") for sub, _ in IDENTITY_FIELDS)
    for (sub, name), want, got in zip(IDENTITY_FIELDS, expected.identity or (None, None, None), seen):
        if want is not None and want != got:
            raise BootError(f"node {nid}: identity 0x1018:{sub} ({name}) is 0x{got:08X}, expected 0x{want:08X}")
    return seen


def read_units(m: "CanopenMaster", nid: int, expected: DriveExpectation, fallback_cpr: float) -> tuple[float, float]:
    """(rated torque N m, encoder counts per motor revolution) from 0x6076 and 0x608F."""
    from .master import BootError

    raw = read_optional(m, nid, 0x6076, 0, "<L")
    rated = units.rated_torque_mnm_to_nm(raw) if raw is not None else expected.rated_torque_nm
    if rated is None:
        raise BootError(f"node {nid}: no 0x6076 (motor rated torque) and none configured")
    if raw is not None and expected.rated_torque_nm is not None and not math.isclose(rated, expected.rated_torque_nm, rel_tol=1e-3):
        raise BootError(f"node {nid}: 0x6076 (motor rated torque) is {raw} mN m, expected {expected.rated_torque_nm * 1000:g} mN m")
    if rated <= 0:
        raise BootError(f"node {nid}: 0x6076 (motor rated torque) is {raw} mN m, expected > 0")
    increments = read_optional(m, nid, 0x608F, 1, "<L")
    revolutions = read_optional(m, nid, 0x608F, 2, "<L") if increments is not None else None
    if increments is None:
        cpr = expected.encoder_counts_per_rev or fallback_cpr
    else:
        if not increments or revolutions == 0:
            raise BootError(f"node {nid}: 0x608F (position encoder resolution) is {increments}/{revolutions}, expected increments > 0 per revolutions > 0")
        cpr = increments / (revolutions or 1)
        if expected.encoder_counts_per_rev is not None and not math.isclose(cpr, expected.encoder_counts_per_rev, rel_tol=1e-9):
            raise BootError(f"node {nid}: 0x608F (position encoder resolution) is {increments}/{revolutions or 1} "
                            f"counts per revolution, expected {expected.encoder_counts_per_rev:g}")
    return rated, cpr


def set_polarity(m: "CanopenMaster", nid: int, polarity: int) -> None:
    from .master import BootError, SdoAbortError

    try:
        m.sdo_write(nid, 0x607E, 0, "<B", polarity)
    except SdoAbortError as exc:
        if _missing(exc) and polarity == 0:
            return  # a drive without 0x607E does not invert
        raise BootError(f"node {nid}: 0x607E (polarity) = 0x{polarity:02X} refused: {exc}") from None
    seen = m.sdo_read(nid, 0x607E, 0, "<B")
    if seen != polarity:
        raise BootError(f"node {nid}: 0x607E (polarity) reads 0x{seen:02X} after writing 0x{polarity:02X}")


def configure_pdo(m: "CanopenMaster", nid: int, comm: int, mapping: int, entries, cob: int) -> None:
    """One PDO by the CiA 301 procedure, then every parameter read back."""
    from .master import BootError

    m.sdo_write(nid, comm, 1, "<L", cob | pdo.PDO_NOT_VALID)
    m.sdo_write(nid, mapping, 0, "<B", 0)
    raw = [pdo.encode_mapping_entry(e) for e in entries]
    for sub, value in enumerate(raw, start=1):
        m.sdo_write(nid, mapping, sub, "<L", value)
    m.sdo_write(nid, mapping, 0, "<B", len(raw))
    m.sdo_write(nid, comm, 2, "<B", 1)
    m.sdo_write(nid, comm, 1, "<L", cob)
    wanted = [(mapping, 0, "<B", len(raw))] + [(mapping, s, "<L", v) for s, v in enumerate(raw, start=1)]
    wanted += [(comm, 2, "<B", 1), (comm, 1, "<L", cob)]
    for index, sub, fmt, value in wanted:
        seen = m.sdo_read(nid, index, sub, fmt)
        if index == comm and sub == 1:
            seen &= 0xBFFFFFFF  # bit 30 (RTR not allowed) is the drive's to set
        if seen != value:
            raise BootError(f"node {nid}: 0x{index:04X}:{sub} reads 0x{seen:X} after writing 0x{value:X}")


def report_fault(m: "CanopenMaster", nid: int) -> str:
    """The drive's error code and error history, as one line."""
    code = read_optional(m, nid, 0x603F, 0, "<H")
    count = read_optional(m, nid, 0x1003, 0, "<B") or 0
    history = [read_optional(m, nid, 0x1003, sub, "<L") for sub in range(1, min(count, 8) + 1)]
    shown = ", ".join(f"0x{h:08X}" for h in history if h is not None) or "empty"
    return f"node {nid}: in FAULT at boot, 0x603F (error code) = {'absent' if code is None else f'0x{code:04X}'}, 0x1003 (error history) = {shown}"


def enable(m: "CanopenMaster", nid: int) -> None:
    """Walk the CiA 402 state machine to OPERATION ENABLED, each step bounded on the wall clock."""
    from .master import BootError

    bound = m.config.waits.transition_s

    def statusword() -> int:
        return m.sdo_read(nid, 0x6041, 0, "<H")

    def await_leaving(state: S, after: str) -> int:
        deadline = m.clock() + bound
        while True:
            sw = statusword()
            if cia402.decode_statusword(sw) is not state:
                return sw
            if m.clock() > deadline:
                raise BootError(f"node {nid}: 0x6041 (statusword) = 0x{sw:04X} ({state.value}) {bound:g} s {after}")
            m._wait_for(lambda: False, POLL_S)

    sw = statusword()
    for _ in range(MAX_TRANSITIONS):
        state = cia402.decode_statusword(sw)
        if state is S.OPERATION_ENABLED:
            return
        if state in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
            sw = await_leaving(state, "later, still not past it")
            continue
        if state is S.FAULT:
            m.note_boot(report_fault(m, nid))
            m.sdo_write(nid, 0x6040, 0, "<H", cia402.CMD_DISABLE_VOLTAGE)  # bit 7 low: the edge follows
            m.sdo_write(nid, 0x6040, 0, "<H", cia402.CMD_FAULT_RESET)
            sw = await_leaving(state, "after the fault reset (controlword 0x0080)")
            continue
        cw = cia402.controlword_toward(state, S.OPERATION_ENABLED)
        if cw is None:
            break
        m.sdo_write(nid, 0x6040, 0, "<H", cw)
        sw = await_leaving(state, f"after controlword 0x{cw:04X}")
    raise BootError(f"node {nid}: 0x6041 (statusword) = 0x{sw:04X} ({cia402.decode_statusword(sw).value}), "
                    f"not OPERATION ENABLED after {MAX_TRANSITIONS} transitions")

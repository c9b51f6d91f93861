"""CiA 402 (drives and motion control) definitions shared by drive and master.

Controlword 0x6040 bits: ``CW_SWITCH_ON`` (0), ``CW_ENABLE_VOLTAGE`` (1),
``CW_QUICK_STOP`` (2, active low), ``CW_ENABLE_OPERATION`` (3),
``CW_FAULT_RESET`` (7, acts on its rising edge), ``CW_HALT`` (8).
Command values: ``CMD_SHUTDOWN`` 0x06, ``CMD_SWITCH_ON`` 0x07,
``CMD_SWITCH_ON_ENABLE_OPERATION`` / ``CMD_ENABLE_OPERATION`` 0x0F,
``CMD_DISABLE_VOLTAGE`` 0x00, ``CMD_QUICK_STOP`` 0x02,
``CMD_DISABLE_OPERATION`` 0x07, ``CMD_FAULT_RESET`` 0x80.

Statusword 0x6041 bits: ``SW_READY_TO_SWITCH_ON`` (0), ``SW_SWITCHED_ON`` (1),
``SW_OPERATION_ENABLED`` (2), ``SW_FAULT`` (3), ``SW_VOLTAGE_ENABLED`` (4),
``SW_QUICK_STOP`` (5, 0 = quick stop active), ``SW_SWITCH_ON_DISABLED`` (6),
``SW_WARNING`` (7), ``SW_REMOTE`` (9), ``SW_TARGET_REACHED`` (10),
``SW_INTERNAL_LIMIT`` (11), ``SW_FOLLOWS_COMMAND`` (12, cyclic modes: drive
follows the command value).

``State402`` enumerates the power states; ``decode_statusword(sw)`` returns
the state (or ``State402.UNKNOWN``) with the profile's masks;
``statusword_state_bits(state)`` the bits 0-6 that encode a state.

``Command402`` and ``decode_controlword(cw)`` turn a controlword into the
device-control command it encodes (bit 7 set -> FAULT_RESET, the rest is then
ignored).  ``transition(state, command, quick_stop_option) ->
(next_state, transition_number) | None`` is the profile's transition table
for commands (transitions 2-12, 15, 16; the automatic ones 0, 1, 12 on quick
stop completion, 13, 14 are the drive's business).
``controlword_toward(state, target)`` gives the next controlword a master
sends to walk from ``state`` toward ``target`` (None if no path or already
there).

``OperationMode`` (0x6060/0x6061 values), ``SUPPORTED_MODE_BITS`` (0x6502),
``QuickStopOption`` (0x605A), ``FaultReactionOption`` (0x605E),
``AbortConnectionOption`` (0x6007) and ``ErrorCode`` (EMCY / 0x603F codes
with the error-register bits they set, ``error_register_bits(code)``).
"""
from __future__ import annotations

import enum
from typing import Optional

# ------------------------------------------------------------ controlword
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2            # active low: 0 requests quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

CMD_SHUTDOWN = 0x0006
CMD_SWITCH_ON = 0x0007
CMD_DISABLE_OPERATION = 0x0007
CMD_ENABLE_OPERATION = 0x000F
CMD_SWITCH_ON_ENABLE_OPERATION = 0x000F
CMD_DISABLE_VOLTAGE = 0x0000
CMD_QUICK_STOP = 0x0002
CMD_FAULT_RESET = 0x0080

# ------------------------------------------------------------- statusword
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5            # 0 while quick stop is active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12


class State402(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"
    UNKNOWN = "UNKNOWN"


S = State402

# (mask, value) per state, from the profile (bits 0,1,2,3,5,6).
STATUSWORD_MASKS = {
    S.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    S.SWITCH_ON_DISABLED: (0x4F, 0x40),
    S.READY_TO_SWITCH_ON: (0x6F, 0x21),
    S.SWITCHED_ON: (0x6F, 0x23),
    S.OPERATION_ENABLED: (0x6F, 0x27),
    S.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    S.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    S.FAULT: (0x4F, 0x08),
}

# The bits 0..6 the emulated drive reports in each state (bit 4 "voltage
# enabled" is set whenever the power stage may be energised, bit 5 "quick
# stop" is 1 except in QUICK STOP ACTIVE).
_STATE_BITS = {
    S.NOT_READY_TO_SWITCH_ON: 0x00 | SW_QUICK_STOP,
    S.SWITCH_ON_DISABLED: 0x40 | SW_QUICK_STOP,
    S.READY_TO_SWITCH_ON: 0x21 | SW_VOLTAGE_ENABLED,
    S.SWITCHED_ON: 0x23 | SW_VOLTAGE_ENABLED,
    S.OPERATION_ENABLED: 0x27 | SW_VOLTAGE_ENABLED,
    S.QUICK_STOP_ACTIVE: 0x07 | SW_VOLTAGE_ENABLED,
    S.FAULT_REACTION_ACTIVE: 0x0F | SW_VOLTAGE_ENABLED,
    S.FAULT: 0x08,
}


def statusword_state_bits(state: State402) -> int:
    return _STATE_BITS[state]


def _decode_state_bits(statusword: int) -> State402:
    for state, (mask, value) in STATUSWORD_MASKS.items():
        if statusword & mask == value:
            return state
    return S.UNKNOWN


# Every mask lies in bits 0..6: the state of all 128 patterns, decoded once (the
# supervisor decodes every TPDO's statusword every cycle).
_STATE_OF_LOW_BITS = tuple(_decode_state_bits(bits) for bits in range(0x80))
assert all(mask < 0x80 for mask, _ in STATUSWORD_MASKS.values())


def decode_statusword(statusword: int) -> State402:
    return _STATE_OF_LOW_BITS[statusword & 0x7F]


# ---------------------------------------------------------- commands/table
class Command402(enum.Enum):
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"                      # == disable operation (0x07)
    ENABLE_OPERATION = "enable operation"        # == switch on + enable operation
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


def decode_controlword(controlword: int) -> Command402:
    """The device-control command of bits 0-3 and 7 (profile table)."""
    if controlword & CW_FAULT_RESET:
        return Command402.FAULT_RESET
    if not controlword & CW_ENABLE_VOLTAGE:
        return Command402.DISABLE_VOLTAGE            # 0xxx xx0x
    if not controlword & CW_QUICK_STOP:
        return Command402.QUICK_STOP                 # 0xxx x01x
    if not controlword & CW_SWITCH_ON:
        return Command402.SHUTDOWN                   # 0xxx x110
    if controlword & CW_ENABLE_OPERATION:
        return Command402.ENABLE_OPERATION           # 0xxx 1111
    return Command402.SWITCH_ON                      # 0xxx 0111


C = Command402
_TABLE: dict[tuple[State402, Command402], tuple[State402, int]] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): (S.SWITCHED_ON, 3),
    # "switch on + enable operation" from READY TO SWITCH ON: 3 then 4.
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 4),
    (S.SWITCHED_ON, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, C.SWITCH_ON): (S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, C.QUICK_STOP): (S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 12),
    (S.FAULT, C.FAULT_RESET): (S.SWITCH_ON_DISABLED, 15),
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 16),
}


class QuickStopOption(enum.IntEnum):
    """0x605A; 1..4 end in SWITCH ON DISABLED, 5..8 stay in QUICK STOP ACTIVE."""
    DISABLE_DRIVE = 0
    SLOW_DOWN_RAMP = 1
    QUICK_STOP_RAMP = 2
    CURRENT_LIMIT = 3
    VOLTAGE_LIMIT = 4
    SLOW_DOWN_RAMP_STAY = 5
    QUICK_STOP_RAMP_STAY = 6
    CURRENT_LIMIT_STAY = 7
    VOLTAGE_LIMIT_STAY = 8


class FaultReactionOption(enum.IntEnum):
    """0x605E."""
    DISABLE_DRIVE = 0
    SLOW_DOWN_RAMP = 1
    QUICK_STOP_RAMP = 2
    CURRENT_LIMIT = 3
    VOLTAGE_LIMIT = 4


class AbortConnectionOption(enum.IntEnum):
    """0x6007: reaction on loss of the master (heartbeat / RPDO timeout)."""
    NO_ACTION = 0
    FAULT = 1
    DISABLE_VOLTAGE = 2
    QUICK_STOP = 3


def transition(state: State402, command: Command402,
               quick_stop_option: int = QuickStopOption.QUICK_STOP_RAMP
               ) -> Optional[tuple[State402, int]]:
    """Next state and transition number for a command, None if not allowed."""
    result = _TABLE.get((state, command))
    if result is not None and result[1] == 16 and quick_stop_option < 5:
        return None          # 16 only exists when quick stop stays active (5..8)
    return result


# Path a master walks toward OPERATION ENABLED or SWITCH ON DISABLED.
_TOWARD = {
    S.OPERATION_ENABLED: {
        S.SWITCH_ON_DISABLED: CMD_SHUTDOWN,
        S.READY_TO_SWITCH_ON: CMD_SWITCH_ON,
        S.SWITCHED_ON: CMD_ENABLE_OPERATION,
        S.QUICK_STOP_ACTIVE: CMD_DISABLE_VOLTAGE,
        S.FAULT: CMD_FAULT_RESET,
    },
    S.SWITCHED_ON: {
        S.SWITCH_ON_DISABLED: CMD_SHUTDOWN,
        S.READY_TO_SWITCH_ON: CMD_SWITCH_ON,
        S.OPERATION_ENABLED: CMD_DISABLE_OPERATION,
        S.QUICK_STOP_ACTIVE: CMD_DISABLE_VOLTAGE,
        S.FAULT: CMD_FAULT_RESET,
    },
    S.READY_TO_SWITCH_ON: {
        S.SWITCH_ON_DISABLED: CMD_SHUTDOWN,
        S.SWITCHED_ON: CMD_SHUTDOWN,
        S.OPERATION_ENABLED: CMD_SHUTDOWN,
        S.QUICK_STOP_ACTIVE: CMD_DISABLE_VOLTAGE,
        S.FAULT: CMD_FAULT_RESET,
    },
    S.SWITCH_ON_DISABLED: {
        S.READY_TO_SWITCH_ON: CMD_DISABLE_VOLTAGE,
        S.SWITCHED_ON: CMD_DISABLE_VOLTAGE,
        S.OPERATION_ENABLED: CMD_DISABLE_VOLTAGE,
        S.QUICK_STOP_ACTIVE: CMD_DISABLE_VOLTAGE,
        S.FAULT: CMD_FAULT_RESET,
    },
}


def controlword_toward(state: State402, target: State402) -> Optional[int]:
    """Next controlword to send to move from ``state`` toward ``target``.

    Supported targets: OPERATION ENABLED, SWITCHED ON, READY TO SWITCH ON,
    SWITCH ON DISABLED.  From FAULT the answer is the fault-reset command: the
    caller must have sent a controlword with bit 7 clear before (rising edge).
    """
    if state == target:
        return None
    return _TOWARD.get(target, {}).get(state)


# ------------------------------------------------------------------ modes
class OperationMode(enum.IntEnum):
    NO_MODE = 0
    PROFILED_POSITION = 1
    VELOCITY = 2
    PROFILED_VELOCITY = 3
    PROFILED_TORQUE = 4
    HOMING = 6
    INTERPOLATED_POSITION = 7
    CYCLIC_SYNCHRONOUS_POSITION = 8
    CYCLIC_SYNCHRONOUS_VELOCITY = 9
    CYCLIC_SYNCHRONOUS_TORQUE = 10


def supported_mode_bit(mode: int) -> int:
    """Bit of 0x6502 for a (positive) mode of operation."""
    return {1: 0x1, 2: 0x2, 3: 0x4, 4: 0x8, 6: 0x20, 7: 0x40, 8: 0x80,
            9: 0x100, 10: 0x200}.get(mode, 0)


SUPPORTED_MODE_BITS = supported_mode_bit(OperationMode.CYCLIC_SYNCHRONOUS_TORQUE)


# ------------------------------------------------------------ error codes
class ErrorCode(enum.IntEnum):
    """EMCY / 0x603F codes used by the emulated drive (CiA 301 / CiA 402)."""
    NO_ERROR = 0x0000                 # "error reset" EMCY
    GENERIC = 0x1000
    CONTINUOUS_OVERCURRENT = 0x2310
    EXCESS_TEMPERATURE_DRIVE = 0x4310
    INCREMENTAL_SENSOR_1 = 0x7305
    COMMUNICATION = 0x8100            # generic: NMT left OPERATIONAL while enabled
    HEARTBEAT_ERROR = 0x8130          # life guard / heartbeat consumer timeout
    PDO_LENGTH_ERROR = 0x8210         # PDO not processed due to length error
    PDO_LENGTH_EXCEEDED = 0x8220
    UNEXPECTED_SYNC_LENGTH = 0x8240
    RPDO_TIMEOUT = 0x8250


_REGISTER_BITS = {
    0x2: 0x02,   # current
    0x3: 0x04,   # voltage
    0x4: 0x08,   # temperature
    0x8: 0x10,   # communication
}


def error_register_bits(error_code: int) -> int:
    """Error register 0x1001 bits an error code sets (always incl. generic)."""
    if error_code == 0:
        return 0
    bits = 0x01 | _REGISTER_BITS.get(error_code >> 12, 0)
    if error_code >> 12 == 0x7:
        bits |= 0x20   # additional modules / sensor -> device profile specific
    return bits

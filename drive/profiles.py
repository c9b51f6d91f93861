"""``ProfiledDrive``: an emulated drive with the quirks of a real one (``protocol.profiles``).

The quirks run on the wall clock (``clock``, default ``time.monotonic``), since a real
drive's boot and state changes take real time whatever the master's cycle: a rig pumped
in lockstep calls ``poll()`` while the master waits, so a drive that is silent (booting)
still comes alive on time.

- boot delay: after power-on or an NMT reset the drive is deaf and mute for
  ``boot_delay_s``, then sends its boot-up message;
- NOT READY TO SWITCH ON for ``not_ready_s`` after power-on (transition 1 then);
- FAULT at power-on with ``boot_fault_code`` (0x603F, 0x1001, 0x1003 and an EMCY), cleared
  by a fault reset;
- each state change a controlword asks for takes effect ``transition_s`` later (a later
  controlword during that time replaces the pending one);
- 0x607E polarity: bit 7 negates the position the drive reports, bit 6 the torque (its
  command and its actual value) against the motor's;
- 0x6076 and 0x608F:1 of the profile (set through ``DriveConfig``), 0x1018:1..3;
- TPDOs held back by up to ``tpdo_jitter_s`` after their SYNC.
"""
from __future__ import annotations

import random
import time
from typing import Callable, Optional

import can
import numpy as np

from redundant_hil.protocol import cia402 as p402
from redundant_hil.protocol.cia301 import NmtCommand
from redundant_hil.protocol.cia402 import Command402, State402
from redundant_hil.protocol.profiles import IDEAL, POLARITY_POSITION, POLARITY_VELOCITY, DriveProfile

from redundant_hil.drive.config import DriveConfig
from redundant_hil.drive.emulated import EmulatedDrive


def config_for(profile: DriveProfile, **config) -> DriveConfig:
    """``DriveConfig(**config)`` with the profile's units: rated torque scaled, its encoder."""
    if profile.rated_torque_scale != 1.0:
        config["rated_torque_nm"] = config.get("rated_torque_nm", 1.0) * profile.rated_torque_scale
    if profile.encoder_counts_per_rev is not None:
        config["encoder_counts_per_rev"] = profile.encoder_counts_per_rev
    return DriveConfig(**config)


class ProfiledDrive(EmulatedDrive):
    def __init__(self, config: DriveConfig, send: Callable[[can.Message], None], profile: DriveProfile = IDEAL,
                 consumer_clock: Optional[Callable[[], float]] = None, clock: Callable[[], float] = time.monotonic):
        self.profile = profile
        self.clock = clock
        self._rng_quirks = random.Random(config.node_id)
        self._booting_until: Optional[float] = None  # deaf and mute until then
        self._boot_action: Optional[Callable[[], None]] = None
        self._ready_wall_s: Optional[float] = None  # NOT READY until then
        self._pending_cw: Optional[tuple[int, float]] = None  # (controlword, due)
        self._held_tpdos: list[tuple[float, can.Message]] = []
        self._booted_once = False
        super().__init__(config, send, consumer_clock)

    # -- identity and defaults ---------------------------------------------------
    def _load_defaults(self, communication_only: bool) -> None:
        super()._load_defaults(communication_only)
        for sub, value in enumerate(self.profile.identity, start=1):
            self._values[(0x1018, sub)] = value
        if not communication_only:
            self._values[(0x607E, 0)] = self.profile.polarity

    # -- boot --------------------------------------------------------------------
    def start(self, now_s: float = 0.0) -> None:
        if self._started:
            return
        self._started = True
        self._after_boot_delay(lambda: self._power_on(self._now_s))

    def _after_boot_delay(self, action: Callable[[], None]) -> None:
        if self.profile.boot_delay_s <= 0:
            action()
            return
        self._booting_until = self.clock() + self.profile.boot_delay_s
        self._boot_action = action

    def _power_on(self, now_s: float) -> None:
        super()._power_on(now_s)
        p = self.profile
        if p.not_ready_s > 0 and self._state is State402.SWITCH_ON_DISABLED:
            self._state = State402.NOT_READY_TO_SWITCH_ON
            self._ready_wall_s = self.clock() + p.not_ready_s
        if p.boot_fault_code and not self._booted_once:
            self._fault(p.boot_fault_code)
        self._booted_once = True

    def _on_nmt(self, msg: can.Message) -> None:
        data = msg.data
        if len(data) == 2 and data[1] in (0, self.node_id) and data[0] in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._after_boot_delay(lambda: EmulatedDrive._on_nmt(self, msg))
            return
        super()._on_nmt(msg)

    # -- the wall clock ------------------------------------------------------------
    def poll(self) -> None:
        """Apply what is due on the wall clock (boot-up, readiness, state changes, TPDOs)."""
        now = self.clock()
        if self._booting_until is not None:
            if now < self._booting_until:
                return
            action, self._booting_until, self._boot_action = self._boot_action, None, None
            action()
        if self._ready_wall_s is not None and now >= self._ready_wall_s:
            self._ready_wall_s = None
            if self._state is State402.NOT_READY_TO_SWITCH_ON:
                self._set_state(State402.SWITCH_ON_DISABLED)  # transition 1
        if self._pending_cw is not None and now >= self._pending_cw[1]:
            cw, self._pending_cw = self._pending_cw[0], None
            EmulatedDrive._on_controlword(self, cw)
        if self._held_tpdos:
            due = [m for t, m in self._held_tpdos if t <= now]
            self._held_tpdos = [(t, m) for t, m in self._held_tpdos if t > now]
            for m in due:
                self._send(m)

    def on_message(self, msg: can.Message, now_s: float) -> None:
        if not self._started:
            self.start(now_s)
        self.poll()
        if self._booting_until is not None:
            self.counters.rx_while_powered_off += 1
            return
        super().on_message(msg, now_s)

    def on_frame_for_others(self, now_s: float) -> None:
        self.poll()
        super().on_frame_for_others(now_s)

    def tick(self, now_s: float) -> None:
        self.poll()
        if self._booting_until is not None:
            return
        if self._ready_wall_s is not None:  # readiness is the profile's, on the wall clock
            ready_at, self._ready_at_s = self._ready_at_s, float("inf")
            super().tick(now_s)
            self._ready_at_s = ready_at
            return
        super().tick(now_s)

    # -- state changes take time -----------------------------------------------------
    def _on_controlword(self, cw: int) -> None:
        if not self.profile.transitions_timed:
            super()._on_controlword(cw)
            return
        if self._pending_cw is not None:
            self._values[(0x6040, 0)] = cw
            self._pending_cw = (cw, self._pending_cw[1])
            return
        if self._asks_transition(cw):
            self._values[(0x6040, 0)] = cw
            lo, hi = self.profile.transition_s
            self._pending_cw = (cw, self.clock() + self._rng_quirks.uniform(lo, hi))
            return
        super()._on_controlword(cw)

    def _asks_transition(self, cw: int) -> bool:
        command = p402.decode_controlword(cw)
        if command is Command402.FAULT_RESET:
            return self._state is State402.FAULT and not self._controlword & p402.CW_FAULT_RESET
        return p402.transition(self._state, command, self._values[(0x605A, 0)]) is not None

    # -- polarity ----------------------------------------------------------------------
    def _polarity(self) -> int:
        return int(self._values.get((0x607E, 0), 0))

    def set_encoder(self, position_counts: int) -> None:
        super().set_encoder(-position_counts if self._polarity() & POLARITY_POSITION else position_counts)

    def advance(self, dt_s: float) -> float:
        tau = super().advance(dt_s)
        return -tau if self._polarity() & POLARITY_VELOCITY else tau

    def advance_period_into(self, out: np.ndarray, dt_s: float) -> None:
        if self._polarity() & POLARITY_VELOCITY:
            EmulatedDrive.advance_period_into(self, out, dt_s)  # calls self.advance per step when not closed form
            if self._last_closed_form:
                np.negative(out, out=out)
            return
        super().advance_period_into(out, dt_s)

    def _free_lag_period(self, out: np.ndarray, dt_s: float) -> bool:
        self._last_closed_form = super()._free_lag_period(out, dt_s)
        return self._last_closed_form

    _last_closed_form = False

    # -- TPDO jitter ---------------------------------------------------------------------
    def _tx(self, msg: can.Message) -> None:
        jitter = self.profile.tpdo_jitter_s
        if jitter > 0 and 0x180 <= msg.arbitration_id < 0x500 and msg.arbitration_id & 0x7F == self.node_id:
            if self._powered_off:
                return
            msg.timestamp = self._now_s
            self._held_tpdos.append((self.clock() + self._rng_quirks.uniform(0.0, jitter), msg))
            return
        super()._tx(msg)

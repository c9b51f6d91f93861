"""The supervisor's modes: REDUNDANT (preload on every mesh), DEGRADED (a line lost),
SAFE_STOP (a controlled stop), and the event of a change."""
from __future__ import annotations

from typing import NamedTuple

REDUNDANT, DEGRADED, SAFE_STOP = "REDUNDANT", "DEGRADED", "SAFE_STOP"


class LazyText:
    """Text for the operator, formatted when first read (``str``), not where it is made:
    a failure's cycle makes its detections' and events' texts, and formatting them there
    (numbers, hex) cost 10-15 us of code that runs once per run. ``args`` are values taken
    then (numbers, strings, fresh lists, other ``LazyText``), never arrays that change later."""

    __slots__ = ("_template", "_args", "_text")

    def __init__(self, template: str, *args):
        self._template, self._args, self._text = template, args, None

    def __str__(self) -> str:
        if self._text is None:
            self._text = self._template.format(*self._args)
        return self._text

    def __repr__(self) -> str:
        return repr(str(self))


class LazyValue:
    """A number in a ``LazyText``, computed when the text is formatted: ``fn(*args)``, from
    values taken when it is made (as LazyText's own ``args``)."""

    __slots__ = ("_fn", "_args")

    def __init__(self, fn, *args):
        self._fn, self._args = fn, args

    def __format__(self, spec: str) -> str:
        return format(self._fn(*self._args), spec)


class ModeEvent(NamedTuple):
    """A change of mode (or of how the mode is kept): when, the new mode, its cause, the
    line and node concerned (None: none), why (read as ``detail``). A named tuple, as
    ``fdir.Detection``: made in the isolation cycle."""
    t_s: float
    mode: str
    cause: str
    actuator: int | None  # line index (0-based), None for none
    node_id: int | None
    reason: str | LazyText = ""

    @property
    def detail(self) -> str:
        return str(self.reason)

    def as_dict(self) -> dict:
        return {"t_s": self.t_s, "mode": self.mode, "cause": self.cause, "actuator": self.actuator,
                "node_id": self.node_id, "detail": self.detail}

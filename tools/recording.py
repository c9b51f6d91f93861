"""Run recording: CAN traffic, per-cycle signals and events of one run, in one folder.

A run folder holds

- ``run.json``      -- what was recorded (joint and line names, file names, whether the run was closed cleanly);
- ``signals.csv``   -- one row per control cycle (see :data:`RunRecorder.columns`);
- ``events.jsonl``  -- one JSON object per line: ``{"kind": ..., "t_s": ..., **fields}``;
- ``can.log``       -- CAN traffic written by python-can's writer for the file's extension
  (``.log``, ``.asc``, ``.blf``, ``.csv``, ...) and readable by ``can.LogReader``.

Nothing written is lost when the run fails: events are flushed as they come, signals and CAN
traffic at least every ``flush_rows`` cycles or ``flush_interval_s`` seconds of wall time, at
every event, and in :meth:`RunRecorder.close`, which the context manager also calls on exceptions
(and an ``atexit`` hook calls if the recorder was never closed).  When the process is killed
outright, what was flushed before stays readable (see docs/logs.md, including the .blf caveat).

Usage::

    with RunRecorder(folder, mech.joint_names, [l.name for l in mech.lines]) as rec:
        notifier = can.Notifier(bus, [rec.listener])     # or call rec.on_frame(msg) yourself
        ...
        rec.record_cycle(t, mode, q_ref, q, tau, xi, xi_lo, xi_hi, contact, mesh)
        rec.event("fault_injected", t, actuator=2, fault="torque_loss")

    run = RunRecorder.load(folder)        # RunData: signals (dict of numpy arrays) and events
"""
from __future__ import annotations

import atexit
import enum
import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import can
import numpy as np

from .canlog import DEFAULT_CHANNEL, CanLog

SIGNALS_FILE = "signals.csv"
EVENTS_FILE = "events.jsonl"
META_FILE = "run.json"
FORMAT_VERSION = 1

#: Supervisor modes in order of severity (used for colours in plots; other strings are allowed).
MODES = ("REDUNDANT", "DEGRADED", "SAFE_STOP")

_FLOAT = "%.9g"   # 9 significant digits: nrad on radians, far below any sensor resolution
_TIME = "%.6f"    # µs resolution on the run clock
_BAD_NAME_CHARS = set(',"\r\n')


def _check_names(names: Sequence[str], what: str) -> tuple[str, ...]:
    out = tuple(str(x) for x in names)
    if not out:
        raise ValueError(f"{what}: expected at least one name")
    if len(set(out)) != len(out):
        raise ValueError(f"{what}: names must be unique, got {list(out)}")
    for name in out:
        if not name or name != name.strip() or _BAD_NAME_CHARS & set(name):
            raise ValueError(
                f"{what}: bad name {name!r}: expected a non-empty name without commas, quotes, "
                "line breaks or surrounding spaces"
            )
    return out


def signal_columns(joint_names: Sequence[str], line_names: Sequence[str]) -> list[str]:
    """Column names of signals.csv, in file order."""
    cols = ["t_s", "mode"]
    cols += [f"q_ref_{j}" for j in joint_names]
    cols += [f"q_{j}" for j in joint_names]
    cols += [f"tau_{j}_nm" for j in joint_names]
    cols += [f"xi_{l}_nm" for l in line_names]
    cols += [f"xi_lo_{l}_nm" for l in line_names]
    cols += [f"xi_hi_{l}_nm" for l in line_names]
    cols += [f"contact_{l}" for l in line_names]
    cols += [f"mesh_{l}_nm" for l in line_names]
    return cols


def _json_default(obj: Any) -> Any:
    """JSON for the values supervisors and scenarios typically put in events."""
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    return str(obj)


def _clean_floats(obj: Any) -> Any:
    """JSON-ready values: numpy to Python, enums by name, NaN/inf as null (not valid JSON)."""
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _clean_floats(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean_floats(v) for v in obj]
    return obj


def _mode_text(mode: Any) -> str:
    if isinstance(mode, enum.Enum):      # before str: str(Mode.X) of a (str, Enum) is "Mode.X"
        text = mode.name
    elif isinstance(mode, str):
        text = str.__str__(mode)
    else:
        text = str(mode)
    if _BAD_NAME_CHARS & set(text):
        raise ValueError(f"mode {text!r}: must not contain commas, quotes or line breaks")
    return text


class _FrameListener(can.Listener):
    """The recorder's CAN part as a python-can listener (for ``can.Notifier``).

    ``stop()`` (which ``Notifier.stop()`` calls) only flushes: the recorder closes the file.
    """

    def __init__(self, recorder: "RunRecorder") -> None:
        self._recorder = recorder

    def on_message_received(self, msg: can.Message) -> None:
        self._recorder.on_frame(msg)

    def stop(self) -> None:
        self._recorder.flush()


class RunRecorder:
    """Records one run into ``folder``; see the module docstring.

    :param folder: created if missing; existing files of the same names are overwritten.
    :param joint_names: n joint names (columns ``q_<joint>`` ...).
    :param line_names: k transmission-line / drive names (columns ``xi_<line>_nm`` ...).
    :param can_log: the CAN log: a file name (inside ``folder``) or a path with a folder (used as
        given); its extension picks python-can's writer (``tools.canlog``); ``None`` records no
        CAN traffic.
    :param channel: the channel name every logged frame carries (``can0``).
    :param start_epoch_s: the wall-clock time (Unix seconds) of run time 0: frames logged with a
        run time ``t_s`` get the timestamp ``start_epoch_s + t_s`` (None: the run clock itself).
    :param flush_rows: flush signals and CAN log at least every this many cycles ...
    :param flush_interval_s: ... and at least every this many seconds of wall time.
    """

    def __init__(
        self,
        folder: Path | str,
        joint_names: Sequence[str],
        line_names: Sequence[str],
        can_log: str | Path | None = "can.log",
        *,
        channel: str = DEFAULT_CHANNEL,
        start_epoch_s: float | None = None,
        flush_rows: int = 1000,
        flush_interval_s: float = 0.5,
    ) -> None:
        self.folder = Path(folder)
        self.joint_names = _check_names(joint_names, "joint_names")
        self.line_names = _check_names(line_names, "line_names")
        self.n = len(self.joint_names)
        self.k = len(self.line_names)
        self.columns = signal_columns(self.joint_names, self.line_names)
        self.flush_rows = max(1, int(flush_rows))
        self.flush_interval_s = float(flush_interval_s)
        self.rows = 0
        self.closed = False

        self.folder.mkdir(parents=True, exist_ok=True)
        n, k = self.n, self.k
        self._row_format = (
            ",".join([_TIME, "%s"] + [_FLOAT] * (3 * n + 3 * k) + ["%d"] * k + [_FLOAT] * k) + "\n"
        )
        self._pending: list[str] = []
        self._last_flush = time.monotonic()
        self._mode_obj: Any = object()
        self._mode_str = ""
        # on_frame may run on a can.Notifier thread, event() on any thread; record_cycle belongs
        # to the control loop (one thread), its rows are written under the lock in flush()
        self._lock = threading.RLock()

        self.start_epoch_s = start_epoch_s
        self.channel = channel
        self.can_log_path: Path | None = None
        self._can: CanLog | None = None
        self._signals = open(self.folder / SIGNALS_FILE, "w", encoding="utf-8", newline="")
        try:
            self._signals.write(",".join(self.columns) + "\n")
            self._signals.flush()
            self._events = open(self.folder / EVENTS_FILE, "w", encoding="utf-8", newline="\n")
            try:
                if can_log is not None:
                    path = Path(can_log)
                    self.can_log_path = self.folder / path if path.name == str(can_log) else path
                    self._can = CanLog(self.can_log_path, channel, start_epoch_s, self.flush_interval_s)
            except BaseException:
                self._events.close()
                raise
        except BaseException:
            self._signals.close()
            raise
        #: A ``can.Listener`` feeding :meth:`on_frame` (give it to ``can.Notifier``).
        self.listener: can.Listener = _FrameListener(self)

        self._write_meta(complete=False, error=None)
        atexit.register(self.close)

    # ------------------------------------------------------------------ recording

    def record_cycle(
        self,
        t_s: float,
        mode: Any,
        q_ref: Sequence[float],
        q: Sequence[float],
        tau_nm: Sequence[float],
        xi_nm: Sequence[float],
        xi_lower_nm: Sequence[float],
        xi_upper_nm: Sequence[float],
        contact: Sequence[int],
        mesh_torque_nm: Sequence[float],
    ) -> None:
        """One row of signals.csv.  Arrays of n (joints) and k (lines) values; mesh may be NaN.

        Call it from one thread (the control loop).
        """
        if self.closed:
            raise ValueError(f"record_cycle: the recorder of {self.folder} is closed")
        if mode is not self._mode_obj:
            self._mode_str = _mode_text(mode)
            self._mode_obj = mode
        n, k = self.n, self.k
        if not (len(q_ref) == len(q) == len(tau_nm) == n) or not (
            len(xi_nm) == len(xi_lower_nm) == len(xi_upper_nm) == len(contact) == len(mesh_torque_nm) == k
        ):
            raise ValueError(
                f"record_cycle: expected {n} joint values (q_ref, q, tau) and {k} line values "
                f"(xi, xi_lower, xi_upper, contact, mesh), got "
                f"{[len(q_ref), len(q), len(tau_nm)]} and "
                f"{[len(xi_nm), len(xi_lower_nm), len(xi_upper_nm), len(contact), len(mesh_torque_nm)]}"
            )
        try:   # fast path: numpy arrays
            values = (
                t_s, self._mode_str, *q_ref.tolist(), *q.tolist(), *tau_nm.tolist(), *xi_nm.tolist(),
                *xi_lower_nm.tolist(), *xi_upper_nm.tolist(), *contact.tolist(), *mesh_torque_nm.tolist(),
            )
        except AttributeError:   # lists, tuples
            values = (t_s, self._mode_str) + tuple(
                v for a in (q_ref, q, tau_nm, xi_nm, xi_lower_nm, xi_upper_nm, contact, mesh_torque_nm)
                for v in np.asarray(a).tolist()
            )
        self._pending.append(self._row_format % values)
        self.rows += 1
        if len(self._pending) >= self.flush_rows or time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def on_frame(self, msg: can.Message, t_s: float | None = None, is_rx: bool | None = None) -> None:
        """Log one CAN frame (sent or received) to the CAN log (thread-safe).

        ``t_s``, when given, is the frame's run time: it is logged at ``start_epoch_s + t_s``
        (strictly after the frame before, see ``tools.canlog``), so that the CAN log and
        signals.csv share one time axis; ``is_rx`` the direction seen by the logging node.
        ``msg`` is not modified.
        """
        if self._can is None or self.closed:
            return
        self._can.write(msg, t_s, is_rx)

    @property
    def frames(self) -> int:
        """CAN frames logged so far."""
        return 0 if self._can is None else self._can.frames

    def event(self, kind: str, t_s: float, **fields: Any) -> None:
        """One line of events.jsonl, flushed at once (signals and CAN log are flushed with it)."""
        line = event_line(kind, t_s, **fields)
        with self._lock:
            if self.closed:
                raise ValueError(f"event {kind!r}: the recorder of {self.folder} is closed")
            self._events.write(line + "\n")
            self._events.flush()
            self.flush()

    def flush(self) -> None:
        """Write pending signal rows and push file buffers to the OS (CAN log included)."""
        with self._lock:
            if self.closed:
                return
            if self._pending:
                self._signals.write("".join(self._pending))
                self._pending.clear()
            self._signals.flush()
            self._last_flush = time.monotonic()
            if self._can is not None:
                self._can.flush()

    # ------------------------------------------------------------------ closing

    def close(self, error: BaseException | str | None = None) -> None:
        """Flush and close every file; idempotent.  ``error`` is noted in run.json."""
        with self._lock:
            if self.closed:
                return
            try:
                self.flush()
            finally:
                self.closed = True
                atexit.unregister(self.close)
                self._signals.close()
                self._events.close()
                if self._can is not None:
                    self._can.close()
                if isinstance(error, BaseException):
                    error = f"{type(error).__name__}: {error}"
                self._write_meta(complete=True, error=error)

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(error=exc)

    def _can_log_in_meta(self) -> str:
        """The CAN log's name when it lies in the run folder, else its absolute path."""
        path = self.can_log_path
        return path.name if path.parent.resolve() == self.folder.resolve() else str(path.resolve())

    def _write_meta(self, complete: bool, error: str | None) -> None:
        meta = {
            "format_version": FORMAT_VERSION,
            "joint_names": list(self.joint_names),
            "line_names": list(self.line_names),
            "signals": SIGNALS_FILE,
            "events": EVENTS_FILE,
            "can_log": None if self.can_log_path is None else self._can_log_in_meta(),
            "can_channel": None if self._can is None else self.channel,
            "start_epoch_s": self.start_epoch_s,
            "rows": self.rows,
            "frames": self.frames,
            "closed": complete,
            "error": error,
        }
        tmp = self.folder / (META_FILE + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        tmp.replace(self.folder / META_FILE)

    # ------------------------------------------------------------------ loading

    @staticmethod
    def load(folder: Path | str) -> "RunData":
        """Read a run folder back (also one left by a run that was killed)."""
        return load_run(folder)


def event_line(kind: str, t_s: float, **fields: Any) -> str:
    """One events.jsonl record: ``{"kind": ..., "t_s": ..., **fields}`` (non-finite floats as strings)."""
    record = {"kind": str(kind), "t_s": float(t_s), **fields}
    return json.dumps(_clean_floats(record), default=_json_default, allow_nan=False)


class EventLog:
    """An events.jsonl file alone (a process with no per-cycle signals: `hil supervisor`):
    each event a line, flushed as it comes, so a killed process leaves every event before."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self._file = open(self.path, "w", encoding="utf-8")

    def write(self, kind: str, t_s: float, **fields: Any) -> None:
        if not self._file.closed:
            self._file.write(event_line(kind, t_s, **fields) + "\n")
            self._file.flush()

    def close(self) -> None:
        self._file.close()


# ---------------------------------------------------------------------- reading back


@dataclass
class RunData:
    """A run folder read back.

    ``signals`` maps column names of signals.csv to numpy arrays (``mode`` is an array of str,
    ``contact_*`` are int arrays, the rest float); ``events`` is the list of event dicts.
    """

    folder: Path
    joint_names: tuple[str, ...]
    line_names: tuple[str, ...]
    signals: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        return self.signals["t_s"]

    @property
    def mode(self) -> np.ndarray:
        return self.signals["mode"]

    def __len__(self) -> int:
        return len(self.signals["t_s"])

    def joints(self, template: str) -> np.ndarray:
        """Stack per-joint columns as (rows, n), e.g. ``joints("q_{}")``, ``joints("tau_{}_nm")``."""
        return np.column_stack([self.signals[template.format(j)] for j in self.joint_names])

    def lines(self, template: str) -> np.ndarray:
        """Stack per-line columns as (rows, k), e.g. ``lines("xi_{}_nm")``, ``lines("contact_{}")``."""
        return np.column_stack([self.signals[template.format(l)] for l in self.line_names])

    def events_of(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("kind") == kind]

    @property
    def can_log_path(self) -> Path | None:
        name = self.meta.get("can_log")
        return None if not name else self.folder / name

    def can_messages(self) -> Iterator[can.Message]:
        """The CAN log read back through ``can.LogReader`` (nothing if no CAN log was kept)."""
        path = self.can_log_path
        if path is None or not path.exists():
            return iter(())
        return iter(can.LogReader(path))


def _complete_lines(text: str) -> list[str]:
    """Lines of a file, without a last line cut short by a kill (no trailing newline)."""
    lines = text.split("\n")
    lines.pop()   # "" after a final newline, or a partial line
    return lines


def load_run(folder: Path | str) -> RunData:
    folder = Path(folder)
    meta_path = folder / META_FILE
    meta: dict[str, Any] = json.loads(meta_path.read_text(encoding="utf-8")) if meta_path.exists() else {}

    lines = _complete_lines((folder / SIGNALS_FILE).read_text(encoding="utf-8"))
    if not lines:
        raise ValueError(f"{folder / SIGNALS_FILE}: empty file (no header)")
    header = lines[0].split(",")
    if "mode" not in header or "t_s" not in header:
        raise ValueError(f"{folder / SIGNALS_FILE}: header lacks t_s/mode columns: {header[:4]}...")
    body = [line for line in lines[1:] if line]
    mode_col = header.index("mode")
    numeric = [i for i, name in enumerate(header) if i != mode_col]
    try:   # fast path: numpy's C parser
        if not body:
            raise ValueError("no rows")
        values = np.loadtxt(body, delimiter=",", usecols=numeric, dtype=float, ndmin=2)
        modes = [line.split(",", mode_col + 1)[mode_col] for line in body]
    except ValueError:   # empty, or a malformed row somewhere: keep the rows that have every field
        rows = [r for r in (line.split(",") for line in body) if len(r) == len(header)]
        values = np.array([[float(r[i]) for i in numeric] for r in rows], dtype=float).reshape(len(rows), len(numeric))
        modes = [r[mode_col] for r in rows]

    signals: dict[str, np.ndarray] = {}
    for i, name in enumerate(header):
        if i == mode_col:
            signals[name] = np.array(modes, dtype=str)
            continue
        col = values[:, numeric.index(i)]
        signals[name] = col.astype(int) if name.startswith("contact_") else col.copy()

    joint_names = tuple(meta.get("joint_names") or [c[2:] for c in header if c.startswith("q_") and not c.startswith("q_ref_")])
    line_names = tuple(meta.get("line_names") or [c[len("contact_"):] for c in header if c.startswith("contact_")])

    events: list[dict[str, Any]] = []
    ev_path = folder / EVENTS_FILE
    if ev_path.exists():
        for line in _complete_lines(ev_path.read_text(encoding="utf-8")):
            if line.strip():
                try:
                    events.append(json.loads(line))
                except json.JSONDecodeError:
                    continue   # a line cut short by a kill
    return RunData(folder, joint_names, line_names, signals, events, meta)

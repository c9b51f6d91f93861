"""The run plot: the picture a controls engineer looks at first.

``plot_run(folder_or_run, out_png)`` draws, on one shared time axis,

1. joint tracking: q_ref (wide, light) and q (thin) per joint [rad];
2. tracking error q - q_ref per joint [mrad];
3. one panel per drive line: commanded torque xi [N·m] inside its allocation bounds
   (lower/upper incl. preload margin, shaded);
4. contact state per line: + flank / - flank / gap, contact losses marked;

with the supervisor mode as coloured bands behind every panel (REDUNDANT / DEGRADED /
SAFE_STOP) and vertical markers at faults and at detections / mode changes.

Uses matplotlib's Agg canvas directly (no pyplot, no display, no global figure state).
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from redundant_hil.tools.recording import MODES, RunData, RunRecorder

MODE_COLOURS = {"REDUNDANT": "#dff0d8", "DEGRADED": "#fde2b8", "SAFE_STOP": "#f6c6c6"}
OTHER_MODE_COLOUR = "#e3e3e3"
FAULT_COLOUR = "#c0392b"
DETECTION_COLOUR = "#6c3483"
CONTACT_COLOURS = {1: "#2b6cb0", -1: "#90cdf4", 0: "#e53e3e"}   # + flank, - flank, gap
CONTACT_LABELS = {1: "+ flank in contact", -1: "- flank in contact", 0: "gap (no contact)"}
_OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.005, 1.0), "fontsize": 9, "frameon": False}
MAX_POINTS = 4000   # per line on screen; 1600 px wide, so more only costs time


def _runs(values: np.ndarray) -> list[tuple[int, int, Any]]:
    """Run-length encoding: (start index, end index exclusive, value) of constant stretches."""
    if len(values) == 0:
        return []
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [len(values)]))
    return [(int(s), int(e), values[s]) for s, e in zip(starts, ends)]


def _decimate(t: np.ndarray, *ys: np.ndarray) -> tuple[np.ndarray, ...]:
    """Min/max decimation: keeps each bucket's extremes so that spikes stay visible."""
    n = len(t)
    if n <= MAX_POINTS:
        return (t, *ys)
    bucket = int(np.ceil(n / (MAX_POINTS // 2)))
    m = n // bucket * bucket
    out_t = np.repeat(t[:m:bucket], 2)
    out = []
    for y in ys:
        blocks = y[:m].reshape(-1, bucket)
        if np.isnan(blocks).any():
            with warnings.catch_warnings():      # all-NaN buckets stay NaN (a gap in the line)
                warnings.simplefilter("ignore", RuntimeWarning)
                lo, hi = np.nanmin(blocks, axis=1), np.nanmax(blocks, axis=1)
        else:
            lo, hi = blocks.min(axis=1), blocks.max(axis=1)
        out.append(np.column_stack((lo, hi)).ravel())
    if m < n:   # keep the tail exactly
        out_t = np.concatenate((out_t, t[m:]))
        out = [np.concatenate((o, y[m:])) for o, y in zip(out, ys)]
    return (out_t, *out)


def _mode_spans(run: RunData) -> list[tuple[float, float, str]]:
    """(t_start, t_end, mode) from the per-cycle mode column."""
    t, mode = run.t, run.mode
    if len(t) == 0:
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    spans = []
    for s, e, m in _runs(mode):
        t_end = float(t[e]) if e < len(t) else float(t[-1]) + dt
        spans.append((float(t[s]), t_end, str(m)))
    return spans


def _counted_losses(run: RunData) -> dict[str, int] | None:
    """Contact losses per line from the run's ``result`` event (summed over its phases), or None."""
    for ev in run.events_of("result"):
        phases = ev.get("contact_losses")
        if phases:
            return {name: int(sum(p.get(name, 0) for p in phases.values())) for name in run.line_names}
    return None


def _shorten(text: str, width: int) -> str:
    text = " ".join(str(text).splitlines())
    return text if len(text) <= width else text[: width - 1] + "…"


def _target(ev: dict[str, Any], line_names: Sequence[str]) -> str | None:
    """The drive/line an event is about: ``line``/``target``/``drive`` by name, or ``actuator`` as
    a 0-based line index (the supervisor's convention)."""
    for key in ("line", "target", "drive"):
        value = ev.get(key)
        if value is not None and value != "":
            return str(value)
    a = ev.get("actuator")
    if isinstance(a, int) and not isinstance(a, bool):
        return line_names[a] if 0 <= a < len(line_names) else f"actuator {a}"
    return None if a is None else str(a)


def _timeline(run: RunData) -> tuple[list[tuple[float, str]], list[tuple[float, str]]]:
    """Markers (time, label): faults, and detections / mode changes.

    Faults are ``fault_injected`` and ``fault_scheduled`` events (once per time and target).
    Detections are ``detection`` events; a mode change (``mode`` event whose mode differs from the
    previous one) right after a detection is merged into its label, otherwise it gets its own marker.
    Latencies not given in an event are measured from the last fault on the same target.
    """
    names = run.line_names
    faults: list[tuple[float, str | None, str]] = []
    seen = set()
    for ev in run.events:
        if ev.get("kind") in ("fault_injected", "fault_scheduled"):
            t, target = float(ev["t_s"]), _target(ev, names)
            if (round(t, 6), target) in seen:
                continue
            seen.add((round(t, 6), target))
            what = ev.get("fault") or ev.get("fault_kind") or ev.get("cause") or ""
            label = "fault" + (f" {target}" if target else "") + (f": {what}" if what else "")
            faults.append((t, target, label))
    faults.sort(key=lambda f: f[0])

    def latency_ms(t: float, target: str | None) -> float | None:
        before = [f for f in faults if f[0] <= t + 1e-9]
        same = [f for f in before if target is not None and f[1] == target]
        pick = same if target is not None else before
        return None if not pick else 1e3 * (t - pick[-1][0])

    detections: list[list] = []
    for ev in run.events_of("detection"):
        t, target = float(ev["t_s"]), _target(ev, names)
        lat = 1e3 * float(ev["latency_s"]) if ev.get("latency_s") is not None else latency_ms(t, target)
        label = "detected" + (f" {target}" if target else "") + (f" ({lat:.0f} ms)" if lat is not None else "")
        detections.append([t, label])
    previous = str(run.mode[0]) if len(run) else None
    for ev in run.events_of("mode"):
        mode = str(ev.get("mode"))
        if mode == previous:
            continue
        previous = mode
        t, target = float(ev["t_s"]), _target(ev, names)
        near = [d for d in detections if t - 0.002 <= d[0] <= t + 1e-9]
        if near:
            near[-1][1] += f" → {mode}"
            continue
        cause = ev.get("cause") or ""
        if cause.startswith("end"):  # the way out's brake after the last cycle, not a mode the run entered
            detections.append([t, "end of run: braking"])
            continue
        lat = latency_ms(t, target)
        label = mode + (f": {cause}" if cause else "") + (f" {target}" if target else "")
        if lat is not None:
            label += f" (+{lat:.0f} ms)"
        detections.append([t, label])
    detections.sort(key=lambda d: d[0])
    return [(t, label) for t, _, label in faults], [(t, label) for t, label in detections]


def plot_run(folder_or_loaded: Path | str | RunData, out_png: Path | str, title: str = "") -> Figure:
    """Write the run plot as a PNG (1600x1200 px) and return the matplotlib Figure.

    Axes, top to bottom: tracking, tracking error, one per drive line (xi with bounds), contact.
    """
    run = folder_or_loaded if isinstance(folder_or_loaded, RunData) else RunRecorder.load(folder_or_loaded)
    joints, lines = run.joint_names, run.line_names
    n, k = len(joints), len(lines)
    t = run.t
    t_end = float(t[-1]) if len(t) else 1.0
    t_start = float(t[0]) if len(t) else 0.0
    if 0.0 < t_start <= 0.05 * (t_end - t_start):
        t_start = 0.0          # runs whose first cycle is at t = period: start the axis at 0

    fig = Figure(figsize=(16, 12), dpi=100)
    FigureCanvasAgg(fig)
    heights = [2.2, 1.4] + [1.0] * k + [0.35 * k + 0.3]
    axes = fig.subplots(len(heights), 1, sharex=True, gridspec_kw={"height_ratios": heights, "hspace": 0.12})
    ax_q, ax_e, ax_xi, ax_c = axes[0], axes[1], list(axes[2:2 + k]), axes[-1]

    # --- mode bands behind everything
    spans = _mode_spans(run)
    for ax in axes:
        for t0, t1, mode in spans:
            ax.axvspan(t0, t1, color=MODE_COLOURS.get(mode, OTHER_MODE_COLOUR), zorder=0, lw=0)

    joint_colours = [f"C{i}" for i in range(n)]

    # --- 1. tracking
    for j, name in enumerate(joints):
        tt, q_ref, q = _decimate(t, run.signals[f"q_ref_{name}"], run.signals[f"q_{name}"])
        ax_q.plot(tt, q_ref, "-", color=joint_colours[j], lw=4.0, alpha=0.3, solid_capstyle="butt")
        ax_q.plot(tt, q, "-", color=joint_colours[j], lw=1.3, label=name)
    ax_q.set_ylabel("joint position\n[rad]")
    handles = [Line2D([], [], color=joint_colours[j], lw=1.6, label=name) for j, name in enumerate(joints)]
    handles += [Line2D([], [], color="k", lw=4.0, alpha=0.3, label="reference q_ref (wide)"),
                Line2D([], [], color="k", lw=1.3, label="measured q")]
    ax_q.legend(handles=handles, **_OUTSIDE)

    # --- 2. tracking error
    for j, name in enumerate(joints):
        err_mrad = 1e3 * (run.signals[f"q_{name}"] - run.signals[f"q_ref_{name}"])
        tt, e = _decimate(t, err_mrad)
        label = name
        if np.isfinite(err_mrad).any():
            label += f" (peak {np.nanmax(np.abs(err_mrad)):.3g} mrad)"
        ax_e.plot(tt, e, color=joint_colours[j], lw=1.2, label=label)
    ax_e.axhline(0.0, color="k", lw=0.6)
    ax_e.set_ylabel("tracking error\nq - q_ref [mrad]")
    ax_e.legend(**_OUTSIDE)

    # --- 3. drive torques with their bounds
    for i, (ax, name) in enumerate(zip(ax_xi, lines)):
        tt, xi, lo, hi = _decimate(t, run.signals[f"xi_{name}_nm"], run.signals[f"xi_lo_{name}_nm"],
                                   run.signals[f"xi_hi_{name}_nm"])
        ax.fill_between(tt, lo, hi, color="white", alpha=0.75, lw=0, zorder=1)
        ax.plot(tt, lo, color="#52606d", lw=0.8, zorder=2)
        ax.plot(tt, hi, color="#52606d", lw=0.8, zorder=2)
        ax.plot(tt, xi, color="k", lw=1.3, zorder=3)
        ax.axhline(0.0, color="k", lw=0.5, ls=":", zorder=2)
        ax.set_ylabel(f"ξ {name}\n[N·m]")
        if i == 0:
            ax.legend(handles=[Line2D([], [], color="k", lw=1.3, label="commanded ξ"),
                               Patch(fc="white", ec="#52606d", lw=0.8, label="allocation bounds\n(incl. preload)")],
                      **_OUTSIDE)

    # --- 4. contact state raster
    # The counts are the run's own (the plant's, after the start-up; the summary's and the
    # criteria's), when the run recorded them; else the losses seen in the sampled contact state.
    counted = _counted_losses(run)
    losses_per_line = []
    for i, name in enumerate(lines):
        c = run.signals[f"contact_{name}"]
        y = k - 1 - i
        for value in (1, -1, 0):
            segs = [(float(t[s]), (float(t[e]) if e < len(t) else t_end) - float(t[s]))
                    for s, e, v in _runs(np.sign(c)) if v == value]
            if segs:
                ax_c.broken_barh(segs, (y - 0.35, 0.7), facecolors=CONTACT_COLOURS[value], lw=0, zorder=2)
        # a loss: the line leaves the flank it was in contact with (into the gap, or straight
        # across it to the other flank within one cycle)
        loss_idx = np.flatnonzero((c[:-1] != 0) & (c[1:] != c[:-1])) + 1
        losses_per_line.append(counted[name] if counted else len(loss_idx))
        if len(loss_idx):
            ax_c.plot(t[loss_idx], np.full(len(loss_idx), y + 0.42), "v", color=CONTACT_COLOURS[0], ms=5,
                      mec="k", mew=0.4, zorder=3, clip_on=False)
    ax_c.set_yticks(range(k))
    ax_c.set_yticklabels([f"{name}: {nl} loss{'es' if nl != 1 else ''}"
                          for name, nl in zip(reversed(lines), reversed(losses_per_line))],
                         fontsize=9 if k <= 4 else 8)
    ax_c.set_ylim(-0.6, k - 0.4)
    ax_c.set_title("contact state per line", loc="left", fontsize=9, pad=2)
    contact_handles = [Patch(color=CONTACT_COLOURS[v], label=CONTACT_LABELS[v]) for v in (1, -1, 0)]
    contact_handles.append(Line2D([], [], ls="", marker="v", color=CONTACT_COLOURS[0], mec="k", mew=0.4,
                                  label="contact loss"))
    ax_c.legend(handles=contact_handles, **_OUTSIDE)
    ax_c.set_xlabel("time [s]")
    ax_c.set_xlim(t_start, t_end)

    # --- fault / detection markers across all panels, labelled on top
    faults, detections = _timeline(run)
    for ax in axes:
        for t_ev, _ in faults:
            ax.axvline(t_ev, color=FAULT_COLOUR, lw=1.4, ls="--", zorder=4)
        for t_ev, _ in detections:
            ax.axvline(t_ev, color=DETECTION_COLOUR, lw=1.4, ls=":", zorder=4)
    label_box = {"boxstyle": "round,pad=0.2", "fc": "white", "alpha": 0.9, "lw": 0.6}
    span = max(t_end - t_start, 1e-9)
    for t_ev, label, colour, right_side, row in ([(*f, FAULT_COLOUR, False, 0) for f in faults]
                                                 + [(*d, DETECTION_COLOUR, True, 1) for d in detections]):
        # faults on the lower row, left of their line; detections on the upper row, right of it;
        # flipped near the ends of the time axis so that labels stay inside the figure
        where = (t_ev - t_start) / span
        if where < 0.15:
            right_side = True
        elif where > 0.85:
            right_side = False
        ax_q.annotate(label, (t_ev, 1.0), xycoords=("data", "axes fraction"),
                      xytext=(4 if right_side else -4, 4 + 17 * row), textcoords="offset points",
                      ha="left" if right_side else "right", va="bottom", fontsize=9, color=colour,
                      bbox={**label_box, "ec": colour}, annotation_clip=False)
    if len(t) == 0:
        ax_q.text(0.5, 0.5, "no cycles recorded", transform=ax_q.transAxes, ha="center", va="center",
                  fontsize=14, color="#52606d")

    # --- mode legend and title
    seen = [m for m in MODES if any(s[2] == m for s in spans)]
    seen += sorted({s[2] for s in spans} - set(MODES))
    mode_handles = [Patch(color=MODE_COLOURS.get(m, OTHER_MODE_COLOUR), label=m) for m in seen]
    mode_handles += [Line2D([], [], color=FAULT_COLOUR, ls="--", lw=1.4, label="fault injected"),
                     Line2D([], [], color=DETECTION_COLOUR, ls=":", lw=1.4, label="detection / mode change")]
    fig.legend(handles=mode_handles, loc="upper left", bbox_to_anchor=(0.862, 0.995), ncol=1, fontsize=9,
               frameon=False)
    modes_seen = [s[2] for s in spans]
    if len(modes_seen) > 8:
        modes_seen = modes_seen[:7] + [f"… ({len(spans)} changes)"]
    summary = [f"modes: {' → '.join(modes_seen) or 'no cycles recorded'}",
               "contact losses: " + ", ".join(f"{name} {nl}" for name, nl in zip(lines, losses_per_line)),
               f"{len(faults)} fault{'s' if len(faults) != 1 else ''}"]
    fig.suptitle(_shorten(title or run.folder.name, 140), x=0.01, y=0.988, ha="left", va="top", fontsize=13,
                 fontweight="bold")
    fig.text(0.01, 0.958, _shorten("    |    ".join(summary), 220), ha="left", va="top", fontsize=10)
    for ax in axes:
        ax.grid(True, alpha=0.35, lw=0.6)
        ax.set_axisbelow(True)
    fig.subplots_adjust(left=0.075, right=0.86, top=0.9, bottom=0.05)

    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    return fig

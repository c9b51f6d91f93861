"""Detection quality of a campaign: false alarms, misses, isolation and latency as rates.

Each run carries, beside its result, an observability record (:class:`ObservabilityProbe`,
computed from the run itself): when, if ever, the injected fault could show to its
detector. :func:`quality_report` then classes every run:

* fault-free run: each isolation is a false alarm (per run and per hour of operation);
* fault run, by the first isolation at or after the onset (one before it is ``early``,
  a false alarm):

  - ``right``: the faulted actuator, the fault's own detector (``DETECTOR_OF``), within
    the class's budget (``LATENCY_BUDGET_CYCLES`` x period, or the scenario's
    ``max_detection_latency_s``), counted from when the fault became observable;
  - ``late``, ``wrong_class``, ``wrong_actuator``;
  - ``then_false``: right and within budget, but a healthy line isolated after it (a false
    alarm of the degraded machine; ``within_budget`` counts it, the isolation rate does not);
  - no isolation: ``not_observable`` when the fault never became observable by the
    criterion below, else ``missed``.

Observability criteria (from the run, against the detector's own threshold at the time):

* ``power_loss``, ``internal``: from the onset (the drive falls silent / reports it);
* ``torque_stuck``: from the first cycle on which the torque a healthy drive would report
  (the supervisor's lag model of the command, at the TPDO age taken and one SYNC either
  side) has been off the stuck torque (what the drive reports after the onset) by more than
  the detector's threshold (``torque_stuck_quanta`` quanta of 0x6077 plus
  ``torque_stuck_step_fraction`` of the last command step) for ``torque_stuck_cycles``
  cycles in a row: a torque stuck where the allocator keeps asking for it, or where a
  healthy drive's own lag would not have left it yet, cannot show;
* ``encoder_frozen``: from the first cycle on which the line's true motor angle has left
  the frozen reading by more than the detector's threshold
  (``Supervisor.frozen_threshold_counts``): a frozen encoder on a still line cannot show;
* ``torque_loss``: as the detector counts, from the first cycle on which the lost torque
  seen at the joints, |xi_j| |A_j|, has exceeded the floor and the commanded share
  (``Supervisor.torque_loss_floor_nm``) for ``torque_cycles`` cycles in a row, the last of
  them over the whole threshold, the model-error bound included
  (``Supervisor.torque_loss_threshold_nm``); dated from the first of those last
  ``torque_cycles``; only while the supervisor is REDUNDANT (the detector needs redundancy:
  a torque loss after another line's isolation cannot show).

Outputs (:func:`write_quality`): ``quality.json``, ``quality.md`` (tables), ``confusion.png``
(injected class x detected class) and, for the worst runs, ``replay/NAME.toml`` to run
again with ``hil run``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from redundant_hil.protocol import units
from redundant_hil.supervisor.modes import REDUNDANT

from .evaluation import ACTUATOR_FAULTS, LATENCY_BUDGET_CYCLES
from .scenario import DETECTOR_OF

OUTCOMES = ("right", "late", "then_false", "wrong_class", "wrong_actuator", "early", "missed", "not_observable")
QUALITY_JSON, QUALITY_MD, CONFUSION_PNG, REPLAY_DIR = "quality.json", "quality.md", "confusion.png", "replay"
WORST_RUNS = 20


def budget_s(sc, kind: str) -> float:
    """The detection budget of a fault class in ``sc`` (as the scenario evaluation takes it)."""
    return sc.criteria.max_detection_latency_s or LATENCY_BUDGET_CYCLES[kind] * sc.period_s


class ObservabilityProbe:
    """Fed like a recorder by the in-process run (``record_cycle`` after every supervisor
    step); reads the supervisor and the rig's plant truth to date when each injected
    actuator fault became observable (criteria in the module docstring)."""

    def __init__(self, sc, sv, rig):
        self.sc, self.sv, self.rig = sc, sv, rig
        names = [line.name for line in sc.mechanism.lines]
        self.faults = [f for f in sc.faults if f.kind in ACTUATOR_FAULTS]
        self.line = [names.index(f.target) for f in self.faults]
        self.observable_s: list[float | None] = [0.0 if f.kind in ("power_loss", "internal") else None for f in self.faults]
        self.observable_s = [f.at_s if v is not None else None for f, v in zip(self.faults, self.observable_s)]
        self._run = [0] * len(self.faults)  # consecutive cycles over the threshold
        self._ref: list[float | None] = [None] * len(self.faults)  # stuck torque / frozen angle (counts)
        self._quantum = [units.permille_to_torque_nm(1, line.rated_torque_nm) for line in sc.mechanism.lines]
        self._cpr = [line.encoder_counts_per_rev / (2 * math.pi) for line in sc.mechanism.lines]
        # As the supervisor's detectors saw them in the step just made: the lines healthy and
        # the command in effect before it (the step ends by isolating lines, commanding anew).
        self._healthy_before = np.ones(len(names), bool)
        self._applied_before = np.zeros(len(names))

    def event(self, kind: str, t_s: float, **fields) -> None:  # recorder interface
        pass

    def record_cycle(self, t_s, mode, *signals) -> None:
        fd = self.sv.config.fdir
        for n, f in enumerate(self.faults):
            if self.observable_s[n] is not None or t_s < f.at_s:
                continue
            j = self.line[n]
            if not self._healthy_before[j]:
                continue  # isolated (rightly or not) before it showed: nothing more to learn
            if f.kind == "torque_stuck":
                if t_s < f.at_s + 1.5 * self.sc.period_s:
                    continue  # the first TPDO after the onset was sampled before it
                if self._ref[n] is None:
                    self._ref[n] = float(self.sv.torque_actual[j])
                # As the detector compares (fdir.update_line_detectors): the torque a healthy
                # drive would report (the lag model, at the TPDO age taken and one SYNC either
                # side) against the stuck report, beyond quanta plus a share of the last step.
                lag, age = self.sv.lag, self.sv.timing.age_syncs
                expected = lag.by_age[max(age - 1, 0):age + 2, j]
                threshold = (fd.torque_stuck_quanta * self._quantum[j]
                             + fd.torque_stuck_step_fraction * abs(float(self._applied_before[j] - lag.by_age[1, j])))
                over = float(np.min(np.abs(expected - self._ref[n]))) > threshold
                need = fd.torque_stuck_cycles
            elif f.kind == "encoder_frozen":
                angle = float(self.rig.state.phi[j]) * self._cpr[j]
                if self._ref[n] is None:
                    self._ref[n] = angle
                over = abs(angle - self._ref[n]) > self.sv.frozen_threshold_counts(j)
                need = 1
            else:  # torque_loss, as the detector counts: over the floor, the last over the bound
                a = self.sv._a
                lost = abs(float(self.sv.xi_cmd[j])) * float(np.linalg.norm(a[:, j]))
                floor = self.sv.torque_loss_floor_nm(a)
                over = mode == REDUNDANT and lost > floor  # the detector needs redundancy
                need = fd.torque_cycles
            self._run[n] = self._run[n] + 1 if over else 0
            if self._run[n] >= need and (f.kind != "torque_loss" or lost > self.sv.torque_loss_threshold_nm(a, floor)):
                self.observable_s[n] = t_s - (need - 1) * self.sc.period_s
        self._healthy_before = self.sv.healthy.copy()
        self._applied_before = self.sv.lag.applied.copy()

    def summary(self) -> dict:
        return {"period_s": self.sc.period_s, "duration_s": self.sc.duration_s, "startup_s": self.sv.config.startup_s,
                "faults": [{"target": f.target, "kind": f.kind, "at_s": f.at_s, "budget_s": budget_s(self.sc, f.kind),
                            "observable_s": obs} for f, obs in zip(self.faults, self.observable_s)]}


# ---------------------------------------------------------------------------- classification
def classify(entry: dict) -> dict:
    """The detection outcome of one finished campaign entry (module docstring)."""
    result = entry.get("result") or {}
    metrics = result.get("metrics", {})
    obs = entry.get("observability") or {}
    detections = metrics.get("detections", [])
    params = entry.get("params", {})
    out = {"name": entry["name"], "run_id": entry["run_id"], "mechanism": metrics.get("mechanism", "?"),
           "seed": params.get("seed"), "duration_s": obs.get("duration_s", metrics.get("duration_s", 0.0)),
           "startup_s": obs.get("startup_s", 0.0), "detections": detections,
           "failed_criteria": [k for k, c in result.get("criteria", {}).items() if not c["passed"]]}
    faults = obs.get("faults", [])
    if not faults:
        out.update(kind="none", drive="-", outcome="false_alarm" if detections else "quiet", false_alarms=len(detections))
        return out
    f = faults[0]  # single-fault runs; a run with several is classed by its first
    out.update(kind=f["kind"], drive=f["target"], at_s=f["at_s"], budget_s=f["budget_s"], observable_s=f["observable_s"])
    early = [d for d in detections if d["t_s"] < f["at_s"] - 1e-9]
    after = [d for d in detections if d["t_s"] >= f["at_s"] - 1e-9]
    first = after[0] if after else None
    out["detected_line"] = first["line"] if first else None
    out["detected_kind"] = first["kind"] if first else None
    out["false_alarms"] = len(early)
    if early:
        out["outcome"] = "early"
        out["detected_line"], out["detected_kind"] = early[0]["line"], early[0]["kind"]
        return out
    if first is None:
        out["outcome"] = "not_observable" if f["observable_s"] is None else "missed"
        return out
    start = f["observable_s"] if f["observable_s"] is not None else f["at_s"]
    out["latency_s"] = round(first["t_s"] - f["at_s"], 9)
    out["latency_from_observable_s"] = round(first["t_s"] - max(start, f["at_s"]), 9)
    if first["line"] != f["target"]:
        out["outcome"] = "wrong_actuator"
    elif first["kind"] != DETECTOR_OF[f["kind"]]:
        out["outcome"] = "wrong_class"
    elif out["latency_from_observable_s"] > f["budget_s"] + 1e-9:
        out["outcome"] = "late"
    elif any(d["line"] != f["target"] for d in after[1:]):
        out["outcome"] = "then_false"  # right, then a healthy line isolated (a false alarm of the reaction)
    else:
        out["outcome"] = "right"
    out["isolated_after"] = [d["line"] for d in after[1:]]
    return out


def _percentile(values: list[float], p: float) -> float | None:
    """Nearest-rank percentile (an observed value; reproducible)."""
    if not values:
        return None
    return float(np.percentile(np.asarray(values, float), p, method="inverted_cdf"))


def quality_report(entries: list[dict]) -> dict:
    """Aggregates of :func:`classify` over the finished entries (in campaign order)."""
    runs = [classify(e) for e in entries if e.get("result") is not None]
    report: dict = {"runs": len(runs), "fault_free": {}, "faults": [], "by_class": {}, "confusion": {}, "worst": []}
    for mech in dict.fromkeys(r["mechanism"] for r in runs if r["kind"] == "none"):
        ff = [r for r in runs if r["kind"] == "none" and r["mechanism"] == mech]
        hours = sum(max(r["duration_s"] - r["startup_s"], 0.0) for r in ff) / 3600.0
        alarms = sum(r["false_alarms"] for r in ff)
        report["fault_free"][mech] = {
            "runs": len(ff), "hours": round(hours, 4), "false_isolations": alarms,
            "runs_with_false_isolation": sum(1 for r in ff if r["false_alarms"]),
            "per_run": round(alarms / len(ff), 6), "per_hour": round(alarms / hours, 3) if hours else None,
            "other_failures": sum(1 for r in ff if r["failed_criteria"] and not r["false_alarms"]),
        }  # fmt: skip
    groups: dict[tuple, list] = {}
    for r in runs:
        if r["kind"] != "none":
            groups.setdefault((r["mechanism"], r["kind"], r["drive"]), []).append(r)
    for key in sorted(groups, key=lambda k: (k[0], sorted(ACTUATOR_FAULTS).index(k[1]), k[2])):
        report["faults"].append(_group_row(key, groups[key]))
    for mech, kind in dict.fromkeys((k[0], k[1]) for k in groups):
        rows = [r for k, g in groups.items() if k[:2] == (mech, kind) for r in g]
        report["by_class"][f"{mech} {kind}"] = _group_row((mech, kind, "all"), rows)
    detected = ["none", "not observable", *sorted(set(DETECTOR_OF.values()))]
    for r in runs:
        row = report["confusion"].setdefault(r["kind"], dict.fromkeys(detected, 0))
        col = r.get("detected_kind") or ("not observable" if r.get("outcome") == "not_observable" else "none")
        if r["kind"] == "none" and r["detections"]:
            col = r["detections"][0]["kind"]
        row[col] += 1
    observable = [r for r in runs if r["kind"] != "none" and r["outcome"] != "not_observable"]
    report["isolation_rate"] = round(sum(r["outcome"] == "right" for r in observable) / len(observable), 6) if observable else None
    report["observable_fault_runs"] = len(observable)
    report["worst"] = [_brief(r) for r in _worst(runs)]
    return report


def _group_row(key: tuple, rows: list[dict]) -> dict:
    lat = [r["latency_from_observable_s"] for r in rows if r["outcome"] in ("right", "late")]
    from_onset = [r["latency_s"] for r in rows if r["outcome"] in ("right", "late")]
    count = lambda *outcomes: sum(1 for r in rows if r["outcome"] in outcomes)  # noqa: E731
    return {
        "mechanism": key[0], "kind": key[1], "drive": key[2], "runs": len(rows),
        "detected": count("right", "late", "then_false", "wrong_class", "wrong_actuator"),
        "right_actuator": count("right", "late", "then_false", "wrong_class"), "right_class": count("right", "late", "then_false"),
        "within_budget": count("right", "then_false"), "late": count("late"), "then_false": count("then_false"),
        "early": count("early"), "missed": count("missed"),
        "not_observable": count("not_observable"),
        "latency_p50_ms": _ms(_percentile(lat, 50)), "latency_p99_ms": _ms(_percentile(lat, 99)),
        "latency_max_ms": _ms(max(lat) if lat else None), "budget_ms": _ms(max(r["budget_s"] for r in rows)),
        "from_onset_p50_ms": _ms(_percentile(from_onset, 50)), "from_onset_max_ms": _ms(max(from_onset) if from_onset else None),
    }  # fmt: skip


def _ms(v: float | None) -> float | None:
    return None if v is None else round(v * 1e3, 3)


def _worst(runs: list[dict]) -> list[dict]:
    """Runs that went wrong first (false alarms, misses, wrong isolations, late), then the
    slowest right ones by latency over budget."""
    bad = [r for r in runs if r["outcome"] not in ("right", "quiet", "not_observable")]
    ok = sorted((r for r in runs if r["outcome"] == "right"), key=lambda r: -r["latency_from_observable_s"] / r["budget_s"])
    return (bad + ok)[:WORST_RUNS]


def _brief(r: dict) -> dict:
    keys = ("name", "run_id", "mechanism", "kind", "drive", "seed", "at_s", "outcome", "latency_s",
            "latency_from_observable_s", "budget_s", "observable_s", "detected_line", "detected_kind")
    out = {k: r.get(k) for k in keys if k in r}
    if r["detections"]:
        d = r["detections"][0]
        out["first_isolation"] = f"{d['line']} {d['kind']} at {d['t_s']:.3f} s: {d['detail']}"
    return out


# ---------------------------------------------------------------------------- outputs
def _cell(v) -> str:
    return "-" if v is None else f"{v:g}" if isinstance(v, float) else str(v)


def _table(header: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows]


FAULT_COLUMNS = ["mechanism", "kind", "drive", "runs", "detected", "right_actuator", "right_class", "within_budget", "late",
                 "then_false", "early", "missed", "not_observable", "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "budget_ms",
                 "from_onset_p50_ms", "from_onset_max_ms"]


def quality_markdown(report: dict, replay_dir: str | None = None) -> str:
    """The report as Markdown tables (``quality.md``; also what ``hil campaign`` prints)."""
    out = [f"Detection quality: {report['runs']} run(s)", ""]
    if report["fault_free"]:
        out += ["Fault-free runs (every isolation is a false alarm):", ""]
        out += _table(["mechanism", "runs", "hours", "false isolations", "runs with one", "per run", "per hour", "other failed criteria"],
                      [[m, g["runs"], g["hours"], g["false_isolations"], g["runs_with_false_isolation"], g["per_run"], g["per_hour"],
                        g["other_failures"]] for m, g in report["fault_free"].items()])
        out.append("")
    if report["faults"]:
        out += ["Fault runs per class and actuator (latency counted from when the fault became observable; from_onset: from the injection):", ""]
        out += _table(FAULT_COLUMNS, [[row[c] for c in FAULT_COLUMNS] for row in report["faults"]])
        out += ["", "Per class:", ""]
        out += _table(FAULT_COLUMNS, [[row[c] for c in FAULT_COLUMNS] for row in report["by_class"].values()])
        rate = report["isolation_rate"]
        out += ["", f"Observable fault runs isolated right (actuator, class, within budget): "
                    f"{_cell(None if rate is None else round(100 * rate, 3))} % of {report['observable_fault_runs']}", ""]
    if report["confusion"]:
        cols = list(next(iter(report["confusion"].values())))
        out += ["Confusion (injected class x first isolation's detector):", ""]
        out += _table(["injected"] + cols, [[k] + [row[c] for c in cols] for k, row in report["confusion"].items()])
        out.append("")
    if report["worst"]:
        out += ["Worst runs (replay: hil run REPLAY):", ""]
        rows = []
        for w in report["worst"]:
            replay = f"{replay_dir}/{w['name']}.toml" if replay_dir else w["name"]
            lat = w.get("latency_from_observable_s")
            rows.append([w["name"], w.get("seed"), w["outcome"], _ms(lat) if lat is not None else None, _ms(w.get("budget_s")),
                         w.get("first_isolation", "-")[:90], replay])
        out += _table(["run", "seed", "outcome", "latency ms", "budget ms", "first isolation", "replay"], rows)
    return "\n".join(out) + "\n"


def plot_confusion(report: dict, path: Path) -> None:
    """The confusion matrix as a PNG (rows: injected class, columns: detector of the first isolation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(report["confusion"])
    cols = list(next(iter(report["confusion"].values())))
    m = np.array([[report["confusion"][r][c] for c in cols] for r in rows], float)
    share = m / np.maximum(m.sum(axis=1, keepdims=True), 1.0)
    fig, ax = plt.subplots(figsize=(1.2 * len(cols) + 2.5, 0.6 * len(rows) + 1.8))
    ax.imshow(share, cmap="Blues", vmin=0.0, vmax=1.0)
    for i in range(len(rows)):
        for j in range(len(cols)):
            ax.text(j, i, f"{int(m[i, j])}", ha="center", va="center", color="white" if share[i, j] > 0.5 else "black")
    ax.set_xticks(range(len(cols)), cols, rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), rows)
    ax.set_xlabel("first isolation's detector")
    ax.set_ylabel("injected fault")
    ax.set_title(f"Detection confusion, {report['runs']} runs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def toml_text(data: dict) -> str:
    """A scenario's TOML data written back as TOML (tables, arrays, arrays of tables)."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v) if not isinstance(v, float) or math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise ValueError(f"toml_text: cannot write {v!r}")

    def table(d: dict, prefix: str) -> list[str]:
        lines = [f"{k} = {value(v)}" for k, v in d.items() if not isinstance(v, dict) and not _is_table_array(v)]
        for k, v in d.items():
            name = f"{prefix}{k}"
            if isinstance(v, dict):
                lines += ["", f"[{name}]"] + table(v, name + ".")
            elif _is_table_array(v):
                for item in v:
                    lines += ["", f"[[{name}]]"] + table(item, name + ".")
        return lines

    return "\n".join(table(data, "")) + "\n"


def _is_table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def write_quality(out_dir: Path, entries: list[dict], variants: list) -> dict:
    """quality.json, quality.md, confusion.png and replay/NAME.toml of the worst runs."""
    report = quality_report(entries)
    by_id = {v.run_id: v for v in variants}
    replay = out_dir / REPLAY_DIR
    for w in report["worst"]:
        v = by_id.get(w["run_id"])
        if v is not None:
            replay.mkdir(exist_ok=True)
            (replay / f"{w['name']}.toml").write_text(f"# {w['name']}: {w['outcome']} (from {v.source})\n" + toml_text(v.data))
    (out_dir / QUALITY_JSON).write_text(json.dumps(report, indent=1, default=str) + "\n")
    (out_dir / QUALITY_MD).write_text(quality_markdown(report, str(replay)))
    if report["confusion"]:
        plot_confusion(report, out_dir / CONFUSION_PNG)
    return report

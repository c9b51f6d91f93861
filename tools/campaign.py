"""Campaigns: many scenario runs, from a folder of scenario files or a parameter sweep.

A campaign is a list of :class:`Variant` (a scenario's TOML data, its path and a
stable run id). :func:`expand` builds it from a folder (every ``*.toml`` in it) or
from a sweep file::

    base = "../arm2_torque_loss_m1.toml"      # relative to the sweep file
    name = "arm2_fault_sweep"                  # optional, prefix of the run names
    description = "..."                        # optional
    [sweep]                                    # cartesian product of the axes given
    fault_time_s = [1.2, 1.5]
    drive = ["m1", "m2", "m3"]
    fault_kind = ["torque_loss", "power_loss"]
    seed = [1, 2]

``seed`` may also be a range, ``seed = {first = 1, count = 1000}`` (seeds chosen by the
sweep, not by hand). ``disturbance`` names tables of the sweep file's ``[disturbances]``,
each merged into the base scenario (tables key by key, values replaced)::

    [disturbances.noise]
    noise = {motor_counts = 0.5}
    [disturbances.all]
    noise = {motor_counts = 0.5, tpdo_loss = 0.01}
    model_error = {inertia_scale = 1.05, stiffness_scale = 0.95}

When any fault axis is given, each run's faults are replaced by one fault
(``at_s`` = fault_time_s, ``target`` = drive, ``kind`` = fault_kind; an axis left
out takes its value from the base's first fault; the base fault's extra, kind-specific
parameters are not carried over). ``seed`` sets ``noise.seed``. Errors name the sweep
file and the axis and value (``sweep.drive = 'm9': ...``).

:func:`run_campaign` runs the pending variants on a local process pool or on a
Dask cluster and appends every finished run at once to ``results.jsonl`` in the
output folder, keyed by run id, so a rerun skips what is finished. At the end (or
on Ctrl-C) it writes ``results.csv`` (one row per run) and ``results.json`` (the
full RunResult dicts) for the runs of this campaign.
"""
from __future__ import annotations

import concurrent.futures as cf
import copy
import csv
import hashlib
import itertools
import json
import os
import signal
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from . import campaign_folder
from .campaign_quality import ObservabilityProbe, write_quality
from .scenario import ScenarioError, _run, build, parse_scenario, run_scenario

from redundant_hil.mechanism.files import read_toml

SWEEP_KEYS = ("base", "name", "description", "sweep", "disturbances")
SWEEP_AXES = ("disturbance", "fault_time_s", "drive", "fault_kind", "seed")
MAX_SEED_COUNT = 1_000_000
FAULT_AXES = {"fault_time_s": "at_s", "drive": "target", "fault_kind": "kind"}
# Which scenario key an axis writes, to name the axis in a validation error.
AXIS_OF_KEY = {"faults[0].at_s": "fault_time_s", "faults[0].target": "drive", "faults[0].kind": "fault_kind", "noise.seed": "seed"}
DASK_CONNECT_TIMEOUT_S = 10
RESULTS_JSONL, RESULTS_CSV, RESULTS_JSON = "results.jsonl", "results.csv", "results.json"
MODES = ("REDUNDANT", "DEGRADED", "SAFE_STOP")
CSV_FIELDS = [
    "run_id", "name", "source", "disturbance", "fault_time_s", "drive", "fault_kind", "seed", "passed", "failed_criteria",
    "detection_latency_s", "tracking_error_before_fault_rad", "tracking_error_after_fault_rad",
    *(f"contact_losses_{m}" for m in MODES), "final_mode", "wall_s", "error",
]  # fmt: skip


class CampaignError(ValueError):
    """Bad campaign input (folder, sweep file, scenario); the message names the file and key."""


@dataclass(frozen=True)
class Variant:
    """One run: the scenario's TOML data (already validated), where it came from, its parameters."""

    run_id: str
    name: str
    data: dict
    path: str  # the scenario file the data resolves relative paths against
    source: str  # the file the variant was defined in (scenario or sweep)
    params: dict = field(default_factory=dict)  # fault_time_s, drive, fault_kind, seed


@dataclass
class CampaignResult:
    out_dir: Path
    variants: list[Variant]
    entries: dict[str, dict]  # run id -> finished entry (this campaign's runs only)
    ran: int  # runs finished by this invocation
    skipped: int  # runs already finished before it
    interrupted: bool = False
    quality: dict | None = None  # tools.campaign_quality.quality_report of the finished runs

    @property
    def passed(self) -> int:
        return sum(1 for e in self.entries.values() if e["passed"])

    @property
    def failed(self) -> int:
        return len(self.entries) - self.passed

    @property
    def pending(self) -> int:
        return len(self.variants) - len(self.entries)

    @property
    def all_passed(self) -> bool:
        return self.pending == 0 and self.failed == 0


# ---------------------------------------------------------------------------- expansion
def run_id_of(name: str, data: dict) -> str:
    """Stable id of a run: a hash of its name and full scenario data (so its parameters)."""
    text = json.dumps({"name": name, "scenario": data}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _read_toml(path: Path, what: str) -> dict:
    return read_toml(path, what, CampaignError)


def _describe(sc) -> dict:
    """Campaign parameters of a parsed scenario: its fault (several joined by "+") and noise seed."""
    faults = sc.faults
    if len(faults) == 1:
        f = faults[0]
        return {"fault_time_s": f.at_s, "drive": f.target, "fault_kind": f.kind, "seed": sc.sensors.seed}
    return {
        "fault_time_s": "+".join(f"{f.at_s:g}" for f in faults),
        "drive": "+".join(f.target for f in faults) or "-",
        "fault_kind": "+".join(f.kind for f in faults) or "none",
        "seed": sc.sensors.seed,
    }


def expand(path: str | Path) -> list[Variant]:
    """The runs of a campaign: every ``*.toml`` of a folder, or the product of a sweep file."""
    path = Path(path)
    if path.is_dir():
        return expand_folder(path)
    if path.suffix != ".toml" and not path.exists():
        raise CampaignError(f"{path}: not a folder or a sweep .toml file")
    return expand_sweep(path)


def expand_folder(folder: Path) -> list[Variant]:
    files = sorted(folder.glob("*.toml"))
    if not files:
        raise CampaignError(f"{folder}: no *.toml scenario files in this folder")
    variants = []
    for f in files:
        data = _read_toml(f, "scenario file")
        try:
            sc = parse_scenario(data, f)
        except ScenarioError as exc:
            raise CampaignError(str(exc)) from None
        variants.append(Variant(run_id_of(sc.name, data), sc.name, data, str(f), str(f), _describe(sc)))
    _check_unique(variants, folder)
    return variants


def expand_sweep(sweep_path: Path) -> list[Variant]:
    spec = _read_toml(sweep_path, "sweep file")
    unknown = sorted(set(spec) - set(SWEEP_KEYS))
    if unknown and "base" not in spec and "mechanism" in spec:
        raise CampaignError(f"{sweep_path}: a scenario file, not a sweep: give its folder, or a sweep file with base = {sweep_path.name!r}")
    if unknown:
        raise CampaignError(f"{sweep_path}: unknown key(s) {unknown}; known: {list(SWEEP_KEYS)}")
    base_rel = spec.get("base")
    if not isinstance(base_rel, str) or not base_rel:
        raise CampaignError(f"{sweep_path}: base = {base_rel!r}: expected the path of a scenario .toml file (relative to the sweep file)")
    prefix = spec.get("name", sweep_path.stem)
    if not isinstance(prefix, str) or not prefix:
        raise CampaignError(f"{sweep_path}: name = {prefix!r}: expected a non-empty string")
    if not isinstance(spec.get("description", ""), str):
        raise CampaignError(f"{sweep_path}: description = {spec['description']!r}: expected a string")
    axes = spec.get("sweep")
    if not isinstance(axes, dict) or not axes:
        raise CampaignError(f"{sweep_path}: [sweep] = {axes!r}: expected a table of axes, some of {list(SWEEP_AXES)}")
    unknown = sorted(set(axes) - set(SWEEP_AXES))
    if unknown:
        raise CampaignError(f"{sweep_path}: [sweep] unknown axis/axes {unknown}; known: {list(SWEEP_AXES)}")
    axes = dict(axes)
    if isinstance(axes.get("seed"), dict):
        axes["seed"] = _seed_range(sweep_path, axes["seed"])
    disturbances = spec.get("disturbances", {})
    if not isinstance(disturbances, dict) or not all(isinstance(v, dict) for v in disturbances.values()):
        raise CampaignError(f"{sweep_path}: disturbances = {disturbances!r}: expected tables [disturbances.NAME] of scenario keys")
    for name in axes.get("disturbance", []) if isinstance(axes.get("disturbance"), list) else []:
        if name not in disturbances:
            raise CampaignError(f"{sweep_path}: sweep.disturbance = {name!r}: no [disturbances.{name}] table; "
                                f"defined: {sorted(disturbances)}")
    for axis, values in axes.items():
        if not isinstance(values, list) or not values:
            raise CampaignError(f"{sweep_path}: sweep.{axis} = {values!r}: expected a non-empty array of values")
        dup = [v for v, c in Counter(map(repr, values)).items() if c > 1]
        if dup:
            raise CampaignError(f"{sweep_path}: sweep.{axis} = {values!r}: duplicate value(s) {', '.join(dup)}")

    base_path = (sweep_path.parent / base_rel) if not Path(base_rel).is_absolute() else Path(base_rel)
    base = _read_toml(base_path, f"base scenario (base = {base_rel!r} in {sweep_path})")
    try:
        parse_scenario(base, base_path)
    except ScenarioError as exc:
        raise CampaignError(f"{sweep_path}: base = {base_rel!r}: {exc}") from None
    base_fault = dict(base["faults"][0]) if base.get("faults") else {}
    if any(a in axes for a in FAULT_AXES):
        for axis, key in FAULT_AXES.items():
            if axis not in axes and key not in base_fault:
                raise CampaignError(f"{sweep_path}: sweep.{axis} missing and the base {base_path} has no fault to take it from")

    names = [a for a in SWEEP_AXES if a in axes]
    variants = []
    for combo in itertools.product(*(axes[a] for a in names)):
        params = dict(zip(names, combo))
        data = copy.deepcopy(base)
        if "disturbance" in params:
            _merge(data, disturbances[params["disturbance"]])
        if any(a in params for a in FAULT_AXES):
            fault = {key: params.get(axis, base_fault.get(key)) for axis, key in FAULT_AXES.items()}
            data["faults"] = [fault]
        if "seed" in params:
            data.setdefault("noise", {})["seed"] = params["seed"]
        name = prefix + "".join("-" + _label(a, params[a]) for a in names)
        data["name"] = name
        try:
            sc = parse_scenario(data, base_path)
        except ScenarioError as exc:
            raise CampaignError(_sweep_error(sweep_path, params, exc)) from None
        variants.append(Variant(run_id_of(name, data), name, data, str(base_path), str(sweep_path), {**_describe(sc), **params}))
    _check_unique(variants, sweep_path)
    return variants


def _seed_range(sweep_path: Path, spec: dict) -> list[int]:
    first, count = spec.get("first"), spec.get("count")
    if set(spec) != {"first", "count"} or not isinstance(first, int) or not isinstance(count, int) or isinstance(first, bool) \
            or isinstance(count, bool) or first < 0 or not 1 <= count <= MAX_SEED_COUNT:
        raise CampaignError(f"{sweep_path}: sweep.seed = {spec!r}: expected an array of seeds or "
                            f"{{first = N >= 0, count = 1..{MAX_SEED_COUNT}}}")
    return list(range(first, first + count))


def _merge(data: dict, overlay: dict) -> None:
    """Merge a disturbance table into scenario data: tables key by key, values replaced."""
    for key, value in overlay.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            _merge(data[key], value)
        else:
            data[key] = copy.deepcopy(value)


def _label(axis: str, value) -> str:
    return {"fault_time_s": f"t{value}", "seed": f"s{value}"}.get(axis, str(value))


def _sweep_error(sweep_path: Path, params: dict, exc: ScenarioError) -> str:
    message = str(exc)
    for key, axis in AXIS_OF_KEY.items():
        if f": {key} = " in message and axis in params:
            return f"{sweep_path}: sweep.{axis} = {params[axis]!r}: {message}"
    return f"{sweep_path}: run {params}: {message}"


def _check_unique(variants: list[Variant], where: Path) -> None:
    seen: dict[str, str] = {}
    for v in variants:
        if v.name in seen:
            raise CampaignError(f"{where}: two runs named {v.name!r} ({seen[v.name]} and {v.source})")
        seen[v.name] = v.source


# ---------------------------------------------------------------------------- one run (in a worker)
def run_variant(variant: Variant) -> dict:
    """Parse and run one variant; the results-file entry. Runs in a worker process."""
    t0 = time.perf_counter()
    entry = {"run_id": variant.run_id, "name": variant.name, "source": variant.source, "params": variant.params,
             "worker": f"{socket.gethostname()}:{os.getpid()}"}  # fmt: skip
    try:
        sc = parse_scenario(variant.data, Path(variant.path))
        rig, master, sv, buses = build(sc)
        try:  # run_scenario, with the observability probe (tools.campaign_quality) as its recorder
            probe = ObservabilityProbe(sc, sv, rig)
            result = _run(sc, rig, master, sv, probe, None).as_dict()
        finally:
            for b in buses:
                b.shutdown()
        entry.update(passed=bool(result["passed"]), error=None, result=result, observability=probe.summary())
    except Exception as exc:  # a crash is a failed run, kept with its reason; rerun on resume
        entry.update(passed=False, error=f"{type(exc).__name__}: {exc}", result=None)
    entry["wall_s"] = round(time.perf_counter() - t0, 3)
    return entry


def _is_finished(entry: dict) -> bool:
    """A run that completed (pass or fail). Crashed or interrupted runs are run again on resume."""
    if entry.get("error") is not None or entry.get("result") is None:
        return False
    completed = entry["result"].get("criteria", {}).get("completed")
    return completed is None or completed.get("passed", True)


def _ignore_sigint() -> None:
    # The terminal's Ctrl-C reaches the whole process group; only the parent handles it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ---------------------------------------------------------------------------- results file
def load_results(path: Path) -> dict[str, dict]:
    """Finished runs of a results.jsonl by run id (the last entry wins; a torn last line is ignored)."""
    entries: dict[str, dict] = {}
    if not path.exists():
        return entries
    with open(path) as f:
        for line in f:
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(entry, dict) and "run_id" in entry and _is_finished(entry):
                entries[entry["run_id"]] = entry
    return entries


class _ResultsFile:
    """Append-only JSON lines, each entry flushed and synced as soon as its run finishes."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        torn = False
        if path.exists() and path.stat().st_size > 0:
            with open(path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
        self.f = open(path, "a")
        if torn:  # a previous run was killed mid-write: start a fresh line
            self.f.write("\n")

    def append(self, entry: dict) -> None:
        self.f.write(json.dumps(entry, default=str) + "\n")
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


# ---------------------------------------------------------------------------- executors
def _run_local(variants: list[Variant], workers: int):
    """Yield finished entries from a local process pool, at most ``workers`` runs in flight (so
    nothing is queued inside the pool and an interruption leaves no half-submitted work)."""
    ex = cf.ProcessPoolExecutor(max_workers=workers, initializer=_ignore_sigint)
    todo = iter(variants)
    running: set[cf.Future] = set()
    try:
        for v in itertools.islice(todo, workers):
            running.add(ex.submit(run_variant, v))
        while running:
            done, running = cf.wait(running, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                yield fut.result()
                nxt = next(todo, None)
                if nxt is not None:
                    running.add(ex.submit(run_variant, nxt))
    finally:
        if running:  # interrupted (Ctrl-C or the consumer stopped): abandon the runs in flight
            for fut in running:
                fut.cancel()
            # ProcessPoolExecutor has no public way to stop a running task before Python 3.14
            # (terminate_workers); the runs in flight are abandoned and rerun on resume.
            for proc in list(getattr(ex, "_processes", {}).values()):
                proc.terminate()
        ex.shutdown(wait=True, cancel_futures=True)


def _run_dask(variants: list[Variant], address: str):
    """Yield finished entries from a Dask distributed cluster at ``address``."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise CampaignError("--scheduler needs dask.distributed: pip install 'redundant-hil[dist]'") from None
    try:
        client = Client(address, timeout=DASK_CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"--scheduler {address}: cannot connect: {exc}") from None
    futures = [client.submit(run_variant, v, key=f"hil-campaign-{v.run_id}", pure=False) for v in variants]
    try:
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.cancel([f for f in futures if not f.done()])
        client.close()


def longest_first(variants: list[Variant]) -> list[Variant]:
    """The runs ordered by simulated duration, longest first (stable among equals): the
    usual list-scheduling rule, so that the last runs to finish are short ones and no
    worker idles long at the end while another finishes a long run."""
    def duration_s(v: Variant) -> float:
        d = v.data.get("timing", {}).get("duration_s", 0.0)
        return float(d) if isinstance(d, (int, float)) else 0.0

    return sorted(variants, key=duration_s, reverse=True)


def _execute(variants: list[Variant], workers: int | None, scheduler: str | None):
    variants = longest_first(variants)
    if scheduler:
        return _run_dask(variants, scheduler)
    return _run_local(variants, workers or os.cpu_count() or 1)


# ---------------------------------------------------------------------------- campaign
def run_campaign(
    source: str | Path | list[Variant],
    out_dir: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    max_runs: int | None = None,
    progress: bool | None = None,
) -> CampaignResult:
    """Run the pending runs of a campaign, resuming from ``out_dir/results.jsonl``.

    ``progress``: a tqdm bar on stderr; None = only when stderr is a terminal.
    On Ctrl-C the runs in flight are abandoned, the finished ones kept and the
    outputs written; the result has ``interrupted`` set.
    """
    variants = expand(source) if isinstance(source, (str, Path)) else list(source)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    folder_lock = campaign_folder.acquire(out, CampaignError)  # one campaign per folder
    campaign_folder.repair(out / RESULTS_JSONL)
    ids = {v.run_id for v in variants}
    entries = {rid: e for rid, e in load_results(out / RESULTS_JSONL).items() if rid in ids}
    pending = [v for v in variants if v.run_id not in entries]
    skipped = len(variants) - len(pending)
    if max_runs is not None:
        pending = pending[:max_runs]
    show = sys.stderr.isatty() if progress is None else progress
    from tqdm import tqdm

    bar = tqdm(total=len(variants), initial=skipped, desc="campaign", unit="run", file=sys.stderr, disable=not show)
    results_file = _ResultsFile(out / RESULTS_JSONL)
    ran, interrupted = 0, False
    try:
        if pending:
            for entry in _execute(pending, workers, scheduler):
                # A crashed run is kept with its reason (a failure here) and run again on resume.
                results_file.append(entry)
                entries[entry["run_id"]] = entry
                ran += 1
                bar.update(1)
                bar.set_postfix(failed=sum(1 for e in entries.values() if not e["passed"]))
    except KeyboardInterrupt:
        interrupted = True
    finally:  # also when a worker died (BrokenProcessPool) or the cluster went away: keep the outputs
        bar.close()
        results_file.close()
        # The results file is the record: an interruption between a run's append and its
        # bookkeeping here must not leave it out of results.csv / results.json.
        entries.update({rid: e for rid, e in load_results(out / RESULTS_JSONL).items() if rid in ids and rid not in entries})
        result = CampaignResult(out, variants, entries, ran, skipped, interrupted)
        write_outputs(result)
        folder_lock.release()
    return result


def campaign_throughput(paths_or_variants: Iterable[str | Path | Variant], workers: int) -> float:
    """Runs per wall second of the given runs on a local pool of ``workers`` (for `hil bench`).

    Accepts scenario files, folders, sweep files or :class:`Variant` s. The pool is
    started and warmed up (a 50 ms run per worker) before the clock starts; nothing
    is written.
    """
    variants: list[Variant] = []
    for item in paths_or_variants:
        if isinstance(item, Variant):
            variants.append(item)
        elif Path(item).is_dir() or "base" in _read_toml(Path(item), "campaign file"):
            variants.extend(expand(item))
        else:
            path = Path(item)
            data = _read_toml(path, "scenario file")
            sc = parse_scenario(data, path)
            variants.append(Variant(run_id_of(sc.name, data), sc.name, data, str(path), str(path), _describe(sc)))
    if not variants:
        raise CampaignError("campaign_throughput: no runs given")
    with cf.ProcessPoolExecutor(max_workers=workers, initializer=_ignore_sigint) as ex:
        list(ex.map(_warm_up, [variants[0]] * workers))  # every worker started and warm
        t0 = time.perf_counter()
        entries = list(ex.map(run_variant, longest_first(variants)))
        elapsed = time.perf_counter() - t0
    crashed = [e for e in entries if e["error"]]
    if crashed:
        raise RuntimeError(f"campaign_throughput: {len(crashed)} run(s) crashed, first: {crashed[0]['name']}: {crashed[0]['error']}")
    return len(variants) / elapsed


def _warm_up(variant: Variant) -> None:
    """A 50 ms run of ``variant``: imports, JIT caches and first-call costs paid before the clock."""
    data = copy.deepcopy(variant.data)
    data.setdefault("timing", {})["duration_s"] = 0.05
    data.pop("faults", None)  # its faults fall after these 50 ms: outside the run
    run_scenario(parse_scenario(data, Path(variant.path)))
    time.sleep(0.2)  # hold this worker so the next warm-up goes to another one


# ---------------------------------------------------------------------------- outputs
def csv_row(entry: dict) -> dict:
    p = entry.get("params", {})
    row = {"run_id": entry["run_id"], "name": entry["name"], "source": entry.get("source", ""), "passed": entry["passed"],
           "wall_s": entry.get("wall_s"), "error": entry.get("error") or ""}  # fmt: skip
    for axis in SWEEP_AXES:
        row[axis] = p.get(axis, "")
    r = entry.get("result") or {}
    m = r.get("metrics", {})
    row["failed_criteria"] = " ".join(k for k, c in r.get("criteria", {}).items() if not c["passed"])
    lat = m.get("detection_latency_s") or {}
    row["detection_latency_s"] = max(lat.values()) if lat else ""
    row["tracking_error_before_fault_rad"] = m.get("tracking_error_before_fault_rad", "")
    row["tracking_error_after_fault_rad"] = m.get("tracking_error_after_fault_rad", "")
    losses = m.get("contact_losses", {})
    for mode in MODES:
        row[f"contact_losses_{mode}"] = sum(losses[mode].values()) if mode in losses else ""
    row["final_mode"] = m["modes"][-1] if m.get("modes") else ""
    return row


def write_outputs(result: CampaignResult) -> None:
    """results.csv and results.json of the finished runs, in campaign order (temp file + rename)."""
    ordered = [result.entries[v.run_id] for v in result.variants if v.run_id in result.entries]
    tmp = result.out_dir / (RESULTS_CSV + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for e in ordered:
            w.writerow(csv_row(e))
    tmp.replace(result.out_dir / RESULTS_CSV)
    tmp = result.out_dir / (RESULTS_JSON + ".tmp")
    tmp.write_text(json.dumps(ordered, indent=1, default=str) + "\n")
    tmp.replace(result.out_dir / RESULTS_JSON)
    result.quality = write_quality(result.out_dir, ordered, result.variants)


def summary_rows(result: CampaignResult) -> list[dict]:
    """Pass/fail counts per (fault kind, drive), by fault kind then drive, in first-seen order."""
    groups: dict[tuple, dict] = {}
    for v in result.variants:
        key = (str(v.params.get("fault_kind", "")), str(v.params.get("drive", "")))
        g = groups.setdefault(key, {"fault_kind": key[0], "drive": key[1], "runs": 0, "passed": 0, "failed": 0, "pending": 0})
        g["runs"] += 1
        e = result.entries.get(v.run_id)
        g["pending" if e is None else "passed" if e["passed"] else "failed"] += 1
    kinds = list(dict.fromkeys(k for k, _ in groups))
    drives = list(dict.fromkeys(d for _, d in groups))
    return [groups[key] for key in sorted(groups, key=lambda kd: (kinds.index(kd[0]), drives.index(kd[1])))]


def summary_text(result: CampaignResult) -> str:
    rows = summary_rows(result)
    wk = max([len("fault kind")] + [len(r["fault_kind"]) for r in rows])
    wd = max([len("drive")] + [len(r["drive"]) for r in rows])
    lines = [f"{'fault kind':<{wk}}  {'drive':<{wd}}  {'runs':>5} {'passed':>6} {'failed':>6} {'pending':>7}"]
    for r in rows:
        lines.append(f"{r['fault_kind']:<{wk}}  {r['drive']:<{wd}}  {r['runs']:>5} {r['passed']:>6} {r['failed']:>6} {r['pending']:>7}")
    lines.append(f"{'total':<{wk}}  {'':<{wd}}  {len(result.variants):>5} {result.passed:>6} {result.failed:>6} {result.pending:>7}")
    failed = [e["name"] for v in result.variants if (e := result.entries.get(v.run_id)) and not e["passed"]]
    if failed:
        more = f" and {len(failed) - 10} more (see {RESULTS_CSV})" if len(failed) > 10 else ""
        lines.append("failed: " + ", ".join(failed[:10]) + more)
    state = "interrupted; " if result.interrupted else ""
    lines.append(f"{state}{result.ran} run(s) now, {result.skipped} already finished; results in {result.out_dir}/ ({RESULTS_CSV}, {RESULTS_JSON}, {RESULTS_JSONL})")
    return "\n".join(lines)

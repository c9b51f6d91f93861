"""Where a run writes: the output options of `hil run` and `hil demo` and their checks.

``--out DIR`` (an existing folder) takes the run's files: run.json, signals.csv, events.jsonl,
the CAN log (``--log``, default ``can.log``) and the plot (``--plot``, default ``plot.png``);
``--log``/``--plot`` given as bare names go into DIR, with a folder part where they say.
Without ``--out``, ``--log FILE`` writes the CAN log alone and ``--plot FILE`` the PNG alone.
No folder is ever created: a missing one is a one-line error. Only argparse and pathlib here
(``hil --help`` stays fast)."""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

DEFAULT_LOG = "can.log"
DEFAULT_PLOT = "plot.png"


class OutputError(ValueError):
    pass


@dataclass(frozen=True)
class Outputs:
    folder: Path | None
    can_log: Path | None
    plot: Path | None
    channel: str


def add_output_arguments(p: argparse.ArgumentParser, out_help: str) -> None:
    p.add_argument("--out", metavar="DIR", help=out_help)
    p.add_argument("--log", metavar="FILE", help="CAN log (.log candump, .asc, .blf, .csv, .mf4 by extension); "
                                                 f"with --out a bare name goes into DIR (default {DEFAULT_LOG})")
    p.add_argument("--plot", metavar="FILE", help=f"plot of the run (.png, .svg, .pdf); with --out a bare name goes into DIR (default {DEFAULT_PLOT})")
    p.add_argument("--channel", default="can0", metavar="NAME", help="channel name in the CAN log (default can0)")


def _inside(folder: Path | None, name: str | None, default: str | None) -> Path | None:
    if name is None:
        return None if folder is None or default is None else folder / default
    path = Path(name)
    return folder / path if folder is not None and path.name == name else path


def resolve_outputs(args: argparse.Namespace, folder: Path | None = None) -> Outputs:
    """The files the options name, checked (no folder is created); raises OutputError.

    ``folder``: the command's own (existing) folder when ``--out`` is not given (`hil demo`'s)."""
    from .canlog import CanLogError, check_channel, check_log_path

    out = Path(args.out) if args.out else folder
    if args.out and not out.is_dir():
        raise OutputError(f"--out {args.out}: {'not a folder' if out.exists() else 'no such folder (create it first)'}")
    can_log = _inside(out, args.log, DEFAULT_LOG)
    plot = _inside(out, args.plot, DEFAULT_PLOT)
    channel = str(args.channel)
    try:
        check_channel(channel, "" if can_log is None else can_log.suffix.lower())
    except CanLogError as exc:
        raise OutputError(f"--{exc}") from None  # "--channel 'my bus': ..."
    if can_log is not None:
        try:
            check_log_path(can_log)
        except CanLogError as exc:
            raise OutputError(f"--log {exc}") from None
    if plot is not None:
        if plot.suffix.lower() not in (".png", ".svg", ".pdf"):
            raise OutputError(f"--plot {plot}: expected a .png, .svg or .pdf file")
        if not plot.parent.is_dir():
            raise OutputError(f"--plot {plot}: folder {plot.parent} does not exist")
    return Outputs(out, can_log, plot, channel)

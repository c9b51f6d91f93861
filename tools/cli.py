"""The `hil` command line: one sub-command per module in tools/.

Each command module exposes ``register(subparsers)`` which adds its parser and
sets ``func`` (called with the parsed namespace, returns the exit code).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# Modules under tools/ that contribute a sub-command, in help order.
COMMAND_MODULES = [
    "redundant_hil.tools.cmd_demo",
    "redundant_hil.tools.cmd_run",
    "redundant_hil.tools.cmd_scenarios",
    "redundant_hil.tools.cmd_allocate",
    "redundant_hil.tools.cmd_campaign",
    "redundant_hil.tools.cmd_bus",
    "redundant_hil.tools.cmd_rig",
    "redundant_hil.tools.cmd_supervisor",
    "redundant_hil.tools.cmd_analyze",
    "redundant_hil.tools.cmd_enumerate",
    "redundant_hil.tools.cmd_design",
    "redundant_hil.tools.cmd_export",
    "redundant_hil.tools.cmd_replay",
    "redundant_hil.tools.cmd_bench",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="HIL emulation of redundantly actuated, backlash-free geared machines on CAN.",
    )
    from redundant_hil import __version__

    parser.add_argument("--version", action="version", version=f"hil (redundant-hil) {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (OSError, ValueError, RecursionError, OverflowError) as exc:
        # Bad input a command did not catch itself: one line, never a traceback
        # (HIL_TRACEBACK=1 shows it, for a bug report).
        if os.environ.get("HIL_TRACEBACK"):
            raise
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"hil {args.command}: error: {text}", file=sys.stderr)
        return 2
    if getattr(args, "exit_at_once", False) and argv is None:
        # `hil rig` / `hil supervisor` have closed their bus and files: leave now. The
        # interpreter's own teardown of the numeric stack (numba, cvxpy, scipy) takes 0.1 s
        # idle and over 1 s on a loaded host -- a process whose drives are stopped should be
        # gone when it says so (a peer waiting for it, a test, a shell script).
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())

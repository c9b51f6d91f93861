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
    "tools.cmd_demo",
    "tools.cmd_run",
    "tools.cmd_allocate",
    "tools.cmd_campaign",
    "tools.cmd_bus",
    "tools.cmd_rig",
    "tools.cmd_supervisor",
    "tools.cmd_analyze",
    "tools.cmd_enumerate",
    "tools.cmd_design",
    "tools.cmd_export",
    "tools.cmd_bench",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="HIL emulation of redundantly actuated, backlash-free geared machines on CAN.",
    )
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

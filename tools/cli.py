"""The `hil` command line: one sub-command per module in tools/.

Each command module exposes ``register(subparsers)`` which adds its parser and
sets ``func`` (called with the parsed namespace, returns the exit code). Command modules
import only light modules at the top (argparse, the standard library, small option
helpers): numpy, numba, cvxpy, scipy, python-can and the rest are imported by the command
function that runs, so that `hil --help` and `hil COMMAND --help` answer at once.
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


class _VersionAction(argparse.Action):
    """``--version``: the installed distribution's version, looked up only when asked."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from redundant_hil import __version__

        print(f"hil (redundant-hil) {__version__}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="HIL emulation of redundantly actuated, backlash-free geared machines on CAN.",
    )
    parser.add_argument("--version", action=_VersionAction, help="show the version and exit")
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
    except BrokenPipeError:
        # the reader of stdout went away (`hil scenarios | head`): as a Unix tool does, stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except (OSError, ValueError, RecursionError, OverflowError) as exc:
        # Bad input a command did not catch itself: one line, never a traceback
        # (HIL_TRACEBACK=1 shows it, for a bug report).
        if os.environ.get("HIL_TRACEBACK"):
            raise
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"hil {args.command}: error: {text}", file=sys.stderr)
        return 2
    profiled = sys.getprofile() is not None or sys.gettrace() is not None  # cProfile, coverage: let them report
    if getattr(args, "exit_at_once", False) and argv is None and not profiled:
        # `hil rig` / `hil supervisor` / `hil run` / `hil demo` have closed their buses and
        # files: leave now. The interpreter's own teardown of the numeric stack (numba,
        # cvxpy, scipy, matplotlib) takes 0.1-0.4 s idle and over 1 s on a loaded host -- a
        # process whose drives are stopped should be gone when it says so (a peer waiting
        # for it, a test, a shell script), and a user should not wait for it.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())

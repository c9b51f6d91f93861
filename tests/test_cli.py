"""The `hil` command line itself: what building its parser imports, the help, the demo."""
from __future__ import annotations

import json
import re
import subprocess
import sys

from redundant_hil.tools.cli import COMMAND_MODULES

# What a command imports when it runs, never to build the parser or print a help.
HEAVY = ("numpy", "scipy", "cvxpy", "numba", "can", "canopen", "cantools", "matplotlib", "toppra", "pydantic")
COMMANDS = [name.rsplit("cmd_", 1)[1] for name in COMMAND_MODULES]
TIMEOUT_S = 120  # a loaded machine: far above the fraction of a second this takes idle


def _modules_after(code: str) -> set[str]:
    """Top-level packages in sys.modules after running ``code`` in a fresh interpreter."""
    script = code + "\nimport json, sys\nprint(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=TIMEOUT_S, check=True).stdout
    return set(json.loads(out.splitlines()[-1]))


def test_building_the_parser_imports_no_numeric_or_can_stack():
    loaded = _modules_after("from redundant_hil.tools.cli import build_parser\nbuild_parser()")
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_each_command_help_imports_no_numeric_stack():
    # python-can is allowed where a command's help lists python-can's interfaces (rig, supervisor)
    numeric = set(HEAVY) - {"can"}
    for command in COMMANDS:
        code = ("import contextlib, io\nfrom redundant_hil.tools.cli import build_parser\n"
                "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
                f"    build_parser().parse_args([{command!r}, '--help'])")
        loaded = _modules_after(code)
        assert not loaded & numeric, (command, sorted(loaded & numeric))


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "--help"], capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stderr
    for command in COMMANDS:
        assert re.search(rf"^ +{command}\b", out.stdout, re.M), command


def test_rig_refuses_an_unknown_interface_with_the_known_ones():
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "rig", "demo", "-i", "no-such-bus"],
                         capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.returncode == 2
    assert "invalid choice: 'no-such-bus'" in out.stderr and "'socketcand'" in out.stderr and "Traceback" not in out.stderr


def test_demo_passes_and_writes_its_logs_and_plot(tmp_path):
    out_dir = tmp_path
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "demo", "--out", str(out_dir)],
                         capture_output=True, text=True, timeout=600)  # a first run compiles the kernels
    assert out.returncode == 0, out.stderr
    assert "modes: REDUNDANT -> DEGRADED" in out.stdout and out.stdout.rstrip().splitlines()[-3] == "RESULT: PASS"
    for name in ("signals.csv", "events.jsonl", "can.log", "plot.png", "run.json"):
        assert (out_dir / name).stat().st_size > 0, name
    # what stderr may hold: the compile notice of a first run, and the run's end line
    for line in out.stderr.splitlines():
        assert line.startswith(("hil demo: compiling kernels (first run only) ", "hil demo: kernels compiled in ",
                                "hil demo: run ended at t = 3.000 s")), line


SHORT_RUN = """
name = "arm2_short"
description = "arm2 holding still for a tenth of a second"
mechanism = "arm2"
[timing]
period_s = 0.001
duration_s = 0.1
[trajectory]
kind = "sine"
offset_rad = [0.0, 1.0]
amplitude_rad = [0.0, 0.0]
frequency_hz = [0.5, 0.5]
[control]
q0_rad = [0.0, 1.0]
"""


def test_a_run_under_cprofile_leaves_through_the_interpreter_so_the_profile_is_written(tmp_path):
    # `hil run` leaves at once when done (no teardown of the numeric stack), except under a
    # profiler, whose report is written at the interpreter's exit
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT_RUN)
    profile = tmp_path / "run.prof"
    out = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(profile), "-m", "redundant_hil", "run", str(scenario), "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode in (0, 1), out.stderr
    assert json.loads(out.stdout)["scenario"] == "arm2_short"
    assert profile.stat().st_size > 0


def test_a_reader_that_goes_away_ends_the_command_quietly():
    # `hil scenarios | head -0`: the reader is gone before the listing; no error line, no traceback
    proc = subprocess.Popen([sys.executable, "-m", "redundant_hil", "scenarios"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert err == "", err
    assert proc.returncode == 141

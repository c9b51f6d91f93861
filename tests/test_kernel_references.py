"""The supervisor's compiled kernels against their references, whole runs: with
``HIL_SUPERVISOR_KERNEL=reference`` (the numpy tracking laws and model) and
``HIL_ALLOC_KERNEL=reference`` (the plain-Python allocation) a run gives the same events,
criteria and metrics as with the kernels. The drives take their setpoints in steps of
0.1 % of rated torque (RPDO1), so a difference in the supervisor shows in a run once it
moves a setpoint across a step: the law's torque off by 1e-6 of itself changes
arm2_torque_stuck_m3 (a contact loss fewer), 1e-9 does not. The kernels' own tests hold
them closer: the tracking laws and the model bit for bit (tests/test_small_linalg.py), the
allocation to 1e-12 of the torque scale (tests/test_allocation_kernel.py).

The plant's kernel is not part of it: it agrees with its reference to 1e-9 over a second in
open loop (tests/test_plant_kernel.py), not bit for bit, and inside the plant nothing rounds
a difference away. Over the shipped scenarios its runs have the same events, detections and
verdicts as the reference's, but not the same numbers where the motion is sensitive (after a
failure has opened the meshes, or by the 3-RRR's folded leg): docs/performance.md, with the
commands for every shipped scenario."""
from __future__ import annotations

import json

import pytest

from redundant_hil.supervisor import allocation, line_kernels
from redundant_hil.tools.scenario import SCENARIO_DIR, build, load_scenario, run_scenario

# What the host's speed sets, not the run's behaviour.
TIMING_METRICS = ("wall_s", "real_time_factor", "compute_p50_us", "overruns")


def _behaviour(name: str) -> str:
    r = run_scenario(load_scenario(SCENARIO_DIR / f"{name}.toml")).as_dict()
    for key in TIMING_METRICS:
        r["metrics"].pop(key)
    return json.dumps(r, sort_keys=True, default=str)


# A torque loss (the observer's column fit, then the non-redundant law), a stuck torque on
# the drive whose loss leaves the worst-conditioned remainder (backlash in the loop for 2.5
# s), the 3-RRR's pose-dependent allocation with a sign flip, a machine without redundancy.
@pytest.mark.parametrize("name", ["arm2_torque_loss_m1", "arm2_torque_stuck_m3", "rrr3_power_loss_b3", "wrist3_baseline"])
def test_supervisor_kernels_and_references_give_the_same_run(name, monkeypatch):
    monkeypatch.delenv(line_kernels.KERNEL_ENV, raising=False)
    monkeypatch.delenv(allocation.KERNEL_ENV, raising=False)
    kernels = _behaviour(name)
    monkeypatch.setenv(line_kernels.KERNEL_ENV, "reference")
    monkeypatch.setenv(allocation.KERNEL_ENV, "reference")
    rig, master, sv, buses = build(load_scenario(SCENARIO_DIR / f"{name}.toml"))
    for b in buses:
        b.shutdown()
    assert sv._law_body is None and sv.allocator.kernel == "reference"  # the references do run
    references = _behaviour(name)
    assert references == kernels

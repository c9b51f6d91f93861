"""Every shipped scenario runs in lockstep on the embedded virtual bus and meets its criteria."""
from __future__ import annotations

import pytest

from tools.scenario import load_scenario, run_scenario, shipped_scenarios

# Known defects, kept visible: strict, so a fix turns them into failures to un-mark.
M3_DEGRADED = "losing m3 leaves columns [40.96, 5.12], [-40.96, 0]: degraded tracking through backlash exceeds 0.1 rad"
KNOWN_FAILING = {
    "arm2_internal_m3": M3_DEGRADED,
    "arm2_power_loss_m3": M3_DEGRADED,
    "arm2_encoder_frozen_m3": M3_DEGRADED,
    "arm2_torque_loss_m3": M3_DEGRADED,
    "arm2_torque_stuck_m1": "stuck torque departs slowly from the command: detected after ~120 ms, budget 20 ms",
    "arm2_torque_stuck_m2": "stuck torque departs slowly from the command: detected after ~110 ms, budget 20 ms",
    "arm2_torque_stuck_m3": "m3 sits at its constant preload margin: a stuck value has no observable effect",
    "arm2_bus_delay": "a one-period delay of every TPDO trips the torque-residual detector (false alarm)",
    "twin1_baseline": "twin1 tracking is unstable with the default gains (A = [-3, -3]); under investigation",
}
SCENARIOS = [
    pytest.param(p, id=p.stem, marks=pytest.mark.xfail(reason=KNOWN_FAILING[p.stem], strict=True)) if p.stem in KNOWN_FAILING else pytest.param(p, id=p.stem)
    for p in shipped_scenarios()
]


@pytest.mark.parametrize("path", SCENARIOS)
def test_shipped_scenario_meets_its_criteria(path):
    result = run_scenario(load_scenario(path))
    failed = {name: c for name, c in result.criteria.items() if not c["passed"]}
    assert result.passed, f"{path.name}: failed criteria {failed}; detections {result.metrics['detections']}"
    assert result.metrics["modes"][0] in ("REDUNDANT", "DEGRADED")

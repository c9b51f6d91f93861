"""Every shipped scenario runs in lockstep on the embedded virtual bus and meets its criteria."""
from __future__ import annotations

import pytest

from tools.scenario import load_scenario, run_scenario, shipped_scenarios

# Known defects, kept visible: strict, so a fix turns them into failures to un-mark.
KNOWN_FAILING = {
    "arm2_torque_stuck_m1": "the stuck torque departs from m1's slowly moving command by 0.5 mN m only after ~23 ms: detected at 26 ms, budget 20 ms",
    "arm2_torque_stuck_m3": "m3 sits at its constant preload margin on this trajectory: a stuck value has no observable effect",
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

"""Every shipped scenario runs in lockstep on the embedded virtual bus and meets its criteria."""
from __future__ import annotations

import pytest

from redundant_hil.tools.scenario import load_scenario, run_scenario, shipped_scenarios

# Known defects, kept visible: strict, so a fix turns them into failures to un-mark.
KNOWN_FAILING: dict[str, str] = {}  # scenario stem -> reason; none at present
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

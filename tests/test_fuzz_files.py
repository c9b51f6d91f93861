"""Property tests of the file parsers: any value at any key of a valid scenario, mechanism or
machine file gives either a checked model or the one error class of its file kind -- never
another exception. Small for CI; `HYPOTHESIS_PROFILE=soak` runs many more examples
(docs/robustness.md, "Soak")."""
from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from redundant_hil import mechanism
from redundant_hil.mechanism import MechanismError
from redundant_hil.mechanism.files import from_dict
from redundant_hil.mechanism.schema import MAX_DURATION_S
from redundant_hil.tools.machine import MachineError, parse_machine
from redundant_hil.tools.scenario import SCENARIO_DIR, ScenarioError, parse_scenario

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
settings.register_profile("ci", max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("soak", max_examples=20_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

SCENARIOS = [tomllib.loads(p.read_text()) for p in (SCENARIO_DIR / "arm2_babbling.toml", SCENARIO_DIR / "arm2_bus_delay.toml", SCENARIO_DIR / "rrr3_circle.toml")]
MECH = tomllib.loads((ROOT / "tests" / "data" / "arm2_teeth.toml").read_text())
MACHINE = tomllib.loads((ROOT / "docs" / "examples" / "arm2_machine.toml").read_text())

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70), st.integers(min_value=-5, max_value=5),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(min_value=-2, max_value=2), st.text(max_size=8),
    st.sampled_from(["m1", "bus", "arm2", "sine", "path", "internal", "babbling", "delay", "REDUNDANT"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)), max_leaves=8)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _mutated(base, data):
    import copy

    doc = copy.deepcopy(base)
    for _ in range(data.draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        path = data.draw(st.sampled_from(paths))
        parent = doc
        for part in path[:-1]:
            parent = parent[part]
        if data.draw(st.booleans()) or not isinstance(parent, dict):
            parent[path[-1]] = data.draw(values)
        else:
            parent[data.draw(st.text(min_size=1, max_size=6))] = data.draw(values)
    return doc


@given(st.data())
def test_any_scenario_value_is_checked_or_refused(data):
    doc = _mutated(data.draw(st.sampled_from(SCENARIOS)), data)
    try:
        sc = parse_scenario(doc, Path("fuzz.toml"))
    except ScenarioError as exc:
        text = str(exc)
        assert "\n" not in text and text.startswith("fuzz.toml")
        return
    assert 0 < sc.duration_s <= MAX_DURATION_S and math.isfinite(sc.period_s)
    assert all(0 <= f.at_s < sc.duration_s for f in sc.faults)
    assert sc.preload_margin_nm < min(line.max_torque_nm for line in sc.mechanism.lines)


@given(st.data())
def test_any_mechanism_value_is_checked_or_refused(data):
    doc = _mutated(MECH, data)
    try:
        mech = from_dict(doc, "fuzz.toml")
    except MechanismError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("fuzz.toml")
        return
    assert all(math.isfinite(line.max_torque_nm) and line.max_torque_nm <= 1e4 for line in mech.lines)
    assert 1e-6 <= mech.substep_s <= 1e-2


@given(st.data())
def test_any_machine_value_is_checked_or_refused(data):
    doc = _mutated(MACHINE, data)
    try:
        m = parse_machine(doc, Path("fuzz.toml"))
    except MachineError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("fuzz.toml")
        return
    assert len(m.node_ids) == m.mechanism.k and all(1 <= n <= 127 for n in m.node_ids)


@pytest.mark.parametrize("name", mechanism.names())
def test_every_built_in_mechanism_name_still_loads(name):
    assert mechanism.load(name).k >= 1

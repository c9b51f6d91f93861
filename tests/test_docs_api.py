"""The examples of docs/api.md, run as they are written."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "api.md").read_text(), re.S)


def test_the_api_document_has_its_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_api_example_runs(i, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(compile(BLOCKS[i], f"docs/api.md block {i + 1}", "exec"), scope)
    out = capsys.readouterr().out
    if i == 0:
        end = scope["end"]
        assert end.cause == "end", end.line()
        events = [(e.mode, e.cause) for e in scope["sv"].events]
        assert [e for e in events if e[1] != "end: braking"] == [("REDUNDANT", "start")], events
        assert abs(scope["rig"].state.q[0] - 0.15) < 0.02  # the plant followed the reference fed each cycle
    else:
        assert "node 2: identity 0x1018:2 (product code) is 0x00002402, expected 0x00001234" in out

"""The malformed-file corpus (tests/data/malformed, written by its make_corpus.py): every
file is refused by its `hil` command before anything runs, with one line naming the file,
the key path, the value and what was expected -- no traceback, no hang, no silent run."""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from redundant_hil.tools.cli import main

CORPUS = Path(__file__).resolve().parent / "data" / "malformed"
FILES = sorted(CORPUS.glob("*.toml"))


def _command(path: Path, tmp_path: Path) -> list[str]:
    kind = path.name.split("_", 1)[0]
    return {
        "sc": ["run", str(path), "--json"],
        "mech": ["analyze", str(path)],
        "machine": ["supervisor", "--machine", str(path)],
        "sweep": ["campaign", str(path), "--out", str(tmp_path / "out")],
    }[kind]


def _expected(path: Path) -> str:
    first = path.read_bytes().split(b"\n", 1)[0].decode()
    assert first.startswith("# expect: "), path
    return first[len("# expect: "):]


def test_the_corpus_is_large_and_covers_every_file_kind():
    kinds = {f.name.split("_", 1)[0] for f in FILES}
    assert len(FILES) >= 100 and kinds == {"sc", "mech", "machine", "sweep"}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_malformed_file_gives_one_clear_line(path, tmp_path, capsys):
    t0 = time.monotonic()
    code = main(_command(path, tmp_path))
    elapsed = time.monotonic() - t0
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("hil campaign: 0 run")]
    assert code == 2, (code, err)
    assert out == "", "a refused file must not run"
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert path.name in lines[0] or "nowhere.toml" in lines[0], lines[0]
    assert _expected(path) in lines[0], lines[0]
    assert elapsed < 20, f"{path.name}: {elapsed:.1f} s to refuse"


def test_an_oversized_file_is_refused_unread(tmp_path, capsys):
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (2 << 20) + "\n")
    assert main(["run", str(big)]) == 2
    err = capsys.readouterr().err
    assert "larger than" in err and str(big) in err


def test_the_export_to_a_missing_folder_is_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["export", "dbc", "-o", "/missing/dir/a.dbc"])
    assert "cannot write /missing/dir/a.dbc" in str(exc.value.code)

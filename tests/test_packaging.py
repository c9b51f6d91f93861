"""The distribution installs one import package, `redundant_hil`, and the `hil` script."""
from __future__ import annotations

import subprocess
import sys
from importlib import metadata

import pytest

import redundant_hil


def _installed_files():
    # the installed distribution, not an .egg-info a build left in the source tree (the cwd)
    site = [p for p in sys.path if p.endswith("site-packages")]
    dist = next(d for d in metadata.distributions(path=site) if d.metadata["Name"] == "redundant-hil")
    return dist, [str(f) for f in (dist.files or [])]


def test_one_top_level_import_package():
    dist, files = _installed_files()
    top_level = (dist.read_text("top_level.txt") or "").split()
    if any("__editable__" in f for f in files):
        pytest.skip("an editable install maps the source tree; the check is for a built install (CI)")
    assert top_level == ["redundant_hil"]
    code = [f for f in files if f.endswith(".py")]
    assert code and all(f.startswith("redundant_hil/") for f in code), [f for f in code if not f.startswith("redundant_hil/")][:5]


def test_version_and_module_entry_point():
    assert redundant_hil.__version__ == metadata.version("redundant-hil")
    proc = subprocess.run([sys.executable, "-m", "redundant_hil", "--version"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"hil (redundant-hil) {redundant_hil.__version__}"


def test_no_generic_top_level_name_is_importable(tmp_path):
    # from a neutral folder (not the source tree): only the namespace is installed
    code = ("import importlib.util as u; "
            "print(' '.join(n for n in ('drive', 'mechanism', 'plant', 'protocol', 'scenarios', 'tools') if u.find_spec(n)));"
            "import redundant_hil.supervisor.supervisor, redundant_hil.drive.emulated")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == []

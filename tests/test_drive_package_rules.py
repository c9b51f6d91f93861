"""Layering: protocol/ imports nothing of the project; drive/ imports only protocol/."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = {"protocol", "drive", "plant", "mechanism", "supervisor", "tools", "scenarios"}


def imported_project_packages(package: str) -> set[str]:
    found = set()
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name.removeprefix("redundant_hil.") for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module == "redundant_hil":
                names = [a.name for a in node.names]  # from redundant_hil import mechanism
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module.removeprefix("redundant_hil.")]
            else:
                continue
            found |= {n.split(".")[0] for n in names} & PROJECT
    return found


def test_protocol_depends_on_nothing_of_the_project():
    assert imported_project_packages("protocol") <= {"protocol"}


def test_drive_depends_only_on_protocol():
    assert imported_project_packages("drive") <= {"drive", "protocol"}

"""The layout's rule (issue 13): no import circle, between modules or between packages."""

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_no_import_circle():
    spec = importlib.util.spec_from_file_location("check_imports", REPO / "scripts" / "check_imports.py")
    check_imports = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_imports)
    assert check_imports.check() == []

"""The layout's rules (issues 13, 26): no import circle, between modules or between packages; no
import across a wall: msgs imports nothing of pipeline, node or replay, and the scan and object
paths of pipeline.method do not import each other (nor does what both use import either)."""

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _check_imports():
    spec = importlib.util.spec_from_file_location("check_imports", REPO / "scripts" / "check_imports.py")
    check_imports = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_imports)
    return check_imports


@pytest.mark.slow
def test_no_import_circle():
    assert _check_imports().check() == []


@pytest.mark.slow
def test_no_import_across_a_wall():
    assert _check_imports().check_walls() == []


def test_the_walls_catch_each_crossing(tmp_path):
    """A tree that breaks every wall, one import each (a deferred one too): each is reported, and
    an import the walls allow (scan -> common) is not."""
    ci = _check_imports()
    files = {
        "msgs/__init__.py": "",
        "msgs/wire.py": "from pipeline.errors import InputError\nimport replay.bag\n",
        "node/__init__.py": "",
        "replay/__init__.py": "",
        "replay/bag.py": "",
        "pipeline/__init__.py": "",
        "pipeline/errors.py": "",
        "pipeline/method/__init__.py": "",
        "pipeline/method/common/__init__.py": "",
        "pipeline/method/common/io.py": "def f():\n    from pipeline.method.objects import net\n",
        "pipeline/method/scan/__init__.py": "",
        "pipeline/method/scan/net.py": "from pipeline.method.common import io\nfrom ..objects.net import g\n",
        "pipeline/method/objects/__init__.py": "",
        "pipeline/method/objects/net.py": "def g():\n    import pipeline.method.scan.net\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    found = ci.crossings(ci.import_graph(ci.modules(tmp_path)))
    assert found == [
        "msgs.wire -> pipeline.errors",
        "msgs.wire -> replay.bag",
        "pipeline.method.common.io -> pipeline.method.objects.net",
        "pipeline.method.objects.net -> pipeline.method.scan.net",
        "pipeline.method.scan.net -> pipeline.method.objects.net",
    ]

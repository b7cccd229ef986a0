"""Where numba keeps the compiled kernels (pipeline.method.scan.kernels, pipeline.method.objects.kernels:
`cache=True`).

numba caches next to the source (`pipeline/method/scan/__pycache__`, `pipeline/method/objects/__pycache__`)
when those folders are writable, else
in the user's cache folder, and fails at import ("cannot cache function") when neither is. An
install owned by root, or a read-only container image, has a read-only package folder, and numba
does not even read the cache there: every start would compile again (~30 s here, issue 25). So,
before the kernels are defined (each kernel module imports this one first):

* NUMBA_CACHE_DIR set: numba's, untouched;
* both kernel packages' `__pycache__` writable: numba's default (the cache `scripts/setup.sh` warms);
* else the first writable of $XDG_CACHE_HOME/sapcu/numba, ~/.cache/sapcu/numba, and
  <tmp>/sapcu-numba-<uid>, seeded with each kernel package's cache files (those set-up compiled)
  where it lacks them, so a read-only install loads them rather than compiling.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

METHOD_DIR = Path(os.path.abspath(__file__)).parents[1]  # pipeline/method, as numba names it (no resolve)
KERNEL_DIRS = (METHOD_DIR / "scan", METHOD_DIR / "objects")  # the folders of the kernel modules (kernels.py)
_chosen: str | None = None


def _writable(folder: Path) -> bool:
    """numba's own test: the folder can be made and a file written in it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
        return True
    except OSError:
        return False


def _subpath(source_dir: Path) -> str:
    """numba's folder under NUMBA_CACHE_DIR for sources in source_dir (UserProvidedCacheLocator)."""
    return f"{source_dir.name}_{hashlib.sha1(str(source_dir).encode()).hexdigest()}"


def user_cache_dirs() -> list[Path]:
    """The fallback folders, in order of preference."""
    out = []
    if os.environ.get("XDG_CACHE_HOME"):
        out.append(Path(os.environ["XDG_CACHE_HOME"]) / "sapcu" / "numba")
    out.append(Path.home() / ".cache" / "sapcu" / "numba")
    out.append(Path(tempfile.gettempdir()) / f"sapcu-numba-{os.getuid() if hasattr(os, 'getuid') else 0}")
    return out


def seed(shipped: Path, cache_dir: Path, package_dir: Path) -> int:
    """Copy the kernel cache files (.nbi index, .nbc code) of shipped into cache_dir where numba
    looks for package_dir's kernels under NUMBA_CACHE_DIR=cache_dir, unless already there; returns
    how many. The index keys on the source's content hash, so a copy stays valid (and a stale one
    is recompiled by numba, never used)."""
    if not shipped.is_dir():
        return 0
    target = cache_dir / _subpath(package_dir)
    target.mkdir(parents=True, exist_ok=True)
    n = 0
    for f in shipped.iterdir():
        if f.suffix in (".nbi", ".nbc") and not (target / f.name).exists():
            shutil.copy2(f, target / f.name)
            n += 1
    return n


def configure(package_dirs: tuple[Path, ...] | list[Path] = KERNEL_DIRS, fallbacks: list[Path] | None = None) -> str:
    """Choose the cache folder of the kernels in package_dirs (rules above); returns it ("" for
    numba's default, next to the sources). Sets NUMBA_CACHE_DIR (and numba.config.CACHE_DIR when
    numba is already imported): one folder for every package, each package's files seeded."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    if all(_writable(d / "__pycache__") for d in package_dirs):
        return ""
    chosen = next((d for d in (fallbacks or user_cache_dirs()) if _writable(d)), None)
    if chosen is None:
        return ""  # nowhere to write: numba says so at import
    for d in package_dirs:
        seed(d / "__pycache__", chosen, d)
    os.environ["NUMBA_CACHE_DIR"] = str(chosen)
    if "numba" in sys.modules:
        sys.modules["numba"].config.CACHE_DIR = str(chosen)
    return str(chosen)


def ensure() -> str:
    """configure() once per process."""
    global _chosen
    if _chosen is None:
        _chosen = configure()
    return _chosen

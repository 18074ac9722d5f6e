"""Numba cache placement.

Numba keys its on-disk cache by the source file of each compiled function only; a change
to a helper in another module that the function inlines does not invalidate it. We
therefore put the cache in a folder named by a hash of the whole package's sources, so
any source change compiles afresh. A user's NUMBA_CACHE_DIR is respected.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba


def _source_hash() -> str:
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def configure_cache() -> None:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "flocktwin"
    target = base / f"numba-{_source_hash()}"
    if numba.config.CACHE_DIR != str(target):
        target.mkdir(parents=True, exist_ok=True)
        numba.config.CACHE_DIR = str(target)


configure_cache()

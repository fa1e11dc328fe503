"""The project's cache directory: derived files rebuilt on demand, never committed."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path


def cache_dir() -> Path:
    """`$TOKENSTEER_CACHE`, default `~/.cache/tokensteer`."""
    return Path(os.environ.get("TOKENSTEER_CACHE", Path.home() / ".cache" / "tokensteer"))


def cached_build(name: str, build: Callable[[Path], object]) -> Path:
    """`cache_dir()/name`, built once by `build(tmp_dir)` and moved into place atomically.

    Two processes building at once both succeed: the first rename wins, the other's copy is dropped.
    """
    final = cache_dir() / name
    if final.is_dir():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=final.parent))
    try:
        build(tmp)
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final

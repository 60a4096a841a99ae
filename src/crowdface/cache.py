"""The one disk cache (rigs, population models) and the content digests that key it and
version crowdface's files.

Entries are numpy .npz archives named by a digest of everything they depend on, so a
stale entry is never read: a changed input makes a new name. Writes go through a
temporary file and a rename, so a crash leaves no half-written entry; an unreadable
entry is rebuilt, and an unwritable cache only costs the rebuild next time.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from crowdface.numerics import use_one_blas_thread

# A version digest of a file: 16 hex digits (64 bits) name a population or measurement
# file's content unambiguously in crowd.json while staying readable.
VERSION_DIGITS = 16


def cache_dir() -> Path:
    root = os.environ.get("CROWDFACE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.join(Path.home(), ".cache")), "crowdface")
    return Path(root)


def bytes_digest(data: bytes, digits: int | None = None) -> str:
    return hashlib.sha256(data).hexdigest()[:digits]


def file_digest(path: Path, digits: int | None = None) -> str:
    return bytes_digest(Path(path).read_bytes(), digits)


def key_of(parts) -> str:
    """A cache key for any JSON-serialisable description of an entry's inputs."""
    return bytes_digest(json.dumps(parts, sort_keys=True, default=str).encode(), 24)


def cached_arrays(kind: str, key: str, build: Callable[[], dict[str, np.ndarray]],
                  valid: Callable[[dict[str, np.ndarray]], bool] = lambda _a: True) -> dict[str, np.ndarray]:
    """The arrays of entry `kind`/`key`, built by `build()` when absent, damaged or not `valid`."""
    path = cache_dir() / kind / f"{key}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                arrays = {name: z[name] for name in z.files}
            if valid(arrays):
                return arrays
        except (OSError, ValueError, KeyError, EOFError):
            pass  # a damaged entry is rebuilt below
    use_one_blas_thread()  # a cached entry outlives its process: its bits must not be its thread count's
    arrays = build()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
    except OSError:
        pass  # an unwritable cache only costs the rebuild next time
    return arrays

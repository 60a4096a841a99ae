"""What a member's bits depend on besides the seed and the request, and the settings that keep
them the same wherever a crowd is made.

- **BLAS threads.** OpenBLAS splits a product's sums otherwise on more threads: the thesis
  solver's landmarks and a 7-member export batch came out different on one and two threads.
  Importing crowdface puts its process on one BLAS thread.
  What makes members runs on one BLAS thread (`one_blas_thread`: every command from its start,
  and the library's entries: sampling, the export, the body solve, the solvers' and models'
  builds), in every process, whatever its cores; the process stays on one thread afterwards.
- **numpy, its BLAS, and the kernels both picked for this CPU** (`numeric_build`): OpenBLAS
  chooses its kernels per CPU (Haswell, SkylakeX, ...), numpy its SIMD loops. A cluster whose
  workers report another build is refused; a run is resumed only on its own build.
- **Dask's malloc setting** (`undo_dask_malloc_trim`), which costs speed, not bits.
"""

from __future__ import annotations

import functools
import importlib
import os
import sys

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

def use_one_blas_thread() -> None:
    """From here on this process computes on one BLAS thread, whatever it had (set again at
    each entry into crowdface's numerics, as a caller may have raised it since). Not put back
    afterwards: threadpoolctl's limits are process-wide and each exit restores what its
    entry saw, so one thread leaving left another thread's batch on two threads (the studio
    exports in threads), and restoring from worker threads left the count at random. Once a
    process's main thread has set the count, OpenBLAS 0.3.31 ignores another thread's setting
    (seen here): the command line sets it in its main thread, before any other starts.
    scipy's own OpenBLAS is loaded first: a limit reaches only the libraries loaded."""
    importlib.import_module("scipy.linalg")
    threadpool_limits(limits=1)


def one_blas_thread(fn):
    """`fn` on one BLAS thread (use_one_blas_thread)."""
    @functools.wraps(fn)
    def on_one_thread(*args, **kwargs):
        use_one_blas_thread()
        return fn(*args, **kwargs)
    return on_one_thread


# From the moment crowdface is imported: what a process builds once and keeps (the engine,
# the body targets carried through the face rig, their Jacobians) must not be built on the
# caller's BLAS threads before its first entry limits them. A test module that shaped a body
# before sampling anything kept Jacobians of two threads, and its crowd's files differed
# from a Dask worker's.
use_one_blas_thread()


def numeric_build() -> str:
    """numpy's version and the SIMD targets its loops dispatch to on this CPU, and numpy's and
    scipy's own BLAS with the kernels it picked (another library's BLAS in the process is not
    crowdface's: it is left out). scipy's BLAS is loaded first, so that a fresh worker lists
    what a busy process does."""
    importlib.import_module("scipy.linalg")
    umath = importlib.import_module("numpy._core._multiarray_umath")
    features = getattr(umath, "__cpu_features__", {})
    dispatch = [target for target in getattr(umath, "__cpu_dispatch__", []) if features.get(target)]
    ours = [lib for lib in threadpool_info() if lib["user_api"] == "blas"
            and any(part in lib.get("filepath", "") for part in ("numpy", "scipy"))]
    blas = sorted(f"{lib['internal_api']} {lib['version']} {lib.get('architecture') or ''}".strip() for lib in ours)
    return f"numpy {np.__version__} ({' '.join(dispatch) or 'baseline'}), {', '.join(blas) or 'no BLAS found'}"


# glibc's malloc thresholds for a batch's temporaries (mallopt's M_MMAP_THRESHOLD, at glibc's
# 64-bit maximum, and M_TRIM_THRESHOLD twice that, as glibc's own dynamic rule pairs them).
MMAP_THRESHOLD_BYTES = 32 * 2**20
TRIM_THRESHOLD_BYTES = 64 * 2**20
_malloc_tuned = False


def undo_dask_malloc_trim() -> None:
    """Dask's nanny starts its workers with MALLOC_TRIM_THRESHOLD_=65536 (to give memory back
    to the system), which pins glibc's mmap threshold at 128 KiB: every numpy temporary larger
    than that (a body's 26,756 triangles' coordinates are 214 KB) is then mapped and unmapped
    at each use, faulting in fresh pages. A batch ran 2.4x slower on a Dask worker than on a
    local one (the skin's volume sum 1.8 against 0.28 ms); with these thresholds restored, as
    fast. A worker's memory then stays at what a batch needs, as a local worker's does."""
    global _malloc_tuned
    if _malloc_tuned or "MALLOC_TRIM_THRESHOLD_" not in os.environ or not sys.platform.startswith("linux"):
        return
    import ctypes

    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # malloc.h
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    except (OSError, AttributeError):  # not glibc (musl): its malloc has no such thresholds
        pass
    _malloc_tuned = True

"""Keep numpy's BLAS on one thread while the server runs.

The server is one event-loop thread doing many *small* matrix products
(57 × 10 by 10 × 3N, the mesh 3N × 13 by 13 × 10k). OpenBLAS splits
products above a size threshold across all cores. On the 2-core lab machine,
with the renderer thread, the OSC receiver and often another program busy,
those helper threads wait for a core and each product takes several times
longer: measured here, the mesh product for 4 frames went from 36 µs/frame
on one thread to 315 µs/frame (median 780) with the default two. One thread
is both faster and steadier for this workload.

``limit_blas_threads`` finds the OpenBLAS that numpy loaded (Linux:
``/proc/self/maps``) and calls its ``set_num_threads`` through ctypes. Where
that is not possible (another BLAS, another OS) it does nothing and returns
None; the server still works, only with more jitter. ``OPENBLAS_NUM_THREADS=1``
in the environment before start has the same effect.
"""

from __future__ import annotations

import ctypes
from typing import Any

__all__ = ["limit_blas_threads"]

_SYMBOLS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


def _openblas() -> tuple[Any, Any] | None:
    import numpy  # noqa: F401  (loads the BLAS)

    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "openblas" in line.lower()})
    except OSError:
        return None
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                return getattr(lib, set_name), getattr(lib, get_name)
    return None


def limit_blas_threads(n_threads: int = 1) -> int | None:
    """Set OpenBLAS's thread count; return the previous count, or None if not possible.

    Parameters
    ----------
    n_threads : int
        Threads BLAS may use (>= 1).
    """
    found = _openblas()
    if found is None:
        return None
    set_threads, get_threads = found
    get_threads.restype = ctypes.c_int
    try:
        previous = int(get_threads())
        set_threads(ctypes.c_int(max(1, int(n_threads))))
    except Exception:  # a foreign ABI: leave BLAS alone
        return None
    return previous

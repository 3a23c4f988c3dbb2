"""How many threads numpy's OpenBLAS may use in the lab's process.

The web lab shares its CPUs with the browsers that watch it (and on a small machine a browser
without a GPU renders the 3D view on the CPU). OpenBLAS then splits the servo's large products
(L^T L over every pixel) over threads that keep pre-empting each other: measured on the 2-CPU
development machine with one browser attached, one BLAS thread ran the servo 2-3x faster than
two. Setting OPENBLAS_NUM_THREADS before numpy is imported does the same; this does it at run
time through the library's own setter.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
            "openblas_set_num_threads")
_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads64_",
            "openblas_get_num_threads")


def _loaded_openblas() -> list[str]:
    import numpy  # noqa: F401 - loads the library

    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    return sorted({line.split()[-1] for line in maps.splitlines()
                   if "openblas" in line.lower() and line.split()[-1].startswith("/")})


def _call(names: tuple[str, ...], *args):
    for path in _loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in names:
            fn = getattr(lib, name, None)
            if fn is not None:
                return True, fn(*args)
    return False, None


def set_blas_threads(n: int) -> bool:
    """Limit OpenBLAS to ``n`` threads; False if no OpenBLAS setter was found (nothing changes)."""
    if n < 1:
        raise ValueError("BLAS threads must be >= 1")
    found, _ = _call(_SETTERS, ctypes.c_int(int(n)))
    return found


def blas_threads() -> int | None:
    """The current OpenBLAS thread count, or None if unknown."""
    found, value = _call(_GETTERS)
    return int(value) if found else None

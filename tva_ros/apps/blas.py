"""The BLAS thread count of numpy's OpenBLAS, set at run time (no new dependency).

``tva analyze`` runs two processes on two cores (``apps.analyze_helper``): OpenBLAS' own thread
pool (one thread per core by default) then oversubscribes the cores, and its threads spin while
the other process needs the core. One BLAS thread per process is faster there (measured, README
"tva analyze, end to end"). ``OPENBLAS_NUM_THREADS`` only acts before numpy is loaded, so the
count is set through the library numpy loaded (``openblas_set_num_threads``; numpy's wheels
export it with a ``scipy_`` prefix). Where no such library is found (another BLAS), nothing is
changed: the numbers do not depend on it, only the speed.
"""
from __future__ import annotations

import ctypes
import glob
import os
from contextlib import contextmanager
from collections.abc import Iterator

_NAMES = (('scipy_openblas_set_num_threads64_', 'scipy_openblas_get_num_threads64_'),
          ('openblas_set_num_threads64_', 'openblas_get_num_threads64_'),
          ('openblas_set_num_threads', 'openblas_get_num_threads'))
_api: tuple | None = None
_searched = False


def _openblas() -> tuple | None:
    """(set, get) of the OpenBLAS numpy loaded, or None (searched once)."""
    global _api, _searched
    if _searched:
        return _api
    _searched = True
    import numpy as np
    libs = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), 'numpy.libs')
    for path in sorted(glob.glob(os.path.join(libs, '*openblas*'))):
        try:
            lib = ctypes.CDLL(path)                 # already loaded by numpy: the same handle
        except OSError:
            continue
        for set_name, get_name in _NAMES:
            set_f, get_f = getattr(lib, set_name, None), getattr(lib, get_name, None)
            if set_f is not None and get_f is not None:
                set_f.argtypes, set_f.restype = [ctypes.c_int], None
                get_f.argtypes, get_f.restype = [], ctypes.c_int
                _api = (set_f, get_f)
                return _api
    return None


def blas_threads() -> int | None:
    """The current OpenBLAS thread count, or None (no OpenBLAS found)."""
    api = _openblas()
    return None if api is None else int(api[1]())


@contextmanager
def limit_blas_threads(threads: int) -> Iterator[int | None]:
    """Within the block, at most ``threads`` BLAS threads (the previous count restored after);
    yields the count in force, None without OpenBLAS. A process forked within inherits it."""
    if threads < 1:
        raise ValueError(f'BLAS threads must be at least 1, got {threads}')
    api = _openblas()
    if api is None:
        yield None
        return
    before = int(api[1]())
    api[0](min(threads, before))
    try:
        yield int(api[1]())
    finally:
        api[0](before)

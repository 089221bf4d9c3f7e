"""Run numpy's BLAS single-threaded inside SfM.

SfM's linear algebra is many small batched products plus a few long thin ones. OpenBLAS's
multi-threaded kernels gain nothing on these and, when other processes share the cores,
they slow down by an order of magnitude (threads spin waiting for a preempted peer). The
:func:`single_threaded_blas` context manager sets the thread count of every OpenBLAS that
is loaded in the process to 1 and restores it afterwards, the way ``threadpoolctl`` does;
where no OpenBLAS is found (MKL, Accelerate, unusual builds) it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
from typing import Iterator

_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_", "openblas_set_num_threads")
_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
            "openblas_get_num_threads64_", "openblas_get_num_threads")

_libs_cache: list | None = None


def _openblas_libs() -> list:
    global _libs_cache
    if _libs_cache is not None:
        return _libs_cache
    out = []
    try:
        import numpy  # noqa: F401  (make sure its BLAS is loaded)

        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        paths = []
    for p in paths:
        if not os.path.isfile(p):
            continue
        try:
            lib = ctypes.CDLL(p, mode=getattr(os, "RTLD_NOLOAD", 0) | ctypes.RTLD_GLOBAL)
        except OSError:
            continue
        setter = next((getattr(lib, n) for n in _SETTERS if hasattr(lib, n)), None)
        getter = next((getattr(lib, n) for n in _GETTERS if hasattr(lib, n)), None)
        if setter is not None and getter is not None:
            setter.argtypes = [ctypes.c_int]
            setter.restype = None
            getter.restype = ctypes.c_int
            out.append((setter, getter))
    _libs_cache = out
    return out


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Within the block, OpenBLAS uses one thread (restored on exit)."""
    libs = []
    try:
        libs = _openblas_libs()
    except Exception:  # never let a tuning knob break the computation
        libs = []
    saved = []
    for setter, getter in libs:
        try:
            saved.append((setter, int(getter())))
            setter(1)
        except Exception:
            pass
    try:
        yield
    finally:
        for setter, n in saved:
            try:
                setter(n)
            except Exception:
                pass

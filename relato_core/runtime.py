"""Process-wide settings that decide how fast the pipeline runs on a small CPU.

Two measured defects of the defaults on a 2-core host (a cold KITTI pair,
docs/notes/2026-12-16-every-scan-at-10hz.md):

- **The heap.** glibc serves an allocation above its mmap threshold (128 KiB at start, raised
  dynamically up to 32 MiB) with fresh ``mmap`` pages and returns them on free, so every
  multi-megabyte temporary of the encoder (``(1, 1024, 16, 32)`` float32 is 2 MiB) pays its page
  faults again. With the threshold fixed high and trimming off, freed blocks stay in the heap
  and are reused: one encode 39 -> 28 ms, the pair 195 -> 170 ms. The cost: the heap keeps its
  peak size (here ~100-200 MiB) instead of shrinking after each call.
- **numpy's BLAS threads.** OpenBLAS runs even a ``(N, 3) @ (3, 3)`` product on every core, and
  its idle threads then spin for a while (~0.1 s) before they sleep, taking the core that the
  other half of the work needs: the pair's preparation 118 -> 78 ms with one BLAS thread.

:func:`tune_process` applies both once per process (``pipeline.keep_heap``,
``pipeline.blas_threads``); each is a no-op where it does not apply (not glibc, no OpenBLAS).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
from typing import Any

__all__ = ['keep_heap', 'limit_blas_threads', 'tune_process']

_M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 512 << 20  # allocations below 512 MiB come from the heap
_TRIM_THRESHOLD = 1 << 30  # the heap is trimmed only when 1 GiB at its top is free

_lock = threading.Lock()
_heap_kept = False
_blas_limit: Any = None  # the threadpoolctl limiter in force (kept: it holds the setting)
_blas_threads: int | None = None  # the cap it set


def keep_heap() -> bool:
    """Fixes glibc's mmap threshold high and heap trimming off (once per process).

    Returns:
        Whether the setting is in effect (False: not glibc, or mallopt refused).
    """
    global _heap_kept
    with _lock:
        if _heap_kept:
            return True
        try:
            libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            return False
        mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        mallopt.restype = ctypes.c_int
        _heap_kept = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(
            mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
        )
        return _heap_kept


def limit_blas_threads(threads: int) -> None:
    """Caps the BLAS libraries loaded in this process (numpy's, scipy's) at ``threads``.

    Libraries loaded later are not capped: call it after importing numpy and scipy (the
    registrar does, at construction).
    """
    global _blas_limit, _blas_threads
    from threadpoolctl import threadpool_limits

    with _lock:
        if _blas_threads == int(threads):
            return  # already (each call inspects the loaded libraries: ~ms)
        _blas_limit = threadpool_limits(limits=int(threads), user_api='blas')
        _blas_threads = int(threads)


def tune_process(keep: bool, blas_threads: int) -> None:
    """Applies ``pipeline.keep_heap`` and ``pipeline.blas_threads`` (0: BLAS left as it is)."""
    import scipy.spatial  # noqa: F401 - load scipy's BLAS too, so that the cap reaches it

    if keep:
        keep_heap()
    if blas_threads > 0:
        limit_blas_threads(blas_threads)

"""numba, where it is installed: the compiled kernels of the inference path.

``HAVE_NUMBA`` says whether it is; :func:`njit` compiles a function with the project's settings
(cached on disk next to its module, or in the user's cache where that is read-only; bounds
unchecked; the GIL released) and leaves it as plain Python without numba, where every caller
keeps a numpy / torch / library path instead (each module's ``HAVE_NUMBA`` decides).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ['HAVE_NUMBA', 'njit']

try:
    import numba
except ImportError:  # pragma: no cover - numba is in requirements.txt
    numba = None

HAVE_NUMBA = numba is not None


def njit(fastmath: bool = False) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A decorator: ``numba.njit(cache=True, boundscheck=False, nogil=True, fastmath=...)``."""

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        if numba is None:
            return fn
        return numba.njit(cache=True, boundscheck=False, nogil=True, fastmath=fastmath)(fn)

    return wrap

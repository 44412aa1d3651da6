"""Compiled inference kernels (numba): what the packed Ge-Latto layer does after its scores.

:func:`attend_packed` is the softmax of each centre's scores over its slots inside the ball, per
group of channels, and the attention-weighted sum of ``value + pos`` over them, in one pass over
the slots (torch needs a scatter into dense slots, the softmax, a gather back, a broadcast
multiply and an ``index_add_``: ~1.6 ms of a 1,024-point layer of a KITTI scan here, the kernel
~0.5 ms). The same values as the torch path to float rounding (tested). Without numba,
:data:`HAVE_NUMBA` is False and the layer keeps the torch path.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ['HAVE_NUMBA', 'applies', 'attend_packed', 'warm_up']

try:
    import numba
except ImportError:  # pragma: no cover - numba is in requirements.txt
    numba = None

HAVE_NUMBA = numba is not None
# A centre whose exp-sum (scores shifted by the group's maximum over all slots) is below this
# is redone with its own maximum: it cannot underflow to a zero sum then.
_TINY = 1e-20


def _attend(score, ex, rows, cols, vals, pos, out):  # pragma: no cover - compiled
    G, E = score.shape
    C = vals.shape[1]
    cg = C // G
    inv = np.empty(G, np.float32)
    w = np.empty(C, np.float32)
    e0 = 0
    while e0 < E:
        n = rows[e0]
        e1 = e0 + 1
        while e1 < E and rows[e1] == n:
            e1 += 1
        for g in range(G):
            s = np.float32(0.0)
            for e in range(e0, e1):
                s += ex[g, e]
            if s < _TINY:
                m = score[g, e0]
                for e in range(e0 + 1, e1):
                    m = max(m, score[g, e])
                s = np.float32(0.0)
                for e in range(e0, e1):
                    ex[g, e] = np.exp(score[g, e] - m)
                    s += ex[g, e]
            inv[g] = np.float32(1.0) / s
        for e in range(e0, e1):
            for g in range(G):
                a = ex[g, e] * inv[g]
                for c in range(g * cg, (g + 1) * cg):
                    w[c] = a
            j = cols[e]
            for c in range(C):
                out[n, c] += w[c] * (vals[j, c] + pos[e, c])
        e0 = e1


if HAVE_NUMBA:
    _attend = numba.njit(cache=True, boundscheck=False, nogil=True)(_attend)


def applies(*tensors: torch.Tensor) -> bool:
    """Whether :func:`attend_packed` serves these tensors (numba, CPU, float32)."""
    return (
        HAVE_NUMBA
        and all(t.device.type == 'cpu' for t in tensors)
        and all(t.dtype == torch.float32 for t in tensors)
    )


def attend_packed(
    score: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    vals: torch.Tensor,
    pos: torch.Tensor,
    centres: int,
) -> torch.Tensor:
    """``out (centres, C)``: for each centre ``n`` and group ``g``, the softmax of
    ``score[g, e]`` over its slots ``e`` (``rows[e] == n``; ``rows`` non-decreasing) weighting
    ``vals[cols[e]] + pos[e]`` on the group's channels.

    Args:
        score: ``(G, E)`` float32.
        rows: ``(E,)`` int64, sorted.
        cols: ``(E,)`` int64 into ``vals``.
        vals: ``(M, C)`` float32, ``C`` a multiple of ``G``.
        pos: ``(E, C)`` float32.
        centres: rows of the output.
    """
    ex = (score - score.amax(dim=1, keepdim=True)).exp_()
    out = torch.zeros(centres, vals.shape[1], dtype=vals.dtype)
    _attend(
        score.contiguous().numpy(),
        ex.numpy(),
        rows.contiguous().numpy(),
        cols.contiguous().numpy(),
        vals.contiguous().numpy(),
        pos.contiguous().numpy(),
        out.numpy(),
    )
    return out


def warm_up() -> None:
    """Loads (or, the first time on a machine, compiles: ~2 s) the kernel now, not at the
    first scan whose neighbourhoods are packed."""
    if HAVE_NUMBA:
        one = torch.zeros(1, 1)
        attend_packed(
            one, torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long), one, one, 1
        )

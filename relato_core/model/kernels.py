"""Compiled inference kernels (numba): the packed Ge-Latto layer after its scores, and the
pairs' spatial compatibility.

:func:`attend_packed` is the softmax of each centre's scores over its slots inside the ball, per
group of channels, and the attention-weighted sum of ``value + pos`` over them, in one pass over
the slots (torch needs a scatter into dense slots, the softmax, a gather back, a broadcast
multiply and an ``index_add_``: ~1.6 ms of a 1,024-point layer of a KITTI scan here, the kernel
~0.5 ms). The same values as the torch path to float rounding (tested).

:func:`compatibility` is :func:`relato_core.model.pooling.consistency_scores`'s matrix
``M_ij = max(0, 1 - (|x_i - x_j| - |y_i - y_j|)^2 / sigma^2)`` from direct differences (the
torch path's ``cdist`` expands ``|a - b|^2`` as ``|a|^2 - 2 a.b + |b|^2``, off by up to ~4e-4 in
``M`` on re-matched KITTI pairs): 1,024 pairs in ~0.6 ms instead of ~4.7 ms here.

Without numba, :data:`HAVE_NUMBA` is False and the callers keep their torch paths.
"""

from __future__ import annotations

import numpy as np
import torch

from relato_core.jit import HAVE_NUMBA, njit

__all__ = ['HAVE_NUMBA', 'applies', 'attend_packed', 'compatibility', 'warm_up']

# A centre whose exp-sum (scores shifted by the group's maximum over all slots) is below this
# is redone with its own maximum: it cannot underflow to a zero sum then.
_TINY = 1e-20


@njit()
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


# fastmath: the square roots and the row vectorise (float32 throughout)
@njit(fastmath=True)
def _compat(sx, sy, sz, tx, ty, tz, inv_sigma2, M):  # pragma: no cover - compiled
    K = sx.shape[0]
    for i in range(K):
        x0, x1, x2 = sx[i], sy[i], sz[i]
        y0, y1, y2 = tx[i], ty[i], tz[i]
        for j in range(K):  # the whole row (not j > i): it vectorises
            a0, a1, a2 = sx[j] - x0, sy[j] - x1, sz[j] - x2
            b0, b1, b2 = tx[j] - y0, ty[j] - y1, tz[j] - y2
            d = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2) - np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
            M[i, j] = max(np.float32(0.0), np.float32(1.0) - d * d * inv_sigma2)


def applies(*tensors: torch.Tensor) -> bool:
    """Whether the kernels serve these tensors (numba, CPU, float32)."""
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


def compatibility(src: torch.Tensor, tgt: torch.Tensor, sigma: float) -> torch.Tensor:
    """``M (B, K, K)`` of pairs ``src, tgt (B, K, 3)`` (float32, CPU; see the module)."""
    B, K, _ = src.shape
    M = torch.empty(B, K, K, dtype=torch.float32)
    inv = np.float32(1.0 / sigma**2)
    for b in range(B):
        cols = [np.ascontiguousarray(c[b].numpy().T) for c in (src, tgt)]
        _compat(*cols[0], *cols[1], inv, M[b].numpy())
    return M


def warm_up() -> None:
    """Loads (or, the first time on a machine, compiles: ~2 s each) the kernels now, not at
    the first scan that needs them."""
    if HAVE_NUMBA:
        one, zero = torch.zeros(1, 1), torch.zeros(1, dtype=torch.long)
        attend_packed(one, zero, zero, one, one, 1)
        compatibility(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), 1.0)

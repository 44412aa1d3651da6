"""Softmax pooling: similarity, bilateral consensus, the top-K pairs and weighted SVD.

``S = F_X F_Y^T`` (dot product, the paper; or cosine), ``C = softmax_rows(S) * softmax_cols(S)``;
each source point's best target is the argmax of its row of ``C``; the ``K`` source points
with the highest consensus value are kept and those values weight the Procrustes solve.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from relato_core.geometry import weighted_procrustes
from relato_core.model import kernels

__all__ = [
    'similarity',
    'bilateral_consensus',
    'top_k_pairs',
    'solve',
    'consistency_scores',
    'robust_solve',
    'next_hypotheses',
]


def similarity(
    feat_x: torch.Tensor, feat_y: torch.Tensor, kind: str, temperature: float
) -> torch.Tensor:
    """Similarity logits ``S / temperature``.

    Args:
        feat_x: ``(B, M, D)`` source features.
        feat_y: ``(B, M, D)`` target features.
        kind: ``'dot'`` or ``'cosine'``.
        temperature: divides the similarities.

    Returns:
        ``(B, M, M)``.
    """
    if kind == 'cosine':
        feat_x = F.normalize(feat_x, dim=-1)
        feat_y = F.normalize(feat_y, dim=-1)
    return feat_x @ feat_y.transpose(1, 2) / temperature


def bilateral_consensus(logits: torch.Tensor) -> torch.Tensor:
    """``softmax_rows(S) * softmax_cols(S)``: ``(B, M, M)`` -> ``(B, M, M)`` in [0, 1]."""
    return torch.softmax(logits, dim=2) * torch.softmax(logits, dim=1)


def top_k_pairs(
    consensus: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``k`` rows whose best consensus value is highest.

    Args:
        consensus: ``(B, M, M)``.
        k: pairs to keep (clipped to ``M``).

    Returns:
        ``src_idx (B, k)``, ``tgt_idx (B, k)`` and their consensus values ``weights (B, k)``
        (differentiable).
    """
    best, col = consensus.max(dim=2)  # (B, M)
    k = min(k, consensus.shape[1])
    weights, src_idx = best.topk(k, dim=1)
    tgt_idx = torch.gather(col, 1, src_idx)
    return src_idx, tgt_idx, weights


def solve(src: torch.Tensor, tgt: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted Procrustes (float64 inside): ``(B, K, 3)`` x2, ``(B, K)`` -> ``(B, 4, 4)``."""
    T, _valid = weighted_procrustes(src, tgt, weights)
    return T.to(src.dtype)


def consistency_scores(src: torch.Tensor, tgt: torch.Tensor, sigma: float) -> torch.Tensor:
    """Spatial consistency of the pairs: the leading eigenvector of their compatibility.

    Two correct pairs preserve their distance (``|x_i - x_j| = |y_i - y_j|`` under any rigid
    motion); ``M_ij = max(0, 1 - d_ij^2 / sigma^2)`` with ``d_ij`` the distance change, and the
    pairs' scores are the leading eigenvector of ``M`` (power iteration).

    Args:
        src: ``(B, K, 3)``.
        tgt: ``(B, K, 3)``.
        sigma: tolerance (same units as the points).

    Returns:
        ``(B, K)`` scores in ``[0, 1]`` (1: the most consistent pair).
    """
    if torch.is_grad_enabled():
        d = torch.cdist(src, src) - torch.cdist(tgt, tgt)
        M = (1.0 - (d / sigma) ** 2).clamp_min(0.0)
    else:
        M = _compatibility(src, tgt, sigma)
    v = torch.ones_like(src[..., 0])
    for _ in range(_POWER_ITERATIONS):
        prev = v
        v = (M @ v.unsqueeze(-1)).squeeze(-1)
        v = v / v.amax(dim=1, keepdim=True).clamp_min(1e-12)
        if float((v - prev).detach().abs().max()) < _POWER_TOL:
            break
    return v


# Power iteration of consistency_scores: at most this many passes over M, fewer once no score
# moves by _POWER_TOL (scores are in [0, 1]). On KITTI pairs the dense re-matching's 1,024 pairs
# get there in 4-8 passes (a pass reads the 4 MB matrix: ~0.2 ms), the 128 pooled pairs mostly
# not within 10 (they are cheap); the scores then differ from 10 passes' by < 1e-5.
_POWER_ITERATIONS = 10
_POWER_TOL = 1e-5


_BLOCK_ROWS = 256  # rows of the (K, K) compatibility computed at once: ~1 MB, cache-resident


def _compatibility(src: torch.Tensor, tgt: torch.Tensor, sigma: float) -> torch.Tensor:
    """:func:`consistency_scores`'s ``M`` without autograd, in place and by blocks of rows
    (the same values, to rounding): for the dense re-matching ``K`` is 1,024, and a whole
    ``(K, K)`` float temporary (4 MB) leaves the cache on each of the six passes over it. With
    numba, :func:`relato_core.model.kernels.compatibility` (direct differences, ~8x faster)."""
    if kernels.applies(src, tgt):
        return kernels.compatibility(src, tgt, sigma)
    B, K, _ = src.shape
    M = torch.empty(B, K, K, dtype=src.dtype, device=src.device)
    for start in range(0, K, _BLOCK_ROWS):
        stop = min(K, start + _BLOCK_ROWS)
        d = torch.cdist(src[:, start:stop], src).sub_(torch.cdist(tgt[:, start:stop], tgt))
        M[:, start:stop] = d.mul_(d).mul_(-1.0 / sigma**2).add_(1.0).clamp_min_(0.0)
    return M


def robust_solve(
    src: torch.Tensor,
    tgt: torch.Tensor,
    weights: torch.Tensor,
    sigma: float,
    inlier: float,
    iterations: int,
) -> torch.Tensor:
    """Weighted Procrustes with outlier suppression (ours; the paper solves once).

    The consensus weights are multiplied by the pairs' spatial-consistency scores (when
    ``sigma > 0``), then ``iterations`` times the pairs whose residual exceeds ``inlier`` under
    the current estimate are dropped and the solve repeated.

    Args:
        src: ``(B, K, 3)``.
        tgt: ``(B, K, 3)``.
        weights: ``(B, K)``.
        sigma: consistency tolerance (0 disables that step).
        inlier: residual threshold of the re-solves.
        iterations: re-solves (0: none).

    Returns:
        ``(B, 4, 4)``.
    """
    w = weights
    if sigma > 0.0:
        w = w * consistency_scores(src, tgt, sigma)
    T = solve(src, tgt, w)
    for _ in range(iterations):
        moved = src @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
        keep = (torch.linalg.norm(moved - tgt, dim=-1) < inlier).to(w.dtype)
        enough = keep.sum(dim=1, keepdim=True) >= 8  # else keep the previous weights
        w = torch.where(enough, w * keep, w)
        T = solve(src, tgt, w)
    return T


def next_hypotheses(
    src: torch.Tensor,
    tgt: torch.Tensor,
    weights: torch.Tensor,
    T_best: torch.Tensor,
    inlier: float,
    count: int,
    min_pairs: int = 8,
) -> list[torch.Tensor]:
    """Transforms from the next-best clusters of pairs (those the best one leaves unexplained).

    Args:
        src: ``(B, K, 3)`` matched source points.
        tgt: ``(B, K, 3)`` matched target points.
        weights: ``(B, K)``.
        T_best: ``(B, 4, 4)`` the best transform (same units).
        inlier: residual below which a pair counts as explained.
        count: most extra hypotheses.
        min_pairs: fewer unexplained pairs than this stops the search.

    Returns:
        Up to ``count`` tensors ``(B, 4, 4)`` (a hypothesis is only produced when every batch
        item has enough unexplained pairs).
    """
    out: list[torch.Tensor] = []
    free = torch.ones_like(weights, dtype=torch.bool)
    T = T_best
    for _ in range(count):
        moved = src @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
        free = free & (torch.linalg.norm(moved - tgt, dim=-1) > inlier)
        if int(free.sum(dim=1).min()) < min_pairs:
            break
        T = solve(src, tgt, weights * free)
        out.append(T)
    return out

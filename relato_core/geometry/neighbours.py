"""Neighbour queries (torch, batched) and point filters (numpy; masks for numpy or torch).

``knn`` and ``ball_query`` run on the inputs' device with exact Euclidean distances
(``torch.cdist`` without the matmul shortcut), chunked over the queries to bound memory. On
the CPU, for inputs that need no gradient (inference, the network's parameter-free
structure), a scipy ``cKDTree`` answers instead: the same neighbours (distances in float64,
so only near-ties can order differently), ~10x faster than the dense distance matrix and
``topk`` on 1024 points.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from relato_core.errors import ConfigError, DataError

__all__ = [
    'knn',
    'ball_query',
    'ball_from_tree',
    'tree_query',
    'gather',
    'voxel_downsample',
    'range_mask',
    'finite_mask',
]

# Distance-matrix entries computed at once per chunk of queries (float32: 4 bytes each).
_CHUNK_ELEMENTS = 1 << 24


def _batched_pair(query: Any, ref: Any) -> tuple[torch.Tensor, torch.Tensor, bool, bool]:
    was_numpy = not isinstance(query, torch.Tensor)
    q = torch.as_tensor(query)
    r = torch.as_tensor(ref, device=q.device)
    if not q.is_floating_point():
        q = q.to(torch.float32)
    r = r.to(q.dtype)
    unbatched = q.dim() == 2
    if unbatched:
        q, r = q[None], r[None]
    if q.dim() != 3 or r.dim() != 3 or q.shape[-1] != r.shape[-1] or q.shape[0] != r.shape[0]:
        raise DataError(
            f'expected query (B, M, D) and ref (B, N, D), got {tuple(q.shape)}, {tuple(r.shape)}'
        )
    return q, r, unbatched, was_numpy


def _ret(x: torch.Tensor, unbatched: bool, was_numpy: bool) -> Any:
    x = x[0] if unbatched else x
    return x.cpu().numpy() if was_numpy else x


def tree_query(tree: Any, query: np.ndarray, k: int, bound: float = np.inf) -> tuple[Any, Any]:
    """The ``k`` nearest points of a scipy ``cKDTree`` for each row of ``query (M, D)``.

    ``bound``: neighbours beyond it are not searched for (a ball query masks them anyway; ~2x
    faster where most of the k lie outside); their slots repeat the nearest neighbour, at
    distance ``inf``. The nearest neighbour is always found, whatever its distance.

    Returns:
        ``(dist (M, k) float64, idx (M, k))`` numpy, sorted by distance.
    """
    d, i = tree.query(query, k=k, distance_upper_bound=bound)
    d, i = np.asarray(d).reshape(len(query), k), np.asarray(i).reshape(len(query), k)
    if np.isfinite(bound):
        lone = ~np.isfinite(d[:, 0])  # not even the nearest within the bound
        if lone.any():
            d0, i0 = tree.query(query[lone], k=1)
            d[lone, 0], i[lone, 0] = d0, i0
        i = np.where(~np.isfinite(d), i[:, :1], i)
    return d, i


def ball_from_tree(tree: Any, query: np.ndarray, radius: float, k: int) -> tuple[Any, Any]:
    """:func:`ball_query` of one cloud against a scipy ``cKDTree``, in numpy: the same
    ``(idx (M, k) int64, mask (M, k) bool)`` as ``ball_query`` gives on the CPU (tested), for
    callers that already hold the tree and numpy points (the network's structure of one cloud).
    ``k`` must not exceed the tree's points."""
    d, idx = tree_query(tree, query, k, float(radius) * (1.0 + 1e-6))
    mask = d.astype(np.float32) <= np.float32(radius)  # ball_query compares in float32
    mask[:, 0] = True
    return np.where(mask, idx, idx[:, :1]).astype(np.int64), mask


def _knn_tree(
    q: torch.Tensor, r: torch.Tensor, k: int, bound: float = np.inf
) -> tuple[torch.Tensor, torch.Tensor]:
    """``_knn`` by a KD-tree per batch element (CPU tensors without gradients): see
    :func:`tree_query`."""
    from scipy.spatial import cKDTree

    qn, rn = q.detach().numpy(), r.detach().numpy()
    pairs = [tree_query(cKDTree(rn[b]), qn[b], k, bound) for b in range(q.shape[0])]
    dist = torch.from_numpy(np.stack([d for d, _ in pairs])).to(q.dtype)
    return dist, torch.from_numpy(np.stack([i for _, i in pairs]).astype(np.int64))


def _knn(
    q: torch.Tensor,
    r: torch.Tensor,
    k: int,
    chunk: int | None,
    exact: bool = True,
    bound: float = np.inf,
) -> tuple[Any, Any]:
    B, M, _ = q.shape
    if (
        q.device.type == 'cpu'
        and M > 0
        and not (torch.is_grad_enabled() and (q.requires_grad or r.requires_grad))
    ):
        return _knn_tree(q, r, k, bound)
    N = r.shape[1]
    step = chunk or max(1, _CHUNK_ELEMENTS // max(1, B * N))
    mode = 'donot_use_mm_for_euclid_dist' if exact else 'use_mm_for_euclid_dist'
    dists, idxs = [], []
    for s in range(0, M, step):
        d = torch.cdist(q[:, s : s + step], r, compute_mode=mode)
        dd, ii = torch.topk(d, k, dim=-1, largest=False, sorted=True)
        dists.append(dd)
        idxs.append(ii)
    if not dists:
        empty = q.new_zeros(B, 0, k)
        return empty, empty.long()
    return torch.cat(dists, 1), torch.cat(idxs, 1)


def knn(
    query: Any, ref: Any, k: int, *, chunk: int | None = None, exact: bool = True
) -> tuple[Any, Any]:
    """The ``k`` nearest reference points of every query point.

    Args:
        query: ``(B, M, D)`` (or ``(M, D)``) query points, usually ``D = 3``.
        ref: ``(B, N, D)`` (or ``(N, D)``) reference points, ``N >= k``.
        k: number of neighbours.
        chunk: queries per distance block (default: bounded to ~16M entries).
        exact: direct differences (default; the KD-tree path is always exact). False uses the
            matrix-product expansion ``|q|^2 - 2 q.r + |r|^2``: about 2x faster than the
            direct dense path but with absolute errors of order ``1e-7 * |x|^2`` (float32),
            which can swap close neighbours far from the origin.

    Returns:
        ``(dist, idx)``, both ``(B, M, k)``, sorted by increasing Euclidean (not squared)
        distance; ``idx`` indexes ``ref`` along ``N``. numpy in -> numpy out.

    Raises:
        ConfigError: ``k < 1``.
        DataError: bad shapes or ``k > N``.
    """
    q, r, unbatched, was_numpy = _batched_pair(query, ref)
    if int(k) < 1:
        raise ConfigError(f'knn: k must be >= 1, got {k}')
    if int(k) > r.shape[1]:
        raise DataError(f'knn: k={k} exceeds the {r.shape[1]} reference points')
    d, i = _knn(q, r, int(k), chunk, exact)
    return _ret(d, unbatched, was_numpy), _ret(i, unbatched, was_numpy)


def ball_query(
    query: Any, ref: Any, radius: float, k: int, *, chunk: int | None = None
) -> tuple[Any, Any]:
    """Up to ``k`` nearest reference points within ``radius`` of every query point.

    Rows are padded with the nearest neighbour. The nearest neighbour is always returned as
    entry 0 and marked valid even when it lies beyond ``radius``, so every row has at least one
    valid entry. When ``N < k`` the missing slots are padded too (and masked out).

    Args:
        query: ``(B, M, D)`` (or ``(M, D)``).
        ref: ``(B, N, D)`` (or ``(N, D)``), ``N >= 1``.
        radius: search radius (``> 0``).
        k: maximum number of neighbours.
        chunk: see :func:`knn`.

    Returns:
        ``(idx (B, M, k) long, mask (B, M, k) bool)``; ``mask`` marks real neighbours (within
        ``radius``, plus entry 0), sorted by distance.

    Raises:
        ConfigError: ``k < 1`` or ``radius <= 0``.
        DataError: bad shapes or an empty ``ref``.
    """
    q, r, unbatched, was_numpy = _batched_pair(query, ref)
    if int(k) < 1:
        raise ConfigError(f'ball_query: k must be >= 1, got {k}')
    if not radius > 0:
        raise ConfigError(f'ball_query: radius must be > 0, got {radius}')
    if r.shape[1] < 1:
        raise DataError('ball_query: empty reference cloud')
    kk = min(int(k), r.shape[1])
    d, idx = _knn(q, r, kk, chunk, bound=float(radius) * (1.0 + 1e-6))
    mask = d <= radius
    mask[..., 0] = True
    idx = torch.where(mask, idx, idx[..., :1])
    if kk < int(k):
        pad = int(k) - kk
        idx = torch.cat([idx, idx[..., :1].expand(*idx.shape[:-1], pad)], dim=-1)
        mask = torch.cat([mask, mask.new_zeros(*mask.shape[:-1], pad)], dim=-1)
    return _ret(idx, unbatched, was_numpy), _ret(mask, unbatched, was_numpy)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather per-batch rows: ``out[b, m, j] = x[b, idx[b, m, j]]``.

    Args:
        x: ``(B, N, C)``.
        idx: ``(B, M, k)`` (or ``(B, M)``) long indices into ``N``.

    Returns:
        ``(B, M, k, C)`` (or ``(B, M, C)``); differentiable with respect to ``x``.

    Raises:
        DataError: bad shapes.
    """
    if x.dim() != 3 or idx.dim() not in (2, 3) or idx.shape[0] != x.shape[0]:
        raise DataError(
            f'gather: expected x (B, N, C), idx (B, M[, k]), got {tuple(x.shape)}, '
            f'{tuple(idx.shape)}'
        )
    B, N, C = x.shape
    # one index_select over the flattened batch: 1.5-3x faster than torch.gather on the CPU
    flat = idx.reshape(B, -1).to(device=x.device, dtype=torch.long)
    if B > 1:
        flat = flat + torch.arange(B, device=x.device).mul_(N)[:, None]
    return x.reshape(B * N, C).index_select(0, flat.reshape(-1)).reshape(*idx.shape, C)


def voxel_downsample(
    points: np.ndarray, voxel: float, *, return_inverse: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Replace the points of each occupied voxel by their centroid (over all columns).

    Voxels are the cells ``floor(xyz / voxel)``. Rows with a non-finite xyz are dropped first.
    ``voxel == 0`` disables downsampling (finite rows are returned as they are).

    Args:
        points: ``(N, C>=3)``, xyz in the first three columns.
        voxel: cell edge length (``>= 0``).
        return_inverse: also return, for every finite input row, the output row it went into.

    Returns:
        ``(M, C)`` centroids in the input's float dtype (computed in float64), ordered by voxel
        key; with ``return_inverse``, also ``(N_finite,)`` int64.

    Raises:
        ConfigError: ``voxel < 0``.
        DataError: bad shape.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f'voxel_downsample: expected (N, C>=3), got {pts.shape}')
    if not voxel >= 0:
        raise ConfigError(f'voxel_downsample: voxel must be >= 0, got {voxel}')
    out_dtype = pts.dtype if np.issubdtype(pts.dtype, np.floating) else np.float64
    pts = pts[finite_mask(pts, xyz_only=True)]
    if voxel == 0 or len(pts) == 0:
        out = pts.astype(out_dtype, copy=True)
        inv = np.arange(len(pts), dtype=np.int64)
        return (out, inv) if return_inverse else out
    keys = np.floor(pts[:, :3].astype(np.float64) / voxel).astype(np.int64)  # (N, 3)
    keys -= keys.min(0)
    span = keys.max(0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:  # astronomically sparse extent: unique over rows (slower, still exact)
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1).astype(np.int64)
    m = len(counts)
    out = np.empty((m, pts.shape[1]), dtype=np.float64)
    for c in range(pts.shape[1]):
        out[:, c] = np.bincount(inv, weights=pts[:, c].astype(np.float64), minlength=m)
    out /= counts[:, None]
    out = out.astype(out_dtype, copy=False)
    return (out, inv) if return_inverse else out


def range_mask(points: Any, min_r: float, max_r: float) -> Any:
    """Points whose Euclidean range from the origin lies in ``[min_r, max_r]``.

    Args:
        points: numpy or torch ``(..., N, C>=3)``; the range is ``||xyz||`` (horizontal and
            vertical together).
        min_r: minimum range (inclusive).
        max_r: maximum range (inclusive).

    Returns:
        ``(..., N)`` bool mask of the same library (non-finite points are False).
    """
    if isinstance(points, torch.Tensor):
        r = torch.linalg.vector_norm(points[..., :3], dim=-1)
    else:
        r = np.linalg.norm(np.asarray(points)[..., :3], axis=-1)
    return (r >= min_r) & (r <= max_r)


def finite_mask(points: Any, *, xyz_only: bool = False) -> Any:
    """Rows whose values are all finite (no NaN/inf).

    Args:
        points: numpy or torch ``(..., N, C)``.
        xyz_only: check the first three columns only.

    Returns:
        ``(..., N)`` bool mask of the same library.
    """
    cols = points[..., :3] if xyz_only else points
    if isinstance(points, torch.Tensor):
        return torch.isfinite(cols).all(-1)
    cols = np.asarray(cols)
    if cols.ndim == 2 and 0 < cols.shape[1] <= 4:  # column by column: ~10x faster than all(-1)
        mask = np.isfinite(cols[:, 0])
        for k in range(1, cols.shape[1]):
            mask &= np.isfinite(cols[:, k])
        return mask
    return np.isfinite(cols).all(-1)

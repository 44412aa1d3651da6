"""Point subsampling: farthest point sampling (FPS) and random subsets, returning indices.

FPS backends, measured with ``tools/bench_geometry.py`` (1024 samples, ``OMP_NUM_THREADS=1``,
shared 2-core machine; see docs/notes/2026-12-16-green-on-every-clone.md for the figures).
The default on CPU is the
reference loop compiled with numba (:func:`_fps_loop`: the same indices, ~2.4x faster than fpsample
on a 1,024-point level), else ``fpsample.fps_sampling``: exact FPS (the same indices as the
reference loop); either is one native call that releases the GIL once, so a node's worker no longer
hands the GIL back ~4,000 times per scan (the convoy of docs/reliability.md). ``fpsample``'s faster
bucket variants (``bucket_fps_kdline_sampling``, ~5x faster) are not used: in fpsample 1.0.2 they
take the start point from the kd-tree-reordered array, so the first index is not ``start`` (the
encoder needs every level to start at the canonical first point). fpsample repeats an index once
every distinct location is taken (its issue #2); the result is made unique here, deterministically,
the way the reference loop does it. The numpy loop stays as ``backend='numpy'`` (the definition,
and the benchmark's peer); the batched torch loop runs on accelerators.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from relato_core.errors import ConfigError, DataError
from relato_core.jit import HAVE_NUMBA, njit

__all__ = ['farthest_point_sampling', 'random_subsample']


def _check_n(n: int, num: int) -> None:
    if int(n) < 1:
        raise ConfigError(f'farthest_point_sampling: n must be >= 1, got {n}')
    if int(n) > num:
        raise DataError(f'farthest_point_sampling: cannot draw {n} distinct points from {num}')


def _fps_numpy(points: np.ndarray, n: int, start: int, dtype: Any) -> np.ndarray:
    xyz = np.ascontiguousarray(points[:, :3].T, dtype=dtype)  # (3, N)
    x, y, z = xyz
    num = xyz.shape[1]
    dist = np.full(num, np.inf, dtype=dtype)  # squared distance to the selected set
    d = np.empty(num, dtype=dtype)
    tmp = np.empty(num, dtype=dtype)
    idx = np.empty(n, dtype=np.int64)
    last = int(start)
    for i in range(n):
        idx[i] = last
        np.subtract(x, x[last], out=d)
        np.multiply(d, d, out=d)
        np.subtract(y, y[last], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        d += tmp
        np.subtract(z, z[last], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        d += tmp
        np.minimum(dist, d, out=dist)
        dist[last] = -1.0  # never pick a selected point again (duplicates stay selectable)
        last = int(dist.argmax())
    return idx


def _unique_like_reference(idx: np.ndarray, xyz: np.ndarray, n: int, start: int) -> np.ndarray:
    """``idx`` made unique the way the reference loop would have continued (fpsample issue #2).

    fpsample repeats an index once the farthest remaining distance is zero, i.e. every distinct
    location is taken; the reference then takes the unselected points in ascending order. When
    a repeat comes earlier than that (a library fault), the exact numpy loop answers instead.
    """
    _, first = np.unique(idx, return_index=True)
    if len(first) == n:
        return idx
    repeats = np.setdiff1d(np.arange(n), first)
    keep = idx[: int(repeats[0])]  # distinct: everything before the first repeat
    from scipy.spatial import cKDTree

    free = np.setdiff1d(np.arange(len(xyz)), keep)  # ascending
    gap, _ = cKDTree(xyz[keep]).query(xyz[free], k=1)
    if np.any(gap > 0.0):
        return _fps_numpy(xyz, n, start, np.float32)
    return np.concatenate([keep, free[: n - len(keep)]])


@njit()
def _fps_loop(x, y, z, n, start):  # pragma: no cover - compiled
    """:func:`_fps_numpy` in float32, the same operations in the same order (hence the same
    indices, duplicates included), compiled."""
    num = x.shape[0]
    dist = np.full(num, np.inf, np.float32)
    idx = np.empty(n, np.int64)
    last = start
    for i in range(n):
        idx[i] = last
        xl, yl, zl = x[last], y[last], z[last]
        for j in range(num):
            dx, dy, dz = x[j] - xl, y[j] - yl, z[j] - zl
            d = dx * dx + dy * dy
            dist[j] = min(dist[j], d + dz * dz)
        dist[last] = -1.0
        best, top = 0, dist[0]
        for j in range(1, num):
            if dist[j] > top:
                best, top = j, dist[j]
        last = best
    return idx


def _fps_native(points: np.ndarray, n: int, start: int) -> np.ndarray:
    if HAVE_NUMBA:  # the reference loop compiled: ~2.4x faster than fpsample on 1,024 points
        xyz = np.ascontiguousarray(points[:, :3].T, dtype=np.float32)  # (3, N)
        return _fps_loop(xyz[0], xyz[1], xyz[2], int(n), int(start))
    import fpsample

    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    idx = fpsample.fps_sampling(xyz, int(n), start_idx=int(start)).astype(np.int64)
    return _unique_like_reference(idx, xyz, int(n), int(start))


def _fps_quick(points: np.ndarray, n: int) -> np.ndarray:
    import fpsample

    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    if len(xyz) < 64:  # the kd-tree needs 2**h <= N points: tiny clouds take the exact call
        return _fps_native(xyz, n, 0)
    # start_idx is not honoured in fpsample 1.0.2: it starts at the first point of its kd-tree
    # order (deterministic), and from there the samples are exact FPS (checked in the tests)
    idx = fpsample.bucket_fps_kdline_sampling(xyz, int(n), h=5, start_idx=0).astype(np.int64)
    return _unique_like_reference(idx, xyz, int(n), int(idx[0]))


def _fps_open3d(points: np.ndarray, n: int, start: int) -> np.ndarray:
    import open3d as o3d
    from scipy.spatial import cKDTree

    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    picked = np.asarray(cloud.farthest_point_down_sample(int(n), int(start)).points)
    # open3d returns the selected points in input order; map them back by exact coordinates.
    k = min(len(xyz), 8)
    dist, cand = cKDTree(xyz).query(picked, k=k)
    dist = dist.reshape(len(picked), k)
    cand = cand.reshape(len(picked), k)
    out = np.empty(len(picked), dtype=np.int64)
    used: set[int] = set()
    for i in range(len(picked)):
        for j in range(k):
            c = int(cand[i, j])
            if dist[i, j] == 0.0 and c not in used:
                out[i] = c
                used.add(c)
                break
        else:
            # more than k exact duplicates: fall back to an exhaustive search for this point
            same = np.flatnonzero((xyz == picked[i]).all(1))
            free = [int(c) for c in same if int(c) not in used]
            if not free:
                raise DataError('farthest_point_sampling: could not map open3d output back')
            out[i] = free[0]
            used.add(free[0])
    return out


def _fps_torch(points: torch.Tensor, n: int, start: torch.Tensor) -> torch.Tensor:
    B, num, _ = points.shape
    xyz = points[..., :3].detach().transpose(1, 2).contiguous()  # (B, 3, N)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]  # (B, N) each
    dist = torch.full((B, num), float('inf'), dtype=xyz.dtype, device=xyz.device)
    d = torch.empty_like(dist)
    tmp = torch.empty_like(dist)
    neg = torch.full((B, 1), -1.0, dtype=xyz.dtype, device=xyz.device)
    idx = torch.empty(B, n, dtype=torch.long, device=xyz.device)
    last = start.to(device=xyz.device, dtype=torch.long).expand(B).reshape(B, 1).clone()
    for i in range(n):
        idx[:, i : i + 1] = last
        c = torch.gather(xyz, 2, last[:, None, :].expand(B, 3, 1))[..., 0]  # (B, 3)
        torch.sub(x, c[:, 0:1], out=d)
        d.mul_(d)
        torch.sub(y, c[:, 1:2], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.sub(z, c[:, 2:3], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.minimum(dist, d, out=dist)
        dist.scatter_(1, last, neg)  # never pick a selected point again
        last = dist.argmax(1, keepdim=True)
    return idx


def _fps_tensor(points: torch.Tensor, n: int, start: int | torch.Tensor, backend: str) -> Any:
    """:func:`farthest_point_sampling` of torch input."""
    unbatched = points.dim() == 2
    p = points[None] if unbatched else points
    if p.dim() != 3 or p.shape[-1] < 3:
        raise DataError(f'farthest_point_sampling: expected (B, N, 3), got {tuple(p.shape)}')
    _check_n(n, p.shape[1])
    start_t = torch.as_tensor(start, dtype=torch.long)
    if bool(((start_t < 0) | (start_t >= p.shape[1])).any()):
        raise DataError(f'farthest_point_sampling: start {start} out of range')
    if backend == 'auto':
        backend = 'native' if p.device.type == 'cpu' else 'torch'
    if backend == 'native':
        starts = start_t.expand(p.shape[0]).tolist()
        xyz = p[..., :3].detach().cpu().numpy()
        rows = [_fps_native(xyz[b], int(n), starts[b]) for b in range(p.shape[0])]
        idx = torch.from_numpy(np.stack(rows)).to(p.device)
    elif backend == 'numpy':
        work = np.float64 if p.dtype == torch.float64 else np.float32
        starts = start_t.expand(p.shape[0]).tolist()
        xyz = p[..., :3].detach().cpu().numpy()
        rows = [_fps_numpy(xyz[b], int(n), starts[b], work) for b in range(p.shape[0])]
        idx = torch.from_numpy(np.stack(rows)).to(p.device)
    elif backend == 'torch':
        idx = _fps_torch(p, int(n), start_t)
    else:
        raise ConfigError(
            f'farthest_point_sampling: unknown backend {backend!r}'
            " ('auto', 'native', 'torch', 'numpy')"
        )
    return idx[0] if unbatched else idx


def farthest_point_sampling(
    points: Any,
    n: int,
    *,
    start: int | torch.Tensor = 0,
    backend: str = 'auto',
    dtype: Any = np.float32,
) -> Any:
    """Indices of ``n`` points chosen by farthest point sampling, in sampling order.

    The first index is ``start``; each next one is the point farthest (Euclidean, xyz) from those
    already chosen. Indices are unique; exact duplicate points may both be chosen only once every
    distinct location is taken. Any prefix of the result is itself an FPS of that size.

    Args:
        points: numpy ``(N, C>=3)`` or torch ``(B, N, C>=3)`` / ``(N, C>=3)``; only xyz is used.
            Points must be finite (filter with ``finite_mask`` first).
        n: number of samples, ``1 <= n <= N``.
        start: first index (a tensor ``(B,)`` gives one per batch element for torch input).
        backend: ``'auto'`` (default): ``'native'`` for numpy input and for CPU tensors (one
            item at a time), the batched torch loop for tensors on an accelerator.
            ``'native'``: exact FPS in float32 (numba's or fpsample's), one native call that
            releases the GIL. ``'torch'`` forces the batched torch loop, ``'numpy'`` the
            vectorised numpy loop (one Python iteration per sample); ``'open3d'`` (numpy input
            only) runs open3d's C++ FPS and maps its cloud back to indices, which then come
            sorted by position in the input, not in sampling order. ``'quick'`` (numpy input only):
            fpsample's bucket / kd-tree FPS ("QuickFPS", ~10x faster than ``'native'`` on a
            7,168-point scan): exact FPS, but from a start point the library picks
            (deterministic; ``start`` is ignored), for callers that need any FPS, not a given
            start (the network's input: its points come in random order anyway).
        dtype: working precision of the numpy loop (float32 default; CPU tensors use float64
            only when they are float64); the native backend works in float32.

    Returns:
        numpy ``(n,)`` int64, or torch ``(B, n)`` / ``(n,)`` long on the points' device.

    Raises:
        ConfigError: ``n < 1`` or an unknown backend.
        DataError: bad shapes, ``n > N`` or ``start`` out of range.
    """
    if isinstance(points, torch.Tensor):
        return _fps_tensor(points, n, start, backend)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f'farthest_point_sampling: expected (N, 3), got {pts.shape}')
    _check_n(n, pts.shape[0])
    if not 0 <= int(start) < pts.shape[0]:
        raise DataError(f'farthest_point_sampling: start {start} out of range')
    if backend in ('native', 'auto'):
        return _fps_native(pts, int(n), int(start))
    if backend == 'numpy':
        return _fps_numpy(pts, int(n), int(start), dtype)
    if backend == 'open3d':
        return _fps_open3d(pts, int(n), int(start))
    if backend == 'quick':
        return _fps_quick(pts, int(n))
    raise ConfigError(
        f'farthest_point_sampling: unknown backend {backend!r}'
        " ('auto', 'native', 'numpy', 'open3d', 'quick')"
    )


def random_subsample(num: int, n: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
    """Indices of ``n`` random points out of ``num``.

    Without replacement when ``num >= n``; otherwise every point once (shuffled) followed by
    ``n - num`` indices drawn with replacement, so all points are used.

    Args:
        num: number of points available (``>= 1``).
        n: number of indices wanted (``>= 0``).
        rng: a numpy Generator, a seed, or None (fresh entropy).

    Returns:
        ``(n,)`` int64 indices in ``[0, num)``.

    Raises:
        DataError: ``num < 1`` (with ``n > 0``).
        ConfigError: ``n < 0``.
    """
    if n < 0:
        raise ConfigError(f'random_subsample: n must be >= 0, got {n}')
    if n == 0:
        return np.empty(0, dtype=np.int64)
    if num < 1:
        raise DataError('random_subsample: no points to sample from')
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if num >= n:
        return gen.choice(num, size=n, replace=False).astype(np.int64)
    fill = gen.integers(0, num, size=n - num)
    return np.concatenate([gen.permutation(num), fill]).astype(np.int64)

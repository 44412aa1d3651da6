"""A raw LiDAR scan -> the network's input cloud and the classical refiner's cloud.

Drop non-finite and all-zero points, crop to ``[min_range, max_range]`` (3D distance from the
sensor), voxel-grid the rest, sample ``num_random`` points at random, then FPS to
``num_points`` (``preprocess.fps``: ``exact`` starts at the first of the random points,
``quick`` at a point fpsample's kd-tree picks: the same kind of sample, ~10x faster). A denser
cloud on a ``refine_voxel_size`` grid is kept for the refiner. Deterministic for a given
``rng``.

``preprocess.adaptive`` (default) derives three of these from the cloud itself rather than from
a car-mounted HDL-64E (:func:`derived_min_range`, :func:`_adaptive_voxel`): the minimum range
is the ``near_fraction`` quantile of the ranges clipped to ``[min_range_floor, min_range]`` (a
car's own returns are a tiny share of its scan, so KITTI keeps ``min_range``; indoors, where a
third of the scan is nearer than 2 m, the near points stay), and a grid that leaves fewer than
``min_refine_points`` (refiner) or ``2 * num_points`` (network) points is made finer, in
proportion to the square root of the shortfall (points on surfaces), down to a quarter, and no
finer than the cloud's extent asks for (median range / 10 m: a street scan of few rings keeps
its grid, an indoor one gets a fine one).

Each prepared cloud also carries its **ring spacing** (:func:`ring_spacing`): the elevation
between a spinning sensor's neighbouring beams, read from the points, which the verification
uses to tell a sparse sensor (VLP-16, OS0-32, 8 beams) from a dense one whatever its point count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relato_core.config import PreprocessConfig
from relato_core.errors import DataError
from relato_core.geometry import farthest_point_sampling
from relato_core.geometry.ground import ground_mask, ground_plane
from relato_core.geometry.voxel import voxel_means

__all__ = ['PreparedCloud', 'derived_min_range', 'preprocess', 'ring_spacing', 'valid_points']


@dataclass
class PreparedCloud:
    """A pre-processed scan.

    Attributes:
        net_points: ``(num_points, 3)`` float32, metres, FPS order (padded by repetition
            when fewer valid points exist).
        refine_points: ``(M, 3)`` float64 on the refiner's voxel grid.
        num_valid: points left after the finite/zero/range filters.
        min_range: m; the minimum range used (derived when ``adaptive``).
        voxel_size: m; the network grid used.
        refine_voxel_size: m; the refiner's grid used.
        ring_spacing: degrees between neighbouring beams (:func:`ring_spacing`; 0: unknown).
        ground_share: the share of the network's grid left out as ground
            (``preprocess.ground: remove``; 0 when kept or none was found).
    """

    net_points: np.ndarray
    refine_points: np.ndarray
    num_valid: int
    min_range: float = 0.0
    voxel_size: float = 0.0
    refine_voxel_size: float = 0.0
    ring_spacing: float = 0.0
    ground_share: float = 0.0


def valid_points(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """The finite, non-zero xyz of ``points (N, 3+)`` within the range band -> ``(M, 3)``."""
    cols, r2 = _ranges(points)
    keep = np.isfinite(r2) & (r2 > 0.0) & (r2 >= min_range**2) & (r2 <= max_range**2)
    return _rows(cols, keep)


_RING_BIN_DEG = 0.05  # elevation histogram: finer than the densest sensor's beams (0.18 deg)
_RING_SAMPLE = 12000  # points the estimate reads (every k-th): ~0.5 ms


def ring_spacing(xyz: np.ndarray) -> float:
    """The elevation (degrees) between neighbouring rings of a spinning LiDAR's scan.

    Every beam of such a sensor keeps its elevation through the spin, so in the sensor frame
    the points' elevations ``atan2(z, hypot(x, y))`` pile up in one narrow peak per beam: the
    median gap between neighbouring peaks of their histogram (0.05 deg bins, lightly smoothed,
    peaks above a fifth of the median occupied bin; every k-th point, at most 12,000) is the
    ring spacing. Measured on the simulated models (HDL-64E 0.50, HDL-32E 1.35, VLP-16 2.00,
    OS0-32 2.90, OS1-64 0.70, OS1-128 0.35, OS2-128 0.20) and on real scans (KITTI's HDL-64E
    0.20-0.30, the shared OS1-64 0.25 and OS0-32 2.55). Points within 1 m horizontally (the
    elevation is ill-defined there) are left out. A cloud without rings (a solid-state or a
    merged cloud) has no clear peaks and comes out dense (small gaps between noise peaks),
    which is the safe side: its gates stay the dense ones.

    Args:
        xyz: ``(N, 3)`` sensor frame, metres.

    Returns:
        Degrees, or 0.0 when there are too few points to tell.
    """
    pts = np.asarray(xyz)[:, :3]
    step = -(-len(pts) // _RING_SAMPLE) if len(pts) else 1
    pts = pts[::step]
    x, y, z = (pts[:, k].astype(np.float64) for k in range(3))
    rxy = np.hypot(x, y)
    far = rxy > 1.0
    if np.count_nonzero(far) < 100:
        return 0.0
    elev = np.degrees(np.arctan2(z[far], rxy[far]))
    lo = float(elev.min())
    bins = np.floor((elev - lo) * (1.0 / _RING_BIN_DEG)).astype(np.intp)
    hist = np.bincount(bins)
    if len(hist) < 3:
        return 0.0
    edges = lo + _RING_BIN_DEG * np.arange(len(hist) + 1)
    smooth = np.convolve(hist, [0.25, 0.5, 0.25], mode='same')
    mid = smooth[1:-1]
    occupied = mid[mid > 0]
    if len(occupied) == 0:
        return 0.0
    peak = (mid > smooth[:-2]) & (mid >= smooth[2:]) & (mid > 0.2 * np.median(occupied))
    where = edges[1:-2][peak]
    if len(where) < 2:  # one ring (or none): as sparse as the band it spans
        return float(edges[-1] - lo)
    return float(np.median(np.diff(where)))


def _ranges(points: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """``(columns, r2)``: the float32 x, y, z of ``points (N, 3+)`` as three columns (views
    where they can be) and the squared ranges, summed column by column: ``(x*x + y*y) + z*z``,
    the order ``einsum('ij,ij->i')`` sums a row in (the same floats), ~2.5x faster than it on a
    KITTI scan's strided ``(N, 4)`` rows."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f'a cloud must be (N, 3+), got {pts.shape}')
    with np.errstate(over='ignore'):  # float64 beyond float32's range: inf, cropped as such
        cols = tuple(pts[:, k].astype(np.float32, copy=False) for k in range(3))
        r2 = cols[0] * cols[0]
        r2 += cols[1] * cols[1]
        r2 += cols[2] * cols[2]
    return cols, r2


def _rows(cols: tuple[np.ndarray, ...], keep: np.ndarray) -> np.ndarray:
    """The ``(M, 3)`` float32 rows where ``keep`` of three columns: each column's kept entries,
    then stacked (~2.5x faster than gathering the rows of a strided ``(N, 4)`` scan)."""
    idx = np.flatnonzero(keep)
    return np.stack([c.take(idx) for c in cols], axis=1)


_STREET_RANGE = 10.0  # m; median range from which a cloud's extent is a street's (no finer grid)


def derived_min_range(points: np.ndarray, cfg: PreprocessConfig) -> float:
    """The minimum range (m) of ``points (N, 3+)``: ``cfg.min_range`` unless ``cfg.adaptive``,
    then the ``near_fraction`` quantile of the finite non-zero ranges up to ``max_range``,
    clipped to ``[min_range_floor, min_range]``."""
    return _filtered(points, cfg)[1]


def _filtered(points: np.ndarray, cfg: PreprocessConfig) -> tuple[np.ndarray, float]:
    """``(xyz, min_range)``: the valid xyz of ``points`` within ``[min_range, max_range]``,
    with the minimum range of :func:`derived_min_range`; the ranges are computed once."""
    cols, r2 = _ranges(points)
    ok = np.isfinite(r2) & (r2 > 0.0) & (r2 <= cfg.max_range**2)
    min_range = float(cfg.min_range)
    if cfg.adaptive:
        band = r2[ok]
        if len(band):
            k = int(cfg.near_fraction * len(band))
            q = float(np.sqrt(np.partition(band, k)[k]))
            min_range = float(min(max(q, cfg.min_range_floor), cfg.min_range))
    return _rows(cols, ok & (r2 >= min_range**2)), min_range


def _adaptive_voxel(
    xyz: np.ndarray, grid: np.ndarray, size: float, target: int
) -> tuple[np.ndarray, float]:
    """``(grid, size)``: ``grid`` on ``size`` or, when it has fewer than ``target`` points, on a
    grid finer by ``sqrt(len / target)`` (at least 1/4 of ``size``)."""
    if size <= 0.0 or len(grid) >= target or len(grid) == 0 or len(xyz) <= len(grid):
        return grid, size
    # few points from a small space (indoors) are thinned too much; few from a large one are
    # few rings (an 8-beam street), whose grid stays: a finer one adds only more of the rings
    extent = float(np.median(np.linalg.norm(xyz, axis=1))) / _STREET_RANGE
    finer = size * max(0.25, float(np.sqrt(len(grid) / target)), min(1.0, extent))
    if finer >= size:
        return grid, size
    return voxel_means(xyz, finer), finer


def preprocess(
    points: np.ndarray, cfg: PreprocessConfig, rng: np.random.Generator | int | None = None
) -> PreparedCloud:
    """Prepares one scan.

    Args:
        points: ``(N, 3+)`` metres (extra columns ignored).
        cfg: the preprocess section.
        rng: random generator or seed (default ``cfg.seed``).

    Returns:
        The prepared cloud.

    Raises:
        DataError: malformed input or fewer than 3 valid points.
    """
    rng = np.random.default_rng(cfg.seed if rng is None else rng)
    xyz, min_range = _filtered(points, cfg)
    if len(xyz) < 3:
        raise DataError(f'only {len(xyz)} valid points after the range filter')
    voxel_size = cfg.voxel_size
    fine = voxel_means(xyz, voxel_size)
    if cfg.adaptive:
        fine, voxel_size = _adaptive_voxel(xyz, fine, voxel_size, 2 * cfg.num_points)
    grid = fine.astype(np.float32)
    ground_share = 0.0
    if cfg.ground == 'remove':
        grid, ground_share = _without_ground(grid, cfg, rng)
    if len(grid) > cfg.num_random:
        grid = grid[rng.choice(len(grid), cfg.num_random, replace=False)]
    if len(grid) >= cfg.num_points:
        backend = 'quick' if cfg.fps == 'quick' else 'native'
        net = grid[farthest_point_sampling(grid, cfg.num_points, start=0, backend=backend)]
    else:
        extra = rng.choice(len(grid), cfg.num_points - len(grid), replace=True)
        net = np.concatenate([grid, grid[extra]], axis=0)
    # The refiner's grid is built from the (smaller) network grid when it is the coarser one.
    coarser = 0.0 < voxel_size <= cfg.refine_voxel_size
    refine_size = cfg.refine_voxel_size
    refine = voxel_means(fine if coarser else xyz, refine_size)
    if cfg.adaptive:
        refine, refine_size = _adaptive_voxel(xyz, refine, refine_size, cfg.min_refine_points)
    net = np.ascontiguousarray(net, np.float32)
    return PreparedCloud(
        net,
        refine,
        int(len(xyz)),
        min_range,
        voxel_size,
        refine_size,
        ring_spacing(xyz),
        ground_share,
    )


def _without_ground(
    grid: np.ndarray, cfg: PreprocessConfig, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """``(grid, share)``: the network grid without its ground points (:mod:`ground
    <relato_core.geometry.ground>`) and the share of the grid they were. Where too few points
    are left for the network's input (an open field, a sparse sensor), ground points drawn at
    random make it up."""
    mask = ground_mask(grid, ground_plane(grid, rng), cfg.ground_above)
    share = float(mask.mean()) if len(mask) else 0.0
    if not mask.any():
        return grid, share
    rest = grid[~mask]
    if len(rest) < cfg.num_points:
        ground = grid[mask]
        fill = rng.choice(len(ground), min(len(ground), cfg.num_points - len(rest)), replace=False)
        rest = np.concatenate([rest, ground[np.sort(fill)]], axis=0)
    return rest, share


def warm_up(cfg: PreprocessConfig) -> None:
    """Prepares a synthetic cloud (float32 and float64), so that the compiled kernels of the
    preparation (the voxel grid, the exact FPS of the network's levels) are loaded, or the first
    time on a machine compiled (~2 s each), now and not at a live system's first scan."""
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20.0, 20.0, (2 * cfg.num_points, 3))
    xyz[:, 2] *= 0.1
    for cloud in (xyz.astype(np.float32), xyz):
        try:
            preprocess(cloud, cfg, 0)
        except DataError:  # a preprocessing that keeps too little of it: nothing to warm
            pass
    farthest_point_sampling(xyz[:64].astype(np.float32), 8, backend='native')

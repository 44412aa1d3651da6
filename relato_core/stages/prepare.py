"""Stage 1, prepare: a raw scan -> validated once, filtered, voxelised, with a KD-tree.

The cloud is checked as ``(N, 3+)`` here and nowhere after; non-finite and zero points are
dropped by ``preprocess`` (or :func:`valid_points` when preprocessing is off). The refiner's
voxel cloud gets GICP covariances and plane normals. The last two prepared clouds are kept,
keyed by a fingerprint of the array: in odometry each scan is the source of one call and the
target of the next, so it is prepared once.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import small_gicp

from relato_core.config import PreprocessConfig, RelatoConfig
from relato_core.errors import DataError
from relato_core.preprocess import PreparedCloud, preprocess, valid_points

__all__ = ['Cloud', 'Preparer', 'ensure_points', 'get_preparer']


@dataclass
class Cloud:
    """One prepared scan.

    Attributes:
        points: ``(M, 3)`` float64 on the refiner's voxel grid.
        net_points: ``(num_points, 3)`` float32 network input (``None`` unless needed).
        num_valid: points left after the finite/zero/range filters.
        gicp: small_gicp cloud with covariances (and normals) of ``points``.
        tree: small_gicp KD-tree over ``points``.
        length: RMS range (m) of ``points``: turns radians into metres for degeneracy.
        prepared: the ``preprocess`` result the network consumes (``None`` without one).
        sub: small_gicp cloud of at most ``refine_source_points`` (made by the refiner).
    """

    points: np.ndarray
    net_points: np.ndarray | None
    num_valid: int
    gicp: Any = None
    tree: Any = None
    length: float = 1.0
    prepared: PreparedCloud | None = None
    sub: Any = None


def ensure_points(points: np.ndarray) -> np.ndarray:
    """``points`` as an ``(N, 3+)`` array, or :class:`DataError`."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(f'a cloud must be (N, 3+), got shape {arr.shape}')
    return arr


class Preparer:
    """Prepares scans for one configuration (thread-safe cache of the last two).

    Args:
        pre: the preprocess section.
        filtered: ``False``: only drop non-finite/zero points (no range crop, no grid).
        need_net: whether the network's input is made too.
        neighbours: neighbours for covariances and normals.
        threads: small_gicp threads.
        cache: keep the last two prepared clouds.
    """

    def __init__(
        self,
        pre: PreprocessConfig,
        filtered: bool,
        need_net: bool,
        neighbours: int,
        threads: int,
        cache: bool,
    ) -> None:
        self.filtered = filtered
        self.pre = pre if filtered else replace(pre, min_range=0.0, max_range=1e9, voxel_size=0.0)
        self.need_net = need_net
        self.neighbours = neighbours
        self.threads = threads
        self.cache = cache
        self._lock = threading.Lock()
        self._clouds: dict[tuple, Cloud] = {}  # fingerprint -> prepared cloud (at most 2)

    def __call__(self, points: np.ndarray) -> Cloud:
        """The prepared :class:`Cloud` of ``points (N, 3+)`` (m).

        Raises:
            DataError: not an ``(N, 3+)`` array.
        """
        points = ensure_points(points)
        if not self.cache:
            return self._prepare(points)
        key = _fingerprint(points)
        with self._lock:
            hit = self._clouds.pop(key, None)
            if hit is not None:
                self._clouds[key] = hit  # least recently used first: odometry's next target
                return hit
        cloud = self._prepare(points)
        with self._lock:
            self._clouds[key] = cloud
            while len(self._clouds) > 2:
                self._clouds.pop(next(iter(self._clouds)))
        return cloud

    def cached(self, points: np.ndarray) -> bool:
        """Whether ``points`` is among the cached clouds (nothing to prepare)."""
        if not self.cache:
            return False
        key = _fingerprint(ensure_points(points))
        with self._lock:
            return key in self._clouds

    def clear(self) -> None:
        """Forgets the prepared clouds (cold timings)."""
        with self._lock:
            self._clouds.clear()

    def _prepare(self, points: np.ndarray) -> Cloud:
        prep = None
        if self.filtered or self.need_net:
            try:
                prep = preprocess(points, self.pre)
            except DataError:  # fewer than 3 valid points
                n_valid = len(valid_points(points, self.pre.min_range, self.pre.max_range))
                return Cloud(np.zeros((0, 3)), None, n_valid)
            xyz, net, n_valid = prep.refine_points, prep.net_points, prep.num_valid
        else:
            xyz = valid_points(points, 0.0, np.inf).astype(np.float64)
            net, n_valid = None, len(xyz)
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        cloud = Cloud(xyz, net if self.need_net else None, n_valid, prepared=prep)
        if len(xyz) >= self.neighbours:
            cloud.gicp = small_gicp.PointCloud(xyz)
            cloud.tree = small_gicp.KdTree(cloud.gicp, num_threads=self.threads)
            small_gicp.estimate_normals_covariances(
                cloud.gicp, cloud.tree, self.neighbours, num_threads=self.threads
            )
            cloud.length = float(np.sqrt(np.mean(np.einsum('ij,ij->i', xyz, xyz)))) or 1.0
        return cloud


def get_preparer(config: RelatoConfig) -> Preparer:
    """The prepare stage of ``config`` (``preprocess`` section, ``pipeline.preprocess``)."""
    p = config.pipeline
    return Preparer(
        config.preprocess,
        filtered=p.preprocess,
        need_net=p.coarse == 'network',
        neighbours=p.refine_neighbours,
        threads=p.threads,
        cache=p.cache_clouds,
    )


def _fingerprint(points: np.ndarray) -> tuple:
    """Identity of a cloud's content: buffer address, shape, dtype and 64 sampled rows."""
    arr = np.asarray(points)
    rows = arr[:: max(1, len(arr) // 64)][:64]
    return (
        arr.__array_interface__['data'][0],
        arr.shape,
        arr.dtype.str,
        hash(np.ascontiguousarray(rows).tobytes()),
    )

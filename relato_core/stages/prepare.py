"""Stage 1, prepare: a raw scan -> validated once, filtered, voxelised, with a KD-tree.

The cloud is checked as ``(N, 3+)`` here and nowhere after; non-finite and zero points are
dropped by ``preprocess`` (or :func:`valid_points` when preprocessing is off). The refiner's
voxel cloud gets GICP covariances and plane normals (on first use). The last two prepared
clouds are kept, keyed by a fingerprint of the array: in odometry each scan is the source of
one call and the target of the next, so it is prepared once.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import small_gicp

from relato_core.config import PipelineConfig, PreprocessConfig, RelatoConfig
from relato_core.errors import DataError
from relato_core.preprocess import PreparedCloud, derived_min_range, preprocess, valid_points
from relato_core.stage_registry import coarse_abilities, reads

__all__ = ['Cloud', 'Preparer', 'ensure_points', 'get_preparer']


@dataclass
class Cloud:
    """One prepared scan.

    The small_gicp side (``gicp``, ``tree``) is built on first use: a cold pair's source needs
    only a strided subset of it (the refiner's ``sub``) and never its own covariances, which
    cost ~9 ms a scan; in odometry a scan's are built once, when it becomes the target.

    Attributes:
        points: ``(M, 3)`` float64 on the refiner's voxel grid.
        net_points: ``(num_points, 3)`` float32 network input (``None`` unless needed).
        num_valid: points left after the finite/zero/range filters.
        length: RMS range (m) of ``points``: turns radians into metres for degeneracy.
        prepared: the ``preprocess`` result the network consumes (``None`` without one).
        sub: small_gicp cloud of at most ``refine_source_points`` (made by the refiner).
        neighbours: neighbours for the covariances and normals (0: no small_gicp side).
        threads: small_gicp threads.
    """

    points: np.ndarray
    net_points: np.ndarray | None
    num_valid: int
    length: float = 1.0
    prepared: PreparedCloud | None = None
    sub: Any = None
    neighbours: int = 0
    threads: int = 1
    _gicp: Any = field(default=None, init=False, repr=False, compare=False)
    _tree: Any = field(default=None, init=False, repr=False, compare=False)
    _lock: threading.Lock = field(
        default_factory=threading.Lock, init=False, repr=False, compare=False
    )

    @property
    def ring_spacing(self) -> float:
        """Degrees between the scan's neighbouring rings (``preprocess.ring_spacing``; 0.0:
        unknown, a cloud prepared without the network's preprocessing)."""
        return self.prepared.ring_spacing if self.prepared is not None else 0.0

    @property
    def usable(self) -> bool:
        """Whether the cloud has a small_gicp side (enough points for its neighbourhoods)."""
        return 0 < self.neighbours <= len(self.points)

    @property
    def gicp(self) -> Any:
        """small_gicp cloud of ``points`` with covariances and normals (``None``: too few)."""
        self.build()
        return self._gicp

    @property
    def tree(self) -> Any:
        """small_gicp KD-tree over ``points`` (``None``: too few)."""
        self.build()
        return self._tree

    def build(self, threads: int | None = None) -> None:
        """Builds the small_gicp side now (default: on first use), on ``threads`` (default
        ``self.threads``)."""
        if not self.usable:
            return
        n = self.threads if threads is None else int(threads)
        with self._lock:
            if self._gicp is not None:
                return
            gicp = small_gicp.PointCloud(self.points)
            tree = small_gicp.KdTree(gicp, num_threads=n)
            small_gicp.estimate_normals_covariances(gicp, tree, self.neighbours, num_threads=n)
            self._tree, self._gicp = tree, gicp


def ensure_points(points: np.ndarray) -> np.ndarray:
    """``points`` as an ``(N, 3+)`` array, or :class:`DataError`."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(f'a cloud must be (N, 3+), got shape {arr.shape}')
    return arr


class Preparer:
    """Prepares scans for one configuration (thread-safe cache of the last ``capacity``, two).

    Args:
        pre: the preprocess section.
        pipeline: the pipeline section (``preprocess``: ``False`` only drops non-finite/zero
            points, no range crop, no grid; ``coarse``: whether the network's input is made
            too; ``threads``: small_gicp's; ``cache_clouds``: keep the last two).
        neighbours: neighbours for covariances and normals (``refine.neighbours``).
    """

    def __init__(self, pre: PreprocessConfig, pipeline: PipelineConfig, neighbours: int) -> None:
        self.filtered = pipeline.preprocess
        self.pre = (
            pre
            if self.filtered
            else replace(pre, min_range=0.0, max_range=1e9, voxel_size=0.0, adaptive=False)
        )
        self.need_net = coarse_abilities(pipeline.coarse).needs_network
        self.neighbours = neighbours
        self.threads = pipeline.threads
        self.cache = pipeline.cache_clouds
        self.capacity = 2  # clouds kept (odometry: the pair); a map's keyframes need more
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
        self._keep(key, cloud)
        return cloud

    def adopt(self, points: np.ndarray, payload: dict[str, Any]) -> Cloud:
        """The :class:`Cloud` of ``points`` from another process's preparation of them
        (:func:`relato_core.remote_child.prepared_payload` of a preparer with this configuration),
        cached as if prepared here; its small_gicp side is built here, on first use."""
        cloud = Cloud(
            np.ascontiguousarray(payload['points'], dtype=np.float64),
            payload['net_points'] if self.need_net else None,
            int(payload['num_valid']),
            length=float(payload['length']),
            prepared=payload['prepared'],
            neighbours=self.neighbours,
            threads=self.threads,
        )
        if self.cache:
            self._keep(_fingerprint(ensure_points(points)), cloud)
        return cloud

    def _keep(self, key: tuple, cloud: Cloud) -> None:
        with self._lock:
            self._clouds.pop(key, None)
            self._clouds[key] = cloud
            while len(self._clouds) > self.capacity:
                self._clouds.pop(next(iter(self._clouds)))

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
                near = derived_min_range(points, self.pre)
                n_valid = len(valid_points(points, near, self.pre.max_range))
                return Cloud(np.zeros((0, 3)), None, n_valid)
            xyz, net, n_valid = prep.refine_points, prep.net_points, prep.num_valid
        else:
            xyz = valid_points(points, 0.0, np.inf).astype(np.float64)
            net, n_valid = None, len(xyz)
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        cloud = Cloud(
            xyz,
            net if self.need_net else None,
            n_valid,
            prepared=prep,
            neighbours=self.neighbours,
            threads=self.threads,
        )
        if cloud.usable:
            cloud.length = float(np.sqrt(np.mean(np.einsum('ij,ij->i', xyz, xyz)))) or 1.0
        return cloud


@reads('preprocess', 'pipeline', 'refine')
def get_preparer(config: RelatoConfig) -> Preparer:
    """The prepare stage of ``config`` (``preprocess`` section, ``pipeline.preprocess``)."""
    return Preparer(config.preprocess, config.pipeline, config.refine.neighbours)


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

"""Scan-to-local-map tracking: refine a predicted pose against a voxel map of recent scans.

The map is small_gicp's ``GaussianVoxelMap`` (one Gaussian per voxel, VGICP; least recently
used voxels are dropped), chosen by measurement over KISS-ICP's ``VoxelHashMap`` on KITTI 00 and
the raw drive (docs/notes/2026-12-16-every-scan-at-10hz.md): as accurate or better at the same
voxel size and ~1.5x faster than rebuilding a KD-tree over the hash map's points each scan. The
correspondence distance adapts as in KISS-ICP (:class:`AdaptiveThreshold`, below).

Each result is verified before it is trusted: fitness and inlier RMSE against the previous
trusted scan (the same honest score as the pair pipeline), degeneracy of the point-to-plane
Hessian, and the size of the correction the refinement made to the prediction (a large
correction means the prediction was outside the refiner's basin, where a wrong minimum is
possible). The tracker takes its config section (``tracking``) and the few values it shares
with the pair pipeline; :func:`get_tracking` builds it from the whole config.

Example:
    >>> tracker = get_tracking(RelatoConfig())  # doctest: +SKIP
    >>> scan = tracker.prepare(points)  # doctest: +SKIP
    >>> result = tracker.track(scan, T_odom_predicted)  # doctest: +SKIP
    >>> if result.success: tracker.integrate(scan, result.transform)  # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import small_gicp

from relato_core import covariance as cov
from relato_core.config import RelatoConfig, TrackingConfig
from relato_core.errors import ConfigError, DataError
from relato_core.fitness import SCORE_POINTS, stride
from relato_core.geometry import finite_mask, transform_errors
from relato_core.geometry.se3 import rigid_inverse
from relato_core.geometry.voxel import voxel_means
from relato_core.preprocess import ring_spacing
from relato_core.stage_registry import reads

__all__ = ['AdaptiveThreshold', 'LocalMapTracker', 'TrackResult', 'TrackScan', 'get_tracking']

# The refiner's own constants (not settings): VGICP iterations, the adaptive threshold's sigma
# before any motion and the model error it ignores, the floor of the correspondence distance.
_MAX_ITERATIONS = 30
_INITIAL_SIGMA = 2.0  # m
_MIN_MOTION = 0.1  # m
_MIN_CORRESPONDENCE = 0.5  # m
_LRU_CLEAR_CYCLE = 10
# A refinement that ran out of iterations is run this many more from where it stopped: when
# that moves the pose less than _SETTLED it had settled, not diverged. The voxel map's
# correspondences can flip between two sets at the minimum, and the pose then cycles between
# two states forever, never under small_gicp's convergence bounds (1 mm, 0.1 deg): measured on
# the real drive 0005, a 2-cycle of 2.6 mm and 0.002 deg that sent a right pose (fitness 0.77)
# to the global path. 1 cm is a twentieth of the fitness radius.
_SETTLE_ITERATIONS = 3
_SETTLED = (0.05, 0.01)  # deg, m


class AdaptiveThreshold:
    """KISS-ICP's adaptive correspondence threshold (Vizzo et al., RA-L 2023, ``threshold.py``):
    ``sigma`` is the RMS of past model deviations (prediction vs. result) that exceeded
    ``min_motion``; the tracker matches within ``3 sigma``.

    Args:
        initial: sigma (m) before any motion has been seen.
        min_motion: deviations whose model error (m) is at most this are not counted.
        max_range: m; turns a rotation error into metres (``2 r sin(theta / 2)``).
    """

    def __init__(self, initial: float, min_motion: float, max_range: float) -> None:
        self.initial, self.min_motion, self.max_range = initial, min_motion, max_range
        self.reset()

    def reset(self) -> None:
        self._sse, self._count = 0.0, 0

    @property
    def sigma(self) -> float:
        return self.initial if self._count == 0 else float(np.sqrt(self._sse / self._count))

    def update(self, deviation: np.ndarray) -> None:
        """Counts one ``(4, 4)`` deviation ``inv(prediction) @ result``."""
        cos = np.clip((np.trace(deviation[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        theta = float(np.arccos(cos))
        error = float(np.linalg.norm(deviation[:3, 3])) + 2.0 * self.max_range * np.sin(theta / 2)
        if error > self.min_motion:
            self._sse += error * error
            self._count += 1


@dataclass
class TrackScan:
    """One scan prepared for tracking (sensor frame).

    Attributes:
        points: ``(M, 3)`` float64 on the ``source_voxel`` grid.
        cloud: small_gicp cloud of ``points`` with covariances and normals.
        tree: small_gicp KD-tree over ``points``.
        length: RMS range (m) of ``points`` (radians -> metres for degeneracy).
    """

    points: np.ndarray
    cloud: Any
    tree: Any
    length: float


@dataclass
class TrackResult:
    """A refined pose and its verification.

    Attributes:
        transform: ``(4, 4)`` T_odom_sensor after refinement.
        initial: ``(4, 4)`` the pose refinement started from.
        fitness: share of points within ``inlier_distance`` of the previous trusted scan.
        rmse: m, inlier RMSE.
        degeneracy: weakest / strongest eigenvalue of the scaled Hessian (1: isotropic).
        correction: ``(deg, m)`` between ``initial`` and ``transform``.
        covariance: ``(6, 6)`` x, y, z, roll, pitch, yaw in the sensor frame.
        success: every check passed.
        reasons: the checks that failed (``low_fitness``, ``high_rmse``, ``degenerate``,
            ``large_correction``, ``not_converged``, ``empty_map``), or ``out_of_reach``
            alone (not refined: :meth:`LocalMapTracker.reach`; ``message`` says why).
        margin: the smallest relative margin over the passed checks (0: at a limit).
        message: ``'ok'`` or why not.
        timings: ms: ``align``, ``verify``.
    """

    transform: np.ndarray
    initial: np.ndarray
    fitness: float = 0.0
    rmse: float = float('inf')
    degeneracy: float = 0.0
    correction: tuple[float, float] = (0.0, 0.0)
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * cov.UNKNOWN_COVARIANCE)
    success: bool = False
    reasons: list[str] = field(default_factory=list)
    margin: float = 0.0
    message: str = ''
    timings: dict[str, float] = field(default_factory=dict)


class LocalMapTracker:
    """Refines predicted poses against a local voxel map of recent trusted scans, in ``odom``.

    Args:
        config: the ``tracking`` section (``voxel_size``, ``source_voxel``, ``max_range`` (also
            the KISS-ICP threshold's lever arm), ``map_horizon``, ``min_fitness``,
            ``max_rmse``, ``max_correction``, ``max_correction_deg``); validated here.
        min_range: m, points nearer than this are dropped (the vehicle; ``preprocess``'s).
        neighbours: per point, for covariances and normals (the pair refiner's).
        wide_ring_neighbours: the same for a sensor with wide rings (``tracking``'s; 0: as
            ``neighbours``), decided from the first scan after each reset.
        wide_rings: degrees between rings from which a sensor has wide ones (the
            verification's ``sparse_ring_spacing``; 0: never).
        inlier_distance: m, fitness radius (the pair verification's).
        max_degeneracy: ratio below: degenerate, not trusted (0 disables; the verification's).
        threads: OpenMP threads of small_gicp (``pipeline.threads``).

    Raises:
        ConfigError: an invalid section, or ``config.max_range`` not beyond ``min_range``.
    """

    def __init__(
        self,
        config: TrackingConfig,
        *,
        min_range: float,
        neighbours: int,
        wide_ring_neighbours: int = 0,
        wide_rings: float = 0.0,
        inlier_distance: float,
        max_degeneracy: float,
        threads: int,
    ) -> None:
        config.validate()
        if config.max_range <= min_range:
            raise ConfigError(
                f'tracking.max_range ({config.max_range} m) must exceed min_range ({min_range} m)'
            )
        self.config = config
        self.min_range, self.threads = min_range, threads
        self._neighbours, self._wide_neighbours = neighbours, wide_ring_neighbours
        self._wide_rings = wide_rings
        self.inlier_distance, self.max_degeneracy = inlier_distance, max_degeneracy
        self.threshold = AdaptiveThreshold(_INITIAL_SIGMA, _MIN_MOTION, config.max_range)
        self.reset()

    # -- state ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Empties the map and forgets the motion statistics."""
        self._map = self._new_map()
        # the previous trusted scan, its pose and the pose's inverse (every verification maps
        # the scan into its frame)
        self._last: tuple[TrackScan, np.ndarray, np.ndarray] | None = None
        self.threshold.reset()
        self.insertions = 0
        self.neighbours = self._neighbours  # wide_ring_neighbours once the sensor is known
        self.ring_spacing: float | None = None  # the sensor's, read from the first scan

    @property
    def empty(self) -> bool:
        return self._last is None

    @property
    def map_size(self) -> int:
        """Voxels in the map."""
        return int(self._map.size())

    def re_anchor(self, scans: list[tuple[TrackScan, np.ndarray]]) -> None:
        """Rebuilds the map from ``(scan, T_odom_sensor)`` pairs (oldest first); keeps sigma."""
        self._map = self._new_map()
        self._last = None
        for scan, pose in scans:
            self._insert(scan, pose)

    # -- one scan ---------------------------------------------------------------------------

    def prepare(self, points: np.ndarray) -> TrackScan:
        """Crops and downsamples a raw scan, with covariances, normals and a KD-tree.

        Args:
            points: ``(N, 3+)`` sensor frame, metres (non-finite rows are dropped).

        Raises:
            DataError: fewer than ``neighbours`` points are left.
        """
        xyz = np.asarray(points)[:, :3]
        if not np.isfinite(xyz.sum()):
            xyz = xyz[finite_mask(xyz)]
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        if self.ring_spacing is None:
            self._choose_neighbours(xyz)
        if len(xyz) < self.neighbours:
            raise DataError(f'too few points for tracking: {len(xyz)} finite')
        # the grid first (small_gicp's cells), the range band on its (~10x fewer) points
        pts = voxel_means(xyz, self.config.source_voxel, origin=True, threads=self.threads)
        r2 = np.einsum('ij,ij->i', pts, pts)
        keep = (r2 >= self.min_range**2) & (r2 <= self.config.max_range**2)
        cloud = small_gicp.PointCloud(np.ascontiguousarray(pts if keep.all() else pts[keep]))
        if cloud.size() < self.neighbours:
            raise DataError(f'too few points for tracking: {cloud.size()} voxels in range')
        tree = small_gicp.KdTree(cloud, num_threads=self.threads)
        small_gicp.estimate_normals_covariances(
            cloud, tree, self.neighbours, num_threads=self.threads
        )
        pts = np.ascontiguousarray(cloud.points()[:, :3])
        length = float(np.sqrt(np.mean(np.einsum('ij,ij->i', pts, pts)))) or 1.0
        return TrackScan(pts, cloud, tree, length)

    def _choose_neighbours(self, xyz: np.ndarray) -> None:
        """The covariance neighbours for this sensor, from its ring spacing.

        On a sensor with wide rings (VLP-16: 2 deg, OS0-32: 2.9 deg) the ``neighbours``
        nearest points of a ground point lie on its own ring, a short arc: a line, whose
        covariance leaves the normal any direction across the ring (small_gicp's plane
        regularisation picks one), so rings of the ground pose as walls across the travel and
        bias the motion along it. A longer arc curves and fixes the normal: 15 neighbours
        instead of 10 took the simulated VLP-16 drives' mean signed error along travel from
        +2.17 +/- 0.88 to +0.29 +/- 0.52 mm (sim08) and ATE 0.194 -> 0.114 m (four 300-scan
        drives: ATE 0.040/0.102/0.033/0.194 -> 0.025/0.115/0.023/0.114 m), while on HDL-64E
        (rings 0.5 deg apart, neighbourhoods already span several) 15 made two of four drives
        worse (ATE 0.018 -> 0.040, 0.014 -> 0.068 m).
        """
        spacing = ring_spacing(xyz)
        if spacing <= 0.0:  # too few points to tell: the next scan decides
            return
        self.ring_spacing = spacing
        wide = self.wide_rings and self._wide_neighbours > 0
        self.neighbours = self._wide_neighbours if wide else self._neighbours

    @property
    def wide_rings(self) -> bool:
        """Whether the sensor read since the last reset has wide rings (False until read)."""
        spacing = self.ring_spacing
        return spacing is not None and 0.0 < self._wide_rings <= spacing

    def reach(self, predicted: np.ndarray) -> str:
        """Why local refinement cannot start from a prediction that moves the sensor by
        ``predicted`` (``(4, 4)``, from the last trusted scan): no map yet, or a motion beyond
        ``max_predicted_translation`` / ``max_predicted_rotation_deg``; ``''`` when it can."""
        if self.empty:
            return 'no local map'
        c = self.config
        re, te = transform_errors(predicted, np.eye(4))
        if re > c.max_predicted_rotation_deg or te > c.max_predicted_translation:
            return (
                f'predicted motion {te:.2f} m / {re:.1f} deg is beyond local refinement '
                f'({c.max_predicted_translation} m / {c.max_predicted_rotation_deg} deg)'
            )
        return ''

    def track(
        self,
        scan: TrackScan,
        initial: np.ndarray,
        max_correction: float | None = None,
        predicted: np.ndarray | None = None,
    ) -> TrackResult:
        """Refines ``initial`` (T_odom_sensor, e.g. the constant-velocity prediction).

        The correspondence distance is ``3 sigma`` (adaptive). Nothing is changed: call
        :meth:`integrate` with the pose to keep. ``max_correction`` (m) overrides the
        translation bound once (the first scans, when there is no motion model yet).
        ``predicted``: the predicted motion from the last trusted scan (``(4, 4)``); when it
        is out of :meth:`reach` nothing is refined (``out_of_reach``, the reason its message).
        """
        why = self.reach(predicted) if predicted is not None else ''
        if why:
            initial = np.asarray(initial, np.float64)
            return TrackResult(initial.copy(), initial.copy(), reasons=['out_of_reach'],
                               message=why)  # fmt: skip
        distance = 3.0 * self.threshold.sigma
        return self._refine(scan, initial, distance, True, max_correction)

    def refine(self, scan: TrackScan, initial: np.ndarray, distance: float = 1.0) -> TrackResult:
        """Refines a pose from elsewhere (the global path) without the correction check."""
        return self._refine(scan, initial, distance, check_correction=False)

    def integrate(
        self, scan: TrackScan, pose: np.ndarray, prediction: np.ndarray | None = None
    ) -> None:
        """Inserts a trusted scan at ``pose`` and counts ``inv(prediction) @ pose`` for sigma."""
        if prediction is not None:
            self.threshold.update(rigid_inverse(prediction) @ pose)
        self._insert(scan, pose)

    # -- internals --------------------------------------------------------------------------

    def _new_map(self) -> Any:
        voxel_map = small_gicp.GaussianVoxelMap(self.config.voxel_size)
        voxel_map.set_lru(horizon=self.config.map_horizon, clear_cycle=_LRU_CLEAR_CYCLE)
        return voxel_map

    def _insert(self, scan: TrackScan, pose: np.ndarray) -> None:
        self._map.insert(scan.cloud, np.asarray(pose, np.float64))
        pose = np.asarray(pose, np.float64).copy()
        self._last = (scan, pose, rigid_inverse(pose))
        self.insertions += 1

    def _refine(
        self,
        scan: TrackScan,
        initial: np.ndarray,
        distance: float,
        check_correction: bool,
        max_correction: float | None = None,
    ) -> TrackResult:
        initial = np.asarray(initial, np.float64)
        if self._last is None:
            return TrackResult(initial.copy(), initial.copy(), reasons=['empty_map'],
                               message='no map yet')  # fmt: skip
        t0 = time.perf_counter()
        res = small_gicp.align(
            self._map,
            scan.cloud,
            initial,
            max_correspondence_distance=max(distance, _MIN_CORRESPONDENCE),
            num_threads=self.threads,
            max_iterations=_MAX_ITERATIONS,
        )
        T = np.asarray(res.T_target_source, np.float64)
        converged = bool(res.converged) or self._settled(scan, T, distance)
        t1 = time.perf_counter()
        bound = self.config.max_correction if max_correction is None else max_correction
        out = self._verify(scan, T, initial, check_correction, converged, bound)
        out.timings = {'align': 1e3 * (t1 - t0), 'verify': 1e3 * (time.perf_counter() - t1)}
        return out

    def _settled(self, scan: TrackScan, T: np.ndarray, distance: float) -> bool:
        """Whether a refinement that ran out of iterations at ``T`` had settled there: a few
        more iterations from ``T`` move it less than ``_SETTLED``."""
        res = small_gicp.align(
            self._map,
            scan.cloud,
            T,
            max_correspondence_distance=max(distance, _MIN_CORRESPONDENCE),
            num_threads=self.threads,
            max_iterations=_SETTLE_ITERATIONS,
        )
        re, te = transform_errors(np.asarray(res.T_target_source, np.float64), T)
        return bool(re < _SETTLED[0] and te < _SETTLED[1])

    def _verify(
        self, scan: TrackScan, T: np.ndarray, initial: np.ndarray, check_correction: bool,
        converged: bool, bound: float,
    ) -> TrackResult:  # fmt: skip
        """Scores ``T`` against the previous trusted scan (its plane normals and KD-tree)."""
        assert self._last is not None
        c = self.config
        ref, _, ref_inverse = self._last
        T_ref = ref_inverse @ T  # this scan in the reference scan's frame
        pts = stride(scan.points, SCORE_POINTS)  # the pair pipeline's score sample
        moved = pts @ T_ref[:3, :3].T + T_ref[:3, 3]
        idx, sq = ref.tree.batch_knn_search(moved, 1, num_threads=self.threads)
        d2 = sq[:, 0]
        inl = d2 <= self.inlier_distance**2
        out = TrackResult(T.copy(), initial.copy())
        out.correction = transform_errors(T, initial)
        reasons: dict[str, str] = {}
        margins: list[float] = []
        if inl.sum() > 6:
            out.fitness = float(inl.mean())
            out.rmse = float(np.sqrt(d2[inl].mean()))
            j = idx[inl, 0].astype(np.int64)
            normals = ref.cloud.normals()[j, :3]
            r = np.einsum('ij,ij->i', moved[inl] - ref.points[j], normals)
            out.covariance, out.degeneracy = cov.point_to_plane(
                pts[inl], normals, T_ref, r, scan.length
            )
        if out.fitness < c.min_fitness:
            reasons['low_fitness'] = f'low fitness {out.fitness:.3f} < {c.min_fitness}'
        margins.append(out.fitness / c.min_fitness - 1.0 if c.min_fitness > 0 else 1.0)
        if out.rmse > c.max_rmse:
            reasons['high_rmse'] = f'high inlier RMSE {out.rmse:.3f} m > {c.max_rmse}'
        margins.append(1.0 - out.rmse / c.max_rmse)
        if self.max_degeneracy > 0.0:
            if out.degeneracy < self.max_degeneracy:
                reasons['degenerate'] = f'degenerate geometry ({out.degeneracy:.1e})'
            margins.append(out.degeneracy / self.max_degeneracy - 1.0)
        if check_correction:
            re, te = out.correction
            if re > c.max_correction_deg or te > bound:
                reasons['large_correction'] = (
                    f'refinement moved the prediction {te:.2f} m / {re:.1f} deg '
                    f'(> {bound} m / {c.max_correction_deg} deg)'
                )
            margins.append(min(1.0 - te / bound, 1.0 - re / c.max_correction_deg))
        if not converged:
            reasons['not_converged'] = 'refinement did not converge'
        out.reasons = list(reasons)
        out.success = not reasons
        out.margin = float(min(margins))
        out.message = '; '.join(reasons.values()) or 'ok'
        return out


@reads('tracking', 'preprocess', 'refine', 'verify', 'pipeline')
def get_tracking(config: RelatoConfig) -> LocalMapTracker:
    """The tracker of ``config.tracking``, with the range floor, the neighbours, the fitness
    radius, the degeneracy bound and the threads of the pair pipeline's sections."""
    return LocalMapTracker(
        config.tracking,
        min_range=config.preprocess.min_range,
        neighbours=config.refine.neighbours,
        wide_ring_neighbours=config.tracking.wide_ring_neighbours,
        wide_rings=config.verify.sparse_ring_spacing if config.verify.adaptive else 0.0,
        inlier_distance=config.verify.inlier_distance,
        max_degeneracy=config.verify.max_degeneracy,
        threads=config.pipeline.threads,
    )

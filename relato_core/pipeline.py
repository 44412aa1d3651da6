"""The stages behind :class:`~relato_core.registrar.Registrar`, each one small and switchable.

1. :meth:`Pipeline.prepare`: a raw scan -> the network's input, the refiner's voxel cloud (with
   GICP covariances or plane normals) and a KD-tree (``data.preprocess`` does the filtering).
2. :meth:`Pipeline.coarse`: the global estimate: the network's coarse/refined transforms and its
   next-best candidates (``coarse='network'``), FPFH + RANSAC (``'fpfh'``), or nothing.
3. :meth:`Pipeline.hypotheses`: the distinct transforms worth refining: the refined, the coarse,
   the 180-degree flip about the source's z axis, the candidates, an initial guess.
4. :meth:`Pipeline.refine`: a quick fitness ranks them; the best few get GICP (small_gicp) or
   point-to-plane ICP (open3d) over a coarse-to-fine correspondence schedule.
5. :meth:`Pipeline.verify`: the honest score (inlier fitness and RMSE at ``inlier_distance``
   against the target's KD-tree), the choice, the 6x6 covariance, and the reasons not to trust
   it: too few points, low fitness, high RMSE, an equally good distinct rival, degeneracy, a
   guess that refinement moved out of its capture range to an unconvincing fit.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import small_gicp

from relato_core import covariance as cov
from relato_core.config import RelatoConfig
from relato_core.data.preprocess import PreparedCloud, preprocess, valid_points
from relato_core.errors import DataError
from relato_core.geometry import rot_z, transform_errors

__all__ = ['Cloud', 'Coarse', 'Hypothesis', 'Verdict', 'Pipeline', 'SCORE_POINTS']

SCORE_POINTS = 6000  # at most this many source points (evenly strided) enter a score
_FLIP = rot_z(np.pi)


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
        prepared: the ``data.preprocess`` result the network consumes (``None`` without one).
    """

    points: np.ndarray
    net_points: np.ndarray | None
    num_valid: int
    gicp: Any = None
    tree: Any = None
    length: float = 1.0
    prepared: PreparedCloud | None = None
    sub: Any = None  # small_gicp cloud of at most refine_source_points, made on first use


@dataclass
class Coarse:
    """The global stage's answer (``T_target_source`` each)."""

    coarse: np.ndarray | None = None
    refined: np.ndarray | None = None
    candidates: list[np.ndarray] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class Hypothesis:
    """One transform tried: where it started, where refinement took it, how well it scores."""

    label: str
    init: np.ndarray
    transform: np.ndarray
    prescore: float = 0.0
    fitness: float = 0.0
    rmse: float = float('inf')
    hessian: np.ndarray | None = None  # (6, 6) x, y, z, roll, pitch, yaw
    residual_variance: float = 1.0


@dataclass
class Verdict:
    """The chosen hypothesis and whether to trust it."""

    best: Hypothesis
    covariance: np.ndarray
    success: bool
    message: str
    reasons: list[str] = field(default_factory=list)  # low_fitness high_rmse ambiguous degenerate


class Pipeline:
    """The registration stages for one configuration (thread-safe: the network is locked).

    Args:
        config: the whole configuration (``preprocess``, ``model``, ``pipeline`` sections).
        estimator: a ready network estimator (built lazily from ``config`` when ``None`` and
            ``pipeline.coarse == 'network'``).
    """

    def __init__(self, config: RelatoConfig, estimator: Any = None) -> None:
        self.cfg = config
        self.p = config.pipeline
        self._estimator = estimator
        self._lock = threading.Lock()
        self._cache_lock = threading.Lock()
        self._cache: dict[tuple, Cloud] = {}  # fingerprint -> prepared cloud (at most 2)
        if not self.p.preprocess:
            self._pre = replace(config.preprocess, min_range=0.0, max_range=1e9, voxel_size=0.0)
        else:
            self._pre = config.preprocess

    # 1. preprocessing -------------------------------------------------------------------
    def prepare(self, points: np.ndarray) -> Cloud:
        """Filters, voxelises and samples one raw scan (cached: see ``pipeline.cache_clouds``).

        In odometry each scan is the source of one call and the target of the next; the last
        two prepared clouds are kept, keyed by a fingerprint of the array (its buffer, shape
        and a sample of its rows), so a scan is prepared once.
        """
        if not self.p.cache_clouds:
            return self._prepare(points)
        key = _fingerprint(points)
        with self._cache_lock:
            hit = self._cache.get(key)
        if hit is not None:
            return hit
        cloud = self._prepare(points)
        with self._cache_lock:
            self._cache[key] = cloud
            while len(self._cache) > 2:
                self._cache.pop(next(iter(self._cache)))
        return cloud

    def clear_cache(self) -> None:
        """Forgets the prepared clouds (cold timings)."""
        with self._cache_lock:
            self._cache.clear()

    def _prepare(self, points: np.ndarray) -> Cloud:
        """Filters, voxelises and samples one raw scan.

        Args:
            points: ``(N, 3+)`` metres.

        Returns:
            The :class:`Cloud`; ``num_valid`` may be below ``pipeline.min_points`` (the caller
            decides).

        Raises:
            DataError: not an ``(N, 3+)`` array.
        """
        need_net = self.p.coarse == 'network'
        prep = None
        if self.p.preprocess or need_net:
            try:
                prep = preprocess(points, self._pre)
            except DataError:  # fewer than 3 valid points
                n_valid = len(valid_points(points, self._pre.min_range, self._pre.max_range))
                return Cloud(np.zeros((0, 3)), None, n_valid)
            xyz, net, n_valid = prep.refine_points, prep.net_points, prep.num_valid
        else:
            xyz = valid_points(points, 0.0, np.inf).astype(np.float64)
            net, n_valid = None, len(xyz)
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        cloud = Cloud(xyz, net if need_net else None, n_valid, prepared=prep)
        if len(xyz) >= self.p.refine_neighbours:
            cloud.gicp = small_gicp.PointCloud(xyz)
            cloud.tree = small_gicp.KdTree(cloud.gicp, num_threads=self.p.threads)
            small_gicp.estimate_normals_covariances(
                cloud.gicp, cloud.tree, self.p.refine_neighbours, num_threads=self.p.threads
            )
            cloud.length = float(np.sqrt(np.mean(np.einsum('ij,ij->i', xyz, xyz)))) or 1.0
        return cloud

    # 2. global estimate -----------------------------------------------------------------
    def coarse(self, src: Cloud, tgt: Cloud) -> Coarse:
        """The global stage for the configured ``pipeline.coarse``."""
        if self.p.coarse == 'network':
            return self._network(src, tgt)
        if self.p.coarse == 'fpfh':
            return self._fpfh(src, tgt)
        return Coarse()

    def wants_fallback(self, verdict: Verdict) -> bool:
        """Whether the classical global stage should check the network's answer.

        When the answer failed for a poor or ambiguous score, and when it passed but is not
        clearly right: fitness below ``confident_fitness``, or refinement had to move the
        network's estimate farther than ``max_correction``/``max_correction_deg`` (the
        estimate was outside the refiner's basin, so a wrong local minimum is possible).
        Degenerate geometry stays a failure: another start cannot make it observable.
        """
        if self.p.fallback != 'fpfh' or self.p.coarse != 'network':
            return False
        if not verdict.success:
            return bool(
                {'low_fitness', 'high_rmse', 'ambiguous', 'unconfirmed'} & set(verdict.reasons)
            )
        best = verdict.best
        if best.fitness < self.p.confident_fitness:
            return True
        re, te = transform_errors(best.transform, best.init)
        return bool(re > self.p.max_correction_deg or te > self.p.max_correction)

    def fallback(self, src: Cloud, tgt: Cloud) -> list[Hypothesis]:
        """The FPFH + RANSAC estimate as one more hypothesis, labelled ``fallback``."""
        T = self._fpfh(src, tgt).coarse
        return [Hypothesis('fallback', T.copy(), T.copy())]

    def _network(self, src: Cloud, tgt: Cloud) -> Coarse:
        with self._lock:
            if self._estimator is None:
                from relato_core.model.inference import NetworkEstimator

                self._estimator = NetworkEstimator(self.cfg)
            est = self._estimator.estimate(src.prepared, tgt.prepared)
        candidates = [np.asarray(T, np.float64) for T in (est.candidates or [])]
        return Coarse(
            np.asarray(est.coarse, np.float64),
            np.asarray(est.refined, np.float64),
            candidates,
            dict(getattr(est, 'timings', {}) or {}),
        )

    def _fpfh(self, src: Cloud, tgt: Cloud) -> Coarse:
        from relato_core.baselines.fpfh_ransac import fpfh_cloud, ransac_fpfh

        voxel = self.p.fpfh_voxel
        coarser = voxel > self._pre.refine_voxel_size
        s, s_f = fpfh_cloud(src.points, voxel, downsample=coarser)
        t, t_f = fpfh_cloud(tgt.points, voxel, downsample=coarser)
        T, _ = ransac_fpfh(
            s, s_f, t, t_f, voxel, self.p.ransac_max_iterations, 0.999, self._pre.seed
        )
        return Coarse(coarse=T, refined=T)

    # 3. hypotheses ----------------------------------------------------------------------
    def hypotheses(self, coarse: Coarse, initial_guess: np.ndarray | None) -> list[Hypothesis]:
        """The distinct starting transforms, most trusted first."""
        lead, other = coarse.refined, coarse.coarse
        if not self.p.use_refined:
            lead, other = other, lead
        items: list[tuple[str, np.ndarray | None]] = [('lead', lead)]
        if self.p.hypotheses:
            items.append(('other', other))
            if lead is not None:
                items.append(('flip', lead @ _FLIP))
            items += [(f'candidate{i}', T) for i, T in enumerate(coarse.candidates)]
        if initial_guess is not None:
            items.append(('guess', np.asarray(initial_guess, np.float64).reshape(4, 4)))
        if all(T is None for _, T in items):
            items.append(('identity', np.eye(4)))
        label = {'lead': 'refined', 'other': 'coarse'}
        if not self.p.use_refined:
            label = {'lead': 'coarse', 'other': 'refined'}
        if self.p.coarse == 'fpfh':
            label = {'lead': 'fpfh', 'other': 'fpfh'}
        out: list[Hypothesis] = []
        for name, T in items:
            if T is None or not np.all(np.isfinite(T)):
                continue
            if any(self._same(T, h.init) for h in out):
                continue
            out.append(Hypothesis(label.get(name, name), T.copy(), T.copy()))
        return out

    def _same(self, A: np.ndarray, B: np.ndarray) -> bool:
        re, te = transform_errors(A, B)
        return bool(re < self.p.distinct_rotation_deg and te < self.p.distinct_translation)

    # 4. refinement ----------------------------------------------------------------------
    def refine(self, hyps: list[Hypothesis], src: Cloud, tgt: Cloud) -> list[Hypothesis]:
        """Ranks ``hyps`` by a quick fitness, refines the best few and scores them honestly.

        A hypothesis is refined only while its quick fitness is at least ``prescore_keep`` times
        the best quick fitness reached so far (before or after refinement): a rival that could
        make the answer ambiguous is always refined, a hopeless one is not.

        Returns:
            The refined hypotheses, best quick-score first (at most ``max_hypotheses``).
        """
        if tgt.tree is None or len(src.points) == 0:
            return hyps[:1]
        sample = _stride(src.points, SCORE_POINTS // 2)
        for h in hyps:
            h.prescore = _fitness(sample, tgt.tree, h.init, self.p.prescore_distance)[0]
        ranked = sorted(hyps, key=lambda h: -h.prescore)
        best = ranked[0].prescore
        keep = [h for h in ranked if h.prescore >= self.p.prescore_keep * best]
        keep = keep[: self.p.max_hypotheses]
        if best < self.p.min_prescore:  # no overlap anywhere: refining would only burn time
            keep = keep[:1]
            for h in keep:
                h.fitness, h.rmse = _fitness(
                    _stride(src.points, SCORE_POINTS), tgt.tree, h.init, self.p.inlier_distance
                )
            return keep
        score_src = _stride(src.points, SCORE_POINTS)
        done: list[Hypothesis] = []
        bar = 0.0  # the best quick fitness reached after refinement so far
        for h in keep:
            if h.prescore < self.p.prescore_keep * bar:
                continue  # cannot rival what refinement already reached
            if any(self._in_basin(h.init, d.transform) for d in done):
                continue  # starts within the refiner's reach of a solution already found
            if self.p.refine == 'gicp' and src.gicp is not None:
                self._gicp(h, src, tgt)
            elif self.p.refine == 'point_to_plane' and src.gicp is not None:
                self._point_to_plane(h, src, tgt)
            h.fitness, h.rmse = _fitness(score_src, tgt.tree, h.transform, self.p.inlier_distance)
            after = _fitness(sample, tgt.tree, h.transform, self.p.prescore_distance)[0]
            bar = max(bar, after)
            done.append(h)
        return done

    def _in_basin(self, start: np.ndarray, solution: np.ndarray) -> bool:
        """Whether GICP started at ``start`` would land on ``solution`` (its capture range)."""
        re, te = transform_errors(start, solution)
        reach = self._schedule()[0]
        return bool(re < 2.0 * self.p.distinct_rotation_deg and te < reach)

    def _schedule(self) -> list[float]:
        return [*self.p.refine_schedule, self.p.refine_max_correspondence]

    def _source(self, src: Cloud) -> Any:
        """The source side of GICP: at most ``refine_source_points`` points, evenly strided.

        Halves the refinement's cost for ~0.01 m of accuracy (the target keeps every point).
        """
        cap = self.p.refine_source_points
        if cap <= 0 or len(src.points) <= cap:
            return src.gicp
        if src.sub is None:
            sub = small_gicp.PointCloud(np.ascontiguousarray(_stride(src.points, cap)))
            tree = small_gicp.KdTree(sub, num_threads=self.p.threads)
            small_gicp.estimate_covariances(
                sub, tree, self.p.refine_neighbours, num_threads=self.p.threads
            )
            src.sub = sub
        return src.sub

    def _gicp(self, h: Hypothesis, src: Cloud, tgt: Cloud) -> None:
        T = h.init
        source = self._source(src)
        for dist in self._schedule():
            res = small_gicp.align(
                tgt.gicp,
                source,
                tgt.tree,
                T,
                'GICP',
                max_correspondence_distance=dist,
                num_threads=self.p.threads,
                max_iterations=self.p.refine_max_iterations,
            )
            T = np.asarray(res.T_target_source)
        h.transform = T

    def _point_to_plane(self, h: Hypothesis, src: Cloud, tgt: Cloud) -> None:
        import open3d as o3d

        from relato_core.baselines.fpfh_ransac import refine_point_to_plane
        from relato_core.baselines.icp import to_o3d

        s = to_o3d(src.points, 0.0)
        t = to_o3d(tgt.points, 0.0)
        t.normals = o3d.utility.Vector3dVector(tgt.gicp.normals()[:, :3])
        T = refine_point_to_plane(
            s, t, h.init, tuple(self._schedule()), self.p.refine_max_iterations
        )
        h.transform = T

    # 5. verification --------------------------------------------------------------------
    def verify(self, refined: list[Hypothesis], src: Cloud, tgt: Cloud) -> Verdict:
        """Picks the best-scoring hypothesis and says whether it can be trusted."""
        ranked = sorted(refined, key=lambda h: (-h.fitness, h.rmse))
        best = ranked[0]
        covariance = np.eye(6) * cov.UNKNOWN_COVARIANCE
        if tgt.gicp is not None:
            self._information(best, src, tgt)
        if best.hessian is not None:
            covariance = cov.covariance_from_hessian(
                best.hessian, best.residual_variance * self.p.covariance_scale
            )
        if not self.p.verify:
            return Verdict(best, covariance, True, 'ok (verification off)')
        reasons: dict[str, str] = {}
        if best.fitness < self.p.min_fitness:
            reasons['low_fitness'] = f'low fitness {best.fitness:.3f} < {self.p.min_fitness}'
        if best.rmse > self.p.max_inlier_rmse:
            reasons['high_rmse'] = f'high inlier RMSE {best.rmse:.3f} m > {self.p.max_inlier_rmse}'
        for rival in ranked[1:]:
            if self._same(rival.transform, best.transform):
                continue
            if rival.fitness > best.fitness - self.p.min_hypothesis_margin:
                reasons['ambiguous'] = (
                    f'ambiguous: {rival.label} scores {rival.fitness:.3f} vs '
                    f'{best.label} {best.fitness:.3f}'
                )
                break
        unbacked = self._unbacked_correction(best)
        if unbacked:
            reasons['unconfirmed'] = unbacked
        if best.hessian is not None and self.p.max_degeneracy > 0.0:
            ratio, weak = cov.degeneracy(best.hessian, src.length)
            if ratio < self.p.max_degeneracy:
                axis = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')[int(np.argmax(np.abs(weak)))]
                reasons['degenerate'] = (
                    f'degenerate geometry: weakest direction ~{axis} ({ratio:.1e})'
                )
        message = '; '.join(reasons.values()) or 'ok'
        return Verdict(best, covariance, not reasons, message, list(reasons))

    def _unbacked_correction(self, best: Hypothesis) -> str | None:
        """Why a local start's answer is not trusted, or ``None``.

        A start that no global stage produced (the caller's guess, or identity) is refined by
        GICP alone; when refinement had to move it farther than ``max_correction`` /
        ``max_correction_deg`` it left the refiner's capture range and may have slid into
        another local minimum (along a street: the ground and the facades fit any shift), so
        only a confident fitness (``confident_fitness``) lets it pass. The network's answer
        gets the same test in :meth:`wants_fallback`.
        """
        if best.label not in ('guess', 'identity') or best.fitness >= self.p.confident_fitness:
            return None
        re, te = transform_errors(best.transform, best.init)
        if re <= self.p.max_correction_deg and te <= self.p.max_correction:
            return None
        return (
            f'unconfirmed: refinement moved the {best.label} {te:.1f} m, {re:.1f} deg (beyond '
            f'max_correction) to a fitness of only {best.fitness:.3f} < {self.p.confident_fitness}'
        )

    def _information(self, h: Hypothesis, src: Cloud, tgt: Cloud) -> None:
        """Point-to-plane Hessian and residual variance of ``h`` over its inliers.

        Computed the same way for either refiner, from the target's plane normals: it is the
        information matrix of the estimate and, through its spectrum, its observability.
        """
        T = h.transform
        moved = src.points @ T[:3, :3].T + T[:3, 3]
        idx, sq = tgt.tree.batch_knn_search(moved, 1, num_threads=self.p.threads)
        inl = sq[:, 0] <= self.p.inlier_distance**2
        if inl.sum() <= 6:
            return
        j = idx[inl, 0].astype(np.int64)
        normals = tgt.gicp.normals()[j, :3]
        r = np.einsum('ij,ij->i', moved[inl] - tgt.points[j], normals)
        h.hessian = cov.point_to_plane_hessian(src.points[inl], normals, T)
        h.residual_variance = float(np.sum(r**2) / max(len(r) - 6, 1))

    def too_few(self, src: Cloud, tgt: Cloud) -> str | None:
        """The reason registration cannot be attempted, or ``None``."""
        for name, c in (('source', src), ('target', tgt)):
            if c.num_valid < self.p.min_points or c.tree is None:
                return (
                    f'too few points: {name} has {c.num_valid} valid points '
                    f'(< {self.p.min_points})'
                )
        return None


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


def _stride(points: np.ndarray, n: int) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[:: int(np.ceil(len(points) / n))]


def _fitness(points: np.ndarray, tree: Any, T: np.ndarray, distance: float) -> tuple[float, float]:
    """Share of ``points`` (moved by ``T``) within ``distance`` of the tree, and their RMSE."""
    if len(points) == 0:
        return 0.0, float('inf')
    moved = points @ T[:3, :3].T + T[:3, 3]
    _, sq = tree.batch_knn_search(moved, 1, num_threads=2)
    d2 = sq[:, 0]
    inl = d2 <= distance**2
    if not inl.any():
        return 0.0, float('inf')
    return float(inl.mean()), float(np.sqrt(d2[inl].mean()))


def ensure_points(points: np.ndarray) -> np.ndarray:
    """``points`` as an ``(N, 3+)`` array, or :class:`DataError`."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(f'a cloud must be (N, 3+), got shape {arr.shape}')
    return arr

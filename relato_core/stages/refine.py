"""Stage 4, refine: a quick fitness ranks the hypotheses; the best few are refined locally.

A hypothesis is refined only while its quick fitness is at least ``prescore_keep`` times the
best quick fitness reached so far (before or after refinement): a rival that could make the
answer ambiguous is always refined, a hopeless one is not. The local method is chosen by
``pipeline.refine`` from :data:`REFINERS`: GICP (small_gicp), point-to-plane ICP (open3d) or
none; each runs the coarse-to-fine schedule ``refine.schedule + [refine.max_correspondence]``,
or only its last step from a start that is already close (quick fitness >= ``fine_start_prescore``:
the coarse steps then only repeat what the fine one does, ~1.6 ms a GICP on a KITTI pair).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import small_gicp

from relato_core.config import RefineConfig, RelatoConfig
from relato_core.fitness import SCORE_POINTS, inlier_fitness, stride
from relato_core.geometry import transform_errors
from relato_core.stage_registry import reads
from relato_core.stages.hypotheses import Hypothesis
from relato_core.stages.prepare import Cloud

__all__ = [
    'REFINERS',
    'SCORE_POINTS',
    'Gicp',
    'LocalRefiner',
    'PointToPlane',
    'Refine',
    'get_refine',
]


class LocalRefiner(Protocol):
    """A local method: ``T`` refined on a pair (``fine``: the schedule's last step only)."""

    def __call__(
        self, T: np.ndarray, src: Cloud, tgt: Cloud, fine: bool = False
    ) -> np.ndarray: ...

    def prepare(self, src: Cloud, threads: int | None = None) -> None:
        """Makes what it needs of the source ahead of a call (nothing for some methods)."""
        ...


def _schedule(config: RefineConfig) -> list[float]:
    """The coarse-to-fine correspondence distances: ``schedule + [max_correspondence]``."""
    return [*config.schedule, config.max_correspondence]


class Gicp:
    """small_gicp GICP of the ``refine`` section; the source side strided down to
    ``source_points`` (0: all)."""

    def __init__(self, config: RefineConfig, threads: int) -> None:
        self.schedule = _schedule(config)
        self.iterations = config.max_iterations
        self.source_points = config.source_points
        self.neighbours = config.neighbours
        self.threads = threads

    def source(self, src: Cloud, threads: int | None = None) -> Any:
        """At most ``source_points`` of the source (halves the cost for ~0.01 m), made once
        (on ``threads``, default this refiner's)."""
        cap = self.source_points
        if cap <= 0 or len(src.points) <= cap:
            return src.gicp
        if src.sub is None:
            n = self.threads if threads is None else int(threads)
            sub = small_gicp.PointCloud(np.ascontiguousarray(stride(src.points, cap)))
            tree = small_gicp.KdTree(sub, num_threads=n)
            small_gicp.estimate_covariances(sub, tree, self.neighbours, num_threads=n)
            src.sub = sub
        return src.sub

    def prepare(self, src: Cloud, threads: int | None = None) -> None:
        """GICP's source subset with its covariances (:meth:`source`)."""
        if src.usable:
            self.source(src, threads)

    def __call__(self, T: np.ndarray, src: Cloud, tgt: Cloud, fine: bool = False) -> np.ndarray:
        """``T`` refined by the schedule (``fine``: its last, finest step only)."""
        source = self.source(src)
        for dist in self.schedule[-1:] if fine else self.schedule:
            res = small_gicp.align(
                tgt.gicp,
                source,
                tgt.tree,
                T,
                'GICP',
                max_correspondence_distance=dist,
                num_threads=self.threads,
                max_iterations=self.iterations,
            )
            T = np.asarray(res.T_target_source)
        return T


class PointToPlane:
    """open3d point-to-plane ICP against the target's small_gicp normals."""

    def __init__(self, config: RefineConfig) -> None:
        self.schedule = tuple(_schedule(config))
        self.iterations = config.max_iterations

    def prepare(self, src: Cloud, threads: int | None = None) -> None:
        """Nothing: open3d builds its side in the call."""

    def __call__(self, T: np.ndarray, src: Cloud, tgt: Cloud, fine: bool = False) -> np.ndarray:
        """``T`` refined by the schedule (``fine``: its last, finest step only)."""
        import open3d as o3d

        from relato_core.classical import refine_point_to_plane, to_o3d

        s = to_o3d(src.points, 0.0)
        t = to_o3d(tgt.points, 0.0)
        t.normals = o3d.utility.Vector3dVector(tgt.gicp.normals()[:, :3])
        schedule = self.schedule[-1:] if fine else self.schedule
        return refine_point_to_plane(s, t, T, schedule, self.iterations)


@reads('refine', 'pipeline')
def _gicp(config: RelatoConfig) -> LocalRefiner | None:
    return Gicp(config.refine, config.pipeline.threads)


@reads('refine')
def _point_to_plane(config: RelatoConfig) -> LocalRefiner | None:
    return PointToPlane(config.refine)


@reads()
def _none(config: RelatoConfig) -> LocalRefiner | None:
    return None


# pipeline.refine -> factory(config) of a local method (None: no refinement); names:
# relato_core.stage_registry.REFINER_NAMES
REFINERS: dict[str, Callable[[RelatoConfig], LocalRefiner | None]] = {
    'gicp': _gicp,
    'point_to_plane': _point_to_plane,
    'none': _none,
}


class Refine:
    """Ranks, refines and scores hypotheses with one local method.

    Args:
        local: the local method (``None``: hypotheses are scored as they start).
        config: the ``refine`` section.
        inlier_distance: m; the fitness of the answer (``verify.inlier_distance``).
        basin_deg: a start this close (and within the schedule's first distance) to a solution
            already found lands on it (twice ``hypotheses.distinct_rotation_deg``).
        threads: small_gicp threads of the scores.
    """

    def __init__(
        self,
        local: LocalRefiner | None,
        config: RefineConfig,
        inlier_distance: float,
        basin_deg: float,
        threads: int,
    ) -> None:
        self.local = local
        self.prescore_distance = config.prescore_distance
        self.prescore_keep = config.prescore_keep
        self.min_prescore = config.min_prescore
        self.max_hypotheses = config.max_hypotheses
        self.inlier_distance = inlier_distance
        self.basin = (basin_deg, _schedule(config)[0])  # (degrees, metres)
        self.threads = threads
        self.fine_start = config.fine_start_prescore  # the fine step alone refines from this

    def __call__(self, hyps: list[Hypothesis], src: Cloud, tgt: Cloud) -> list[Hypothesis]:
        """The refined hypotheses, best quick-score first (at most ``max_hypotheses``)."""
        if not tgt.usable or len(src.points) == 0:
            return hyps[:1]
        sample = stride(src.points, SCORE_POINTS // 2)
        score_src = stride(src.points, SCORE_POINTS)
        for h in hyps:
            h.prescore = self._score(sample, tgt, h.init, self.prescore_distance)[0]
        ranked = sorted(hyps, key=lambda h: -h.prescore)
        best = ranked[0].prescore
        keep = [h for h in ranked if h.prescore >= self.prescore_keep * best]
        keep = keep[: self.max_hypotheses]
        if best < self.min_prescore:  # no overlap anywhere: refining would only burn time
            keep = keep[:1]
            for h in keep:
                h.fitness, h.rmse = self._score(score_src, tgt, h.init, self.inlier_distance)
            return keep
        done: list[Hypothesis] = []
        bar = 0.0  # the best quick fitness reached after refinement so far
        for i, h in enumerate(keep):
            if h.prescore < self.prescore_keep * bar:
                continue  # cannot rival what refinement already reached
            if any(self._in_basin(h.init, d.transform) for d in done):
                continue  # starts within the refiner's reach of a solution already found
            if self.local is not None and src.usable:
                h.transform = self.local(h.init, src, tgt, fine=h.prescore >= self.fine_start)
            h.fitness, h.rmse = self._score(score_src, tgt, h.transform, self.inlier_distance)
            if i + 1 < len(keep):  # the bar only judges the hypotheses still to come
                bar = max(bar, self._score(sample, tgt, h.transform, self.prescore_distance)[0])
            done.append(h)
        return done

    def prepare_source(self, src: Cloud, threads: int | None = None) -> None:
        """Makes what the local method needs of the source ahead of :meth:`__call__` (GICP's
        strided subset with its covariances), e.g. while the network runs elsewhere (then on
        ``threads``: the other core is busy)."""
        if self.local is not None:
            self.local.prepare(src, threads)

    def _score(self, pts: np.ndarray, tgt: Cloud, T: np.ndarray, d: float) -> tuple[float, float]:
        return inlier_fitness(pts, tgt.tree, T, d, self.threads)

    def _in_basin(self, start: np.ndarray, solution: np.ndarray) -> bool:
        re, te = transform_errors(start, solution)
        return bool(re < self.basin[0] and te < self.basin[1])


@reads('pipeline', 'refine', 'verify', 'hypotheses', *REFINERS.values())
def get_refine(config: RelatoConfig) -> Refine:
    """The refine stage: the ``pipeline.refine`` method and the ``refine`` section."""
    return Refine(
        REFINERS[config.pipeline.refine](config),
        config.refine,
        config.verify.inlier_distance,
        2.0 * config.hypotheses.distinct_rotation_deg,
        config.pipeline.threads,
    )

"""Stage 4, refine: a quick fitness ranks the hypotheses; the best few are refined locally.

A hypothesis is refined only while its quick fitness is at least ``prescore_keep`` times the
best quick fitness reached so far (before or after refinement): a rival that could make the
answer ambiguous is always refined, a hopeless one is not. The local method is chosen by
``pipeline.refine`` from :data:`REFINERS`: GICP (small_gicp), point-to-plane ICP (open3d) or
none; each runs the coarse-to-fine schedule ``refine_schedule + [refine_max_correspondence]``,
or only its last step from a start that is already close (quick fitness >= ``fine_start_prescore``:
the coarse steps then only repeat what the fine one does, ~1.6 ms a GICP on a KITTI pair).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import small_gicp

from relato_core.config import RelatoConfig
from relato_core.fitness import inlier_fitness, stride
from relato_core.geometry import transform_errors
from relato_core.stages.hypotheses import Hypothesis
from relato_core.stages.prepare import Cloud

__all__ = ['REFINERS', 'SCORE_POINTS', 'Gicp', 'PointToPlane', 'Refine', 'get_refine']

SCORE_POINTS = 6000  # at most this many source points (evenly strided) enter a score


class Gicp:
    """small_gicp GICP; the source side strided down to ``source_points`` (0: all)."""

    def __init__(
        self,
        schedule: list[float],
        iterations: int,
        source_points: int,
        neighbours: int,
        threads: int,
    ) -> None:
        self.schedule = schedule
        self.iterations = iterations
        self.source_points = source_points
        self.neighbours = neighbours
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

    def __init__(self, schedule: list[float], iterations: int) -> None:
        self.schedule = tuple(schedule)
        self.iterations = iterations

    def __call__(self, T: np.ndarray, src: Cloud, tgt: Cloud, fine: bool = False) -> np.ndarray:
        """``T`` refined by the schedule (``fine``: its last, finest step only)."""
        import open3d as o3d

        from relato_core.classical import refine_point_to_plane, to_o3d

        s = to_o3d(src.points, 0.0)
        t = to_o3d(tgt.points, 0.0)
        t.normals = o3d.utility.Vector3dVector(tgt.gicp.normals()[:, :3])
        schedule = self.schedule[-1:] if fine else self.schedule
        return refine_point_to_plane(s, t, T, schedule, self.iterations)


def _gicp(config: RelatoConfig) -> Gicp:
    p = config.pipeline
    return Gicp(
        _schedule(config),
        p.refine_max_iterations,
        p.refine_source_points,
        p.refine_neighbours,
        p.threads,
    )


def _point_to_plane(config: RelatoConfig) -> PointToPlane:
    return PointToPlane(_schedule(config), config.pipeline.refine_max_iterations)


def _none(config: RelatoConfig) -> None:
    return None


# pipeline.refine -> factory(config) of a local method f(T, src, tgt, fine=False) -> T (None: no
# refinement); ``fine``: the start is close, run the schedule's last step only
REFINERS: dict[str, Callable[[RelatoConfig], Any]] = {
    'gicp': _gicp,
    'point_to_plane': _point_to_plane,
    'none': _none,
}


class Refine:
    """Ranks, refines and scores hypotheses with one local method."""

    def __init__(
        self,
        local: Callable[[np.ndarray, Cloud, Cloud], np.ndarray] | None,
        prescore_distance: float,
        prescore_keep: float,
        min_prescore: float,
        max_hypotheses: int,
        inlier_distance: float,
        basin: tuple[float, float],
        threads: int,
        fine_start: float = float('inf'),
    ) -> None:
        self.local = local
        self.prescore_distance = prescore_distance
        self.prescore_keep = prescore_keep
        self.min_prescore = min_prescore
        self.max_hypotheses = max_hypotheses
        self.inlier_distance = inlier_distance
        self.basin = basin  # (degrees, metres): a start this close lands on the same solution
        self.threads = threads
        self.fine_start = fine_start  # a quick fitness from which the fine step alone refines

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
        make = getattr(self.local, 'source', None)
        if make is not None and src.usable:
            make(src, threads)

    def _score(self, pts: np.ndarray, tgt: Cloud, T: np.ndarray, d: float) -> tuple[float, float]:
        return inlier_fitness(pts, tgt.tree, T, d, self.threads)

    def _in_basin(self, start: np.ndarray, solution: np.ndarray) -> bool:
        re, te = transform_errors(start, solution)
        return bool(re < self.basin[0] and te < self.basin[1])


def _schedule(config: RelatoConfig) -> list[float]:
    p = config.pipeline
    return [*p.refine_schedule, p.refine_max_correspondence]


def get_refine(config: RelatoConfig) -> Refine:
    """The refine stage: the ``pipeline.refine`` method and its ranking settings."""
    p = config.pipeline
    return Refine(
        REFINERS[p.refine](config),
        p.prescore_distance,
        p.prescore_keep,
        p.min_prescore,
        p.max_hypotheses,
        p.inlier_distance,
        (2.0 * p.distinct_rotation_deg, _schedule(config)[0]),
        p.threads,
        p.fine_start_prescore,
    )

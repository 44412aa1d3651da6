"""Where is this scan in the map? Retrieval, any-yaw hypotheses, a quick check, refinement.

``Relocaliser(map).relocalise(scan)``:

1. **Retrieve**: the scan's Scan Context ring key (yaw-invariant) finds the
   ``map.retrieval_keys`` nearest keyframes; the Scan Context distance over sector shifts
   re-ranks them and gives each a yaw estimate.
2. **Hypotheses**: the best ``map.candidates`` keyframes, each with the network's first pass
   against the keyframe's stored prepared scan (any yaw, no guess needed): its estimates, their
   180-degree flip, its next-best candidates and the Scan Context yaw, put into the map frame.
3. **Quick check** of every distinct hypothesis, before any refinement: a low-resolution GICP
   (a few hundred query points against the map on a 1 m grid), then the share of the scan's
   structure (its points 0.3-2.5 m over the ground: a road fits any road) within twice
   ``map.inlier_distance`` of the map. The loose tolerance makes it an upper bound of what
   refinement can reach, so it orders the hypotheses and tells which are worth refining.
4. **Refine and verify**, best quick check first: GICP against the full map, then the share of
   the structure within ``map.inlier_distance``, its RMSE, the refinement's degeneracy. Only
   what could change the decision is refined: while none verified, the hypotheses whose quick
   check reaches ``map.min_fitness``; once one has, the distinct ones whose quick check comes
   within ``map.ambiguity_margin`` (and a slack) of its fitness, its possible rivals. At most
   ``map.max_refinements``: a decision that needs more is refused as *undecided*.
5. **Decide**: the best verified answer, unless a distinct answer (another place or heading,
   ``map.distinct_*``) fits within ``map.ambiguity_margin`` of it (a symmetric corridor, a
   repeated street: refused, with both places named). Nothing verified: ``map.extra_candidates``
   more keyframes go through 2-4, then it is refused (a scan from outside the map). A refusal
   says why; it never returns a pose it could not verify.

``hint`` (RViz's 2D pose estimate, a previous pose): keyframes near it are tried first, and the
hint is one more hypothesis; the answer is verified as any other.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import small_gicp

from relato_core.config import RelatoConfig
from relato_core.covariance import covariance_from_hessian, degeneracy, from_small_gicp
from relato_core.fitness import inlier_fitness, stride
from relato_core.geometry import rot_z, transform_errors
from relato_core.geometry.ground import ground_plane
from relato_core.geometry.voxel import voxel_means
from relato_core.localisation.descriptor import context_distance, ring_key, scan_context
from relato_core.localisation.mapfile import MapData
from relato_core.registrar import Registrar
from relato_core.stages import ensure_points

__all__ = ['Answer', 'Relocalisation', 'Relocaliser']

_REFINE_STEPS = (1.0, 0.6)  # m; GICP against the map, coarse to fine correspondence distances
_SCORE_POINTS = 4000  # structure points that score an answer
_BAND = (0.3, 2.5)  # m over the ground: the structure that scores an answer
_REFINE_POINTS = 1500  # query points (evenly strided) refined against the map
_MAX_DEGENERACY = 1e-3  # weakest / strongest direction of the map refinement below: refused
# the quick check: a low-resolution alignment and a loose score, before any refinement
_PASSES = 1  # the network's passes per keyframe (more only refine what the quick check aligns)
_QUICK_VOXEL = 1.0  # m; the map's coarse grid it aligns against
_QUICK_POINTS = 300  # query points (evenly strided) it aligns
_QUICK_STEPS = (2.0, 1.0)  # m; its correspondence distances
_QUICK_ITERATIONS = 6  # GICP iterations per step
_QUICK_SCORE_POINTS = 500  # structure points it scores (within 2 * map.inlier_distance)
_RIVAL_SLACK = 0.1  # what refining may add to a quick check: rivals below bar - slack are left
_NEAR_RADIUS = 10.0  # m; keyframes this near the best answer (in x, y) are asked too ...
_NEAR_KEYFRAMES = 4  # ... at most this many, the nearest first, ...
_NEAR_ROUNDS = 2  # ... again while that moves the best answer
_ALIKE_KEYFRAMES = 3  # and the map's keyframes most like the answer's, away from it
_START_SAME = (0.5, 3.0)  # m, deg: hypotheses that start this close are quick-checked once
_SAME = (0.3, 1.0)  # m, deg: answers this close are one


@dataclass
class Answer:
    """One candidate's refined pose in the map and how well it fits."""

    keyframe: int
    transform: np.ndarray  # (4, 4) map <- sensor
    fitness: float  # share of the scan's structure on the map
    rmse: float
    degeneracy: float
    hessian: np.ndarray | None = None
    reason: str = ''  # why it does not verify ('' when it does)
    support: set[int] = field(default_factory=set)  # keyframes whose registration found it
    start: np.ndarray | None = None  # the hypothesis it started from
    quick_transform: np.ndarray | None = None  # where the quick check took it
    quick: float = 0.0  # the quick check's loose score
    refined: bool = False  # refined against the full map (else: quick-checked only)

    @property
    def verified(self) -> bool:
        return not self.reason


@dataclass
class Relocalisation:
    """The answer for one scan.

    Attributes:
        success: whether ``transform`` is verified and unambiguous.
        transform: ``(4, 4)`` map <- sensor (the best answer, or identity when there is none).
        covariance: ``(6, 6)`` x, y, z, roll, pitch, yaw (sensor frame).
        message: ``'ok'`` or why it was refused.
        fitness: the best answer's share of structure on the map.
        candidates: keyframes registered against.
        keyframe: the keyframe of the best answer (-1: none).
        ms: milliseconds, ``total`` and per step.
        answers: every refined answer, best first.
    """

    success: bool
    transform: np.ndarray
    covariance: np.ndarray
    message: str
    fitness: float = 0.0
    candidates: int = 0
    keyframe: int = -1
    ms: dict[str, float] = field(default_factory=dict)
    answers: list[Answer] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (``transform`` a 4x4 nested list, ``ms`` the total)."""
        return {
            'success': bool(self.success),
            'transform': np.asarray(self.transform).tolist(),
            'covariance': np.asarray(self.covariance).tolist(),
            'message': self.message,
            'fitness': float(self.fitness),
            'candidates': int(self.candidates),
            'keyframe': int(self.keyframe),
            'ms': float(self.ms.get('total', 0.0)),
            'timings': {k: float(v) for k, v in self.ms.items()},
        }


class Relocaliser:
    """Relocalises scans in one map.

    Args:
        data: the map (:func:`~relato_core.localisation.mapfile.load_map`).
        config: run-time settings (default: the map's own); its ``preprocess`` section is
            always the map's (the keyframes were prepared with it).
        network: a :class:`~relato_core.registrar.Network` to share (the node's).
    """

    def __init__(
        self, data: MapData, config: RelatoConfig | None = None, network: Any = None
    ) -> None:
        stored = RelatoConfig.from_dict(_runtime_sections(data.config))
        base = config or stored
        self.config = base.replace('preprocess', **stored.to_dict()['preprocess'])
        # the map verifies: the pair's classical fallback and its alias search would only cost
        # time (only the pair's hypotheses are used; distinct places are compared in the map)
        self.config = self.config.replace('pipeline', fallback='none', parallel_prepare=False)
        self.config = self.config.replace('verify', ambiguity=False)
        self.data = data
        self.registrar = Registrar(self.config, network=network)
        self._keys = ring_key(data.kf_context)
        self._targets: list[np.ndarray | None] = [None] * len(data)
        self._map: tuple[Any, Any] | None = None
        self._low: tuple[Any, Any] | None = None  # the quick check's map
        self._query: tuple[Any, Any] | None = None  # the last query's refinement cloud
        self._lock = threading.Lock()

    def warm_up(self, keyframes: bool = False) -> None:
        """Loads the network and builds the map's refinement target now (else on first use);
        with ``keyframes``, also encodes every keyframe (~35 ms each; else on first use)."""
        self.registrar.warm_up(helper=False)
        self._map_target()
        self._coarse_map()
        if keyframes and self.registrar.abilities.can_encode:
            for kf in range(len(self.data)):
                self.registrar.coarse.encode(self.registrar.prepare(self._target(kf)))

    def retrieve(self, points: np.ndarray) -> list[tuple[int, np.ndarray | None]]:
        """The keyframes Scan Context ranks first for a scan, each with its yaw guess
        ``T_keyframe_sensor`` (retrieval alone: the peers' and the node's hint use it)."""
        pts = ensure_points(points)
        with self._lock:
            return self._retrieve(pts, self.registrar.prepare(pts), None)

    def relocalise(self, points: np.ndarray, hint: np.ndarray | None = None) -> Relocalisation:
        """The pose of one scan ``(N, 3+)`` (sensor frame) in the map.

        Args:
            points: the scan.
            hint: optional ``(4, 4)`` map <- sensor guess (tried first, verified as any).

        Raises:
            DataError: not an ``(N, 3+)`` array, or a hint that is not a finite ``(4, 4)``.
        """
        start = time.perf_counter()
        ms: dict[str, float] = {}
        pts = ensure_points(points)
        hint = _checked_hint(hint)
        with self._lock:
            tic = time.perf_counter()
            query = self.registrar.prepare(pts)
            if len(query.points) < self.registrar.min_points:
                return _refused(f'too few points ({len(query.points)})', ms, start)
            structure = self._structure(query.points)
            order = self._retrieve(pts, query, hint)
            ms['retrieve'] = (time.perf_counter() - tic) * 1e3
            answers, tried, undecided = self._answers(pts, query, structure, order, hint, ms)
            if undecided:
                answers.sort(key=lambda a: (-a.fitness, a.rmse))
                return _refused(undecided, ms, start, answers, tried)
            return self._decide(answers, tried, ms, start)

    # -- steps ---------------------------------------------------------------------------------

    def _retrieve(
        self, pts: np.ndarray, query: Any, hint: np.ndarray | None
    ) -> list[tuple[int, np.ndarray | None]]:
        """Keyframes to register against, best first, each with a guess ``T_kf_sensor``."""
        m = self.config.map
        ctx = scan_context(query.points)
        key = ring_key(ctx)
        n = min(m.retrieval_keys, len(self._keys))
        near = np.argsort(np.linalg.norm(self._keys - key, axis=1), kind='stable')[:n]
        dist, yaw = context_distance(ctx, self.data.kf_context[near])
        ranked = [(int(near[i]), rot_z(float(yaw[i]))) for i in np.argsort(dist, kind='stable')]
        if hint is None:
            return ranked
        poses = self.data.kf_poses
        gap = np.linalg.norm(poses[:, :2, 3] - hint[:2, 3], axis=1)  # a 2-D pose estimate
        close = [int(k) for k in np.argsort(gap)[: m.candidates]
                 if gap[k] <= m.max_initialpose_distance]  # fmt: skip
        first = [(k, np.linalg.inv(poses[k]) @ hint) for k in close]
        return first + [(k, g) for k, g in ranked if k not in close]

    def _answers(
        self,
        pts: np.ndarray,
        query: Any,
        structure: np.ndarray,
        order: list[tuple[int, np.ndarray | None]],
        hint: np.ndarray | None,
        ms: dict[str, float],
    ) -> tuple[list[Answer], int, str]:
        """The refined answers and the keyframes registered against, in two rounds: the first
        ``map.candidates`` keyframes, then, when nothing verified, ``map.extra_candidates``
        more. ``str``: why it is refused before any answer was compared ('' if not)."""
        m = self.config.map
        pool: list[Answer] = []
        if hint is not None:
            self._add(pool, -1, hint, query, structure, ms)
        src = self.registrar.prepare(pts)
        rounds = ((0, m.candidates), (m.candidates, m.candidates + m.extra_candidates))
        tried, undecided = 0, ''
        for first, limit in rounds:
            for kf, guess in order[first:limit]:
                tic = time.perf_counter()
                coarse = self._coarse(src, kf, _PASSES)
                ms['register'] = ms.get('register', 0.0) + (time.perf_counter() - tic) * 1e3
                for h in self.registrar.hypotheses(coarse, guess):
                    self._add(pool, kf, self.data.kf_poses[kf] @ h.init, query, structure, ms)
            tried = min(limit, len(order))
            tic = time.perf_counter()
            undecided = self._settle(pool, query, structure)
            ms['refine'] = ms.get('refine', 0.0) + (time.perf_counter() - tic) * 1e3
            if undecided or any(a.verified for a in pool) or tried >= len(order):
                break
        if not undecided:
            done = {kf for kf, _ in order[:tried]}
            undecided = self._around_best(pool, src, done, query, structure, ms)
        refined = [a for a in pool if a.refined]
        if not refined and not undecided:
            top = max((a.quick for a in pool), default=0.0)
            undecided = (f'not in the map: none of {len(pool)} hypotheses passed the quick check '
                         f'(best {top:.2f} < {m.min_fitness:.2f})')  # fmt: skip
        return refined, tried, undecided

    def _around_best(
        self,
        pool: list[Answer],
        src: Any,
        done: set[int],
        query: Any,
        structure: np.ndarray,
        ms: dict[str, float],
    ) -> str:
        """The keyframes around the best verified answer have their say: the nearest
        ``_NEAR_KEYFRAMES`` within ``_NEAR_RADIUS`` (horizontally: over and under it too) not
        registered yet, each with the network and the answer as a guess. Where the map repeats
        (a corridor, the floors of a building, a street) retrieval may have led to a copy of
        the place next to the true one; the true place's own keyframes then find it, and it
        fits better. And the keyframes elsewhere that look most like the answer's
        (:meth:`_alike`): where the map has a copy of the place, the scan fits there too.
        Until the best answer stays the best (``_NEAR_ROUNDS``).
        Returns why it is undecided ('' if not)."""
        poses = self.data.kf_poses
        for _ in range(_NEAR_ROUNDS):
            best = _best_verified(pool)
            if best is None:
                return ''
            # horizontally: the floors of a building repeat one over the other
            gap = np.linalg.norm(poses[:, :2, 3] - best.transform[:2, 3], axis=1)
            near = [int(k) for k in np.argsort(gap, kind='stable')
                    if gap[k] <= _NEAR_RADIUS and int(k) not in done]  # fmt: skip
            near = near[:_NEAR_KEYFRAMES] + self._alike(int(np.argmin(gap)), done)
            if not near:
                return ''
            for kf in near:
                done.add(kf)
                tic = time.perf_counter()
                coarse = self._coarse(src, kf, _PASSES)
                ms['register'] = ms.get('register', 0.0) + (time.perf_counter() - tic) * 1e3
                guess = np.linalg.inv(poses[kf]) @ best.transform
                for h in self.registrar.hypotheses(coarse, guess):
                    self._add(pool, kf, poses[kf] @ h.init, query, structure, ms)
            tic = time.perf_counter()
            undecided = self._settle(pool, query, structure)
            ms['refine'] = ms.get('refine', 0.0) + (time.perf_counter() - tic) * 1e3
            if undecided or _best_verified(pool) is best:
                return undecided
        return ''

    def _alike(self, kf: int, done: set[int]) -> list[int]:
        """The ``_ALIKE_KEYFRAMES`` keyframes farther than ``_NEAR_RADIUS`` from ``kf`` that
        look most like it (Scan Context, at any yaw), not registered yet: the map's copies of
        the answer's place (a symmetric building's mirror image, a repeated street), where the
        scan may fit as well: asked, so that such a rival is found, not missed."""
        m = self.config.map
        poses = self.data.kf_poses
        n = min(m.retrieval_keys, len(self._keys))
        near = np.argsort(np.linalg.norm(self._keys - self._keys[kf], axis=1), kind='stable')[:n]
        far = near[np.linalg.norm(poses[near, :2, 3] - poses[kf, :2, 3], axis=1) > _NEAR_RADIUS]
        if len(far) == 0:
            return []
        dist, _ = context_distance(self.data.kf_context[kf], self.data.kf_context[far])
        ranked = [int(far[i]) for i in np.argsort(dist, kind='stable')]
        return [k for k in ranked if k not in done][:_ALIKE_KEYFRAMES]

    def _coarse(self, src: Any, kf: int, passes: int | None) -> Any:
        """The coarse stage's estimate (the network: ``passes`` of it) of the query in ``kf``."""
        tgt = self.registrar.prepare(self._target(kf))
        return self.registrar.coarse(src, tgt, passes=passes)

    def _add(
        self,
        pool: list[Answer],
        kf: int,
        T: np.ndarray,
        query: Any,
        structure: np.ndarray,
        ms: dict[str, float],
    ) -> None:
        """One hypothesis ``T`` (map <- sensor) into the pool: quick-checked, unless a pooled
        answer started there or reached the same pose (then ``kf`` supports that one)."""
        for a in pool:
            if _same(T, a.start, *_START_SAME) or _same(T, a.quick_transform, *_SAME):
                a.support.add(kf)
                return
        tic = time.perf_counter()
        quick_T, quick = self._quick(T, query, structure)
        ms['quick'] = ms.get('quick', 0.0) + (time.perf_counter() - tic) * 1e3
        for a in pool:
            if _same(quick_T, a.quick_transform, *_SAME):
                a.support.add(kf)
                return
        pool.append(Answer(kf, quick_T, 0.0, float('inf'), 0.0, None, 'not refined', {kf},
                           start=T, quick_transform=quick_T, quick=quick))  # fmt: skip

    def _quick(self, T: np.ndarray, query: Any, structure: np.ndarray) -> tuple[np.ndarray, float]:
        """The cheap low-resolution check: ``T`` aligned with ``_QUICK_POINTS`` of the query
        against the map's ``_QUICK_VOXEL`` grid, then the share of the query's structure within
        ``2 * map.inlier_distance`` of the map (a loose bound of what refining could reach)."""
        cloud, tree = self._coarse_map()
        source = self._source(query, quick=True)
        if source is None:
            return T, 0.0
        for dist in _QUICK_STEPS:
            res = small_gicp.align(cloud, source, tree, T, 'GICP',
                                   max_correspondence_distance=dist,
                                   max_iterations=_QUICK_ITERATIONS)  # fmt: skip
            T = np.asarray(res.T_target_source)
        fine = self._map_target()[1]
        probe = stride(structure, _QUICK_SCORE_POINTS)
        fit, _ = inlier_fitness(probe, fine, T, 2.0 * self.config.map.inlier_distance)
        return T, fit

    def _settle(self, pool: list[Answer], query: Any, structure: np.ndarray) -> str:
        """Refines the pooled answers, best quick check first, while one could still change
        the decision: while none verified, those whose quick check reaches ``min_fitness -
        _QUICK_SLACK``; once one has, the distinct ones whose quick check reaches within
        ``ambiguity_margin + _QUICK_SLACK`` of it (a rival). The quick check's loose tolerance
        bounds what refining reaches, so the others are left. Returns why it is undecided
        ('' when it is not): ``map.max_refinements`` spent with answers still to refine."""
        m = self.config.map
        refined = sum(a.refined for a in pool)
        for a in sorted(pool, key=lambda a: -a.quick):
            if a.refined:
                continue
            best = _best_verified(pool)
            bar = m.min_fitness
            if best is not None:
                if _same(a.quick_transform, best.transform, *_distinct(m)):
                    continue  # the same place: it cannot rival the best
                bar = best.fitness - m.ambiguity_margin - _RIVAL_SLACK
            if a.quick < bar:
                break
            if refined >= m.max_refinements:
                return (f'undecided: {m.max_refinements} answers refined and more fit '
                        f'(quick check {a.quick:.2f})')  # fmt: skip
            self._refine(a, query, structure)
            refined += 1
        return ''

    def _decide(
        self, answers: list[Answer], tried: int, ms: dict[str, float], start: float
    ) -> Relocalisation:
        m = self.config.map
        answers.sort(key=lambda a: (-a.fitness, a.rmse))
        best = answers[0] if answers else None
        if best is None or not best.verified:
            why = best.reason if best is not None else 'no hypothesis passed the quick check'
            return _refused(f'not in the map: the best answer {why}', ms, start, answers, tried)
        for rival in answers[1:]:
            if rival.fitness < best.fitness - m.ambiguity_margin:
                break
            rot, trans = transform_errors(rival.transform, best.transform)
            if trans > m.distinct_translation or rot > m.distinct_rotation_deg:
                p, q = best.transform[:3, 3], rival.transform[:3, 3]
                return _refused(
                    f'ambiguous: ({p[0]:.1f}, {p[1]:.1f}) fits {best.fitness:.2f} and '
                    f'({q[0]:.1f}, {q[1]:.1f}) {trans:.1f} m / {rot:.0f} deg away fits '
                    f'{rival.fitness:.2f}',
                    ms,
                    start,
                    answers,
                    tried,
                )
        ms['total'] = (time.perf_counter() - start) * 1e3
        s2 = best.rmse**2 * self.config.verify.covariance_scale
        cov = covariance_from_hessian(best.hessian, s2) if best.hessian is not None else None
        return Relocalisation(
            True,
            best.transform.copy(),
            cov if cov is not None else np.eye(6),
            'ok',
            best.fitness,
            tried,
            best.keyframe,
            ms,
            answers,
        )

    def _refined(self, kf: int, T: np.ndarray, query: Any, structure: np.ndarray) -> Answer:
        """``T`` (map <- sensor) refined against the map and scored."""
        answer = Answer(kf, T, 0.0, float('inf'), 0.0, None, '', {kf}, start=T, quick_transform=T)
        self._refine(answer, query, structure)
        return answer

    def _refine(self, answer: Answer, query: Any, structure: np.ndarray) -> None:
        """``answer`` refined with GICP against the merged map from its quick-checked pose,
        scored and verified (in place)."""
        m = self.config.map
        cloud, tree = self._map_target()
        source = self._source(query)
        answer.refined = True
        if source is None:
            answer.reason = 'has too few points to refine'
            return
        T, res = answer.quick_transform, None
        for dist in _REFINE_STEPS:
            res = small_gicp.align(
                cloud, source, tree, T, 'GICP', max_correspondence_distance=dist, max_iterations=20
            )
            T = np.asarray(res.T_target_source)
        H = from_small_gicp(res.H)
        ratio = degeneracy(H, query.length)[0]
        fit, rmse = inlier_fitness(structure, tree, T, m.inlier_distance)
        reason = ''
        if fit < m.min_fitness:
            reason = f'fits the map too little ({fit:.2f} < {m.min_fitness:.2f})'
        elif rmse > m.max_inlier_rmse:
            reason = f'fits the map loosely (RMSE {rmse:.2f} > {m.max_inlier_rmse:.2f} m)'
        elif ratio < _MAX_DEGENERACY:
            reason = f'is degenerate along the map ({ratio:.1e})'
        answer.transform, answer.fitness, answer.rmse = T, fit, rmse
        answer.degeneracy, answer.hessian, answer.reason = ratio, H, reason

    # -- cached parts --------------------------------------------------------------------------

    def _structure(self, points: np.ndarray) -> np.ndarray:
        """The query's refiner points that score an answer: those between ``_BAND`` metres over
        the ground under the sensor, which any spinning sensor mounted on a vehicle sees as the
        map's sensor did (another sensor's wider field of view sees treetops and upper floors
        that the map may lack; the ground fits any road). All points off the ground where the
        band holds too few, all points where no ground is found."""
        plane = ground_plane(points, np.random.default_rng(0))
        if plane is None:
            return stride(points, _SCORE_POINTS)
        a, b, c = plane
        height = points[:, 2] - (a * points[:, 0] + b * points[:, 1] + c)
        band = (height >= _BAND[0]) & (height <= _BAND[1])
        if np.count_nonzero(band) < 100:
            band = height >= _BAND[0]
        keep = points[band] if np.count_nonzero(band) >= 100 else points
        return stride(keep, _SCORE_POINTS)

    def _source(self, query: Any, quick: bool = False) -> Any:
        """The query's small_gicp cloud for the map refinement (at most ``_REFINE_POINTS``) or
        the quick check (``_QUICK_POINTS``), with their covariances (``None``: too few)."""
        if self._query is None or self._query[0] is not query:
            self._query = (query, {})
        clouds = self._query[1]
        if quick not in clouds:
            n = _QUICK_POINTS if quick else _REFINE_POINTS
            pts = np.ascontiguousarray(stride(query.points, n))
            source = None
            if len(pts) > self.config.refine.neighbours:
                source = small_gicp.PointCloud(pts)
                tree = small_gicp.KdTree(source)
                small_gicp.estimate_covariances(source, tree, self.config.refine.neighbours)
            clouds[quick] = source
        return clouds[quick]

    def _target(self, kf: int) -> np.ndarray:
        """Keyframe ``kf``'s array for the registrar; its prepared cloud is adopted into the
        registrar's cache (and encoded there once) so that it is never prepared again."""
        key = self._targets[kf]
        if key is not None and self.registrar.prepare.cached(key):
            return key
        prepared = self.data.kf_prepared[kf]
        key = np.ascontiguousarray(prepared.refine_points, np.float64)
        pts = key
        length = float(np.sqrt(np.mean(np.einsum('ij,ij->i', pts, pts)))) if len(pts) else 1.0
        payload = {
            'points': key,
            'net_points': prepared.net_points,
            'num_valid': prepared.num_valid,
            'length': length or 1.0,
            'prepared': prepared,
        }
        prepare = self.registrar.prepare
        prepare.capacity = max(prepare.capacity, len(self.data) + 4)
        if self.registrar.abilities.needs_network:
            net = self.registrar.network()
            net.cache_size = max(net.cache_size, len(self.data) + 8)
        prepare.adopt(key, payload)
        self._targets[kf] = key
        return key

    def _map_target(self) -> tuple[Any, Any]:
        if self._map is None:
            pts = np.ascontiguousarray(self.data.map_points, np.float64)
            cloud = small_gicp.PointCloud(pts)
            tree = small_gicp.KdTree(cloud)
            small_gicp.estimate_covariances(cloud, tree, self.config.refine.neighbours)
            self._map = (cloud, tree)
        return self._map

    def _coarse_map(self) -> tuple[Any, Any]:
        """The map on the quick check's ``_QUICK_VOXEL`` grid (cloud with covariances, tree)."""
        if self._low is None:
            pts = voxel_means(np.asarray(self.data.map_points, np.float64), _QUICK_VOXEL)
            cloud = small_gicp.PointCloud(np.ascontiguousarray(pts))
            tree = small_gicp.KdTree(cloud)
            small_gicp.estimate_covariances(cloud, tree, self.config.refine.neighbours)
            self._low = (cloud, tree)
        return self._low


def _same(T: np.ndarray, U: np.ndarray, translation: float, rotation_deg: float) -> bool:
    rot, trans = transform_errors(T, U)
    return bool(trans <= translation and rot <= rotation_deg)


def _best_verified(pool: list[Answer]) -> Answer | None:
    verified = [a for a in pool if a.refined and a.verified]
    return max(verified, key=lambda a: (a.fitness, -a.rmse)) if verified else None


def _distinct(m: Any) -> tuple[float, float]:
    """``(m, deg)``: answers closer than the map section's ``distinct_*`` are one place."""
    return m.distinct_translation, m.distinct_rotation_deg


def _checked_hint(hint: np.ndarray | None) -> np.ndarray | None:
    from relato_core.errors import DataError

    if hint is None:
        return None
    T = np.asarray(hint, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise DataError(f'a hint must be a finite (4, 4) matrix, got shape {T.shape}')
    return T


def _refused(
    message: str,
    ms: dict[str, float],
    start: float,
    answers: list[Answer] | None = None,
    tried: int = 0,
) -> Relocalisation:
    ms['total'] = (time.perf_counter() - start) * 1e3
    answers = answers or []
    best = answers[0] if answers else None
    return Relocalisation(
        False,
        best.transform.copy() if best is not None else np.eye(4),
        np.eye(6) * 1e6,
        message,
        best.fitness if best is not None else 0.0,
        tried,
        best.keyframe if best is not None else -1,
        ms,
        answers,
    )


def _runtime_sections(config: dict[str, Any]) -> dict[str, Any]:
    """The stored config's sections and fields this relato knows (a map of another relato may
    hold more, or fewer: the defaults fill in)."""
    known = RelatoConfig().to_dict()
    return {
        name: {k: v for k, v in values.items() if k in known[name]}
        for name, values in (config or {}).items()
        if name in known and isinstance(values, dict)
    }

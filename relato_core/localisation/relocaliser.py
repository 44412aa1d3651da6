"""Where is this scan in the map? Retrieval, any-yaw pair registration, refinement, verification.

``Relocaliser(map).relocalise(scan)``:

1. **Retrieve**: the scan's Scan Context ring key (yaw-invariant) finds the
   ``map.retrieval_keys`` nearest keyframes; the Scan Context distance over sector shifts
   re-ranks them and gives each a yaw estimate.
2. **Register**: the best ``map.candidates`` keyframes, each with relato's pair registration
   (:class:`~relato_core.registrar.Registrar`, any yaw, no guess needed; the Scan Context yaw
   is one more hypothesis) against the keyframe's stored prepared scan; its best two
   hypotheses are carried on.
3. **Refine** each answer with GICP against the merged map around it, and **verify** it: the
   share of the scan's structure (its points off the ground: a road fits any road) within
   ``map.inlier_distance`` of the map, their RMSE, and the refinement's degeneracy.
4. **Decide**: the best verified answer, unless a distinct answer (another place or heading,
   ``map.distinct_*``) fits within ``map.ambiguity_margin`` of it (a symmetric corridor, a
   repeated street: refused, with both places named). Nothing verified: the next
   ``map.extra_candidates`` keyframes are tried, then it is refused (a scan from outside the
   map). A refusal says why; it never returns a pose it could not verify.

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
from relato_core.localisation.descriptor import context_distance, ring_key, scan_context
from relato_core.localisation.mapfile import MapData
from relato_core.registrar import Registrar
from relato_core.stages import ensure_points

__all__ = ['Answer', 'Relocalisation', 'Relocaliser']

_REFINE_STEPS = (1.5, 0.6)  # m; GICP against the map, coarse to fine correspondence distances
_SCORE_POINTS = 4000  # structure points that score an answer
_BAND = (0.3, 2.5)  # m over the ground: the structure that scores an answer
_HYPOTHESES = 2  # best hypotheses of each pair registration carried on
_PAIR_MARGIN = 0.1  # a pair's next hypothesis is carried when it fits within this of the best
_REFINE_POINTS = 3000  # query points (evenly strided) refined against the map
_MAX_DEGENERACY = 1e-3  # weakest / strongest direction of the map refinement below: refused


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
        self._query: tuple[Any, Any] | None = None  # the last query's refinement cloud
        self._lock = threading.Lock()

    def warm_up(self, keyframes: bool = False) -> None:
        """Loads the network and builds the map's refinement target now (else on first use);
        with ``keyframes``, also encodes every keyframe (~35 ms each; else on first use)."""
        self.registrar.warm_up(helper=False)
        self._map_target()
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
            answers, tried = self._answers(pts, query, structure, order, hint, ms)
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
    ) -> tuple[list[Answer], int]:
        """Refined answers of the first candidates (and the extra ones when none verified)."""
        m = self.config.map
        answers: list[Answer] = []
        if hint is not None:
            answers.append(self._refined(-1, hint, query, structure))
        tried = 0
        for limit in (m.candidates, m.candidates + m.extra_candidates):
            for kf, guess in order[tried:limit]:
                tic = time.perf_counter()
                res = self.registrar.register(pts, self._target(kf), initial_guess=guess)
                ms['register'] = ms.get('register', 0.0) + (time.perf_counter() - tic) * 1e3
                tic = time.perf_counter()
                for T in _carried(res.hypotheses, self.config):
                    T_map = self.data.kf_poses[kf] @ T
                    known = [a for a in answers if _same(T_map, a.transform, 0.3, 1.0)]
                    if known:  # refined already: this keyframe supports it
                        known[0].support.add(kf)
                    else:
                        answers.append(self._refined(kf, T_map, query, structure))
                ms['refine'] = ms.get('refine', 0.0) + (time.perf_counter() - tic) * 1e3
                tried += 1
                if _settled(answers, tried, self.config):
                    return answers, tried
            if any(a.verified for a in answers) or tried >= len(order):
                break
        return answers, tried

    def _decide(
        self, answers: list[Answer], tried: int, ms: dict[str, float], start: float
    ) -> Relocalisation:
        m = self.config.map
        answers.sort(key=lambda a: (-a.fitness, a.rmse))
        best = answers[0] if answers else None
        if best is None or not best.verified:
            why = best.reason if best is not None else 'no candidate keyframe'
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
        m = self.config.map
        cloud, tree = self._map_target()
        source = self._source(query)
        if source is None:
            return Answer(kf, T, 0.0, float('inf'), 0.0, None, 'has too few points to refine')
        res = None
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
        return Answer(kf, T, fit, rmse, ratio, H, reason, {kf})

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

    def _source(self, query: Any) -> Any:
        """The query's small_gicp cloud for the map refinement: at most ``_REFINE_POINTS``,
        with their covariances (``None``: too few points)."""
        if self._query is not None and self._query[0] is query:
            return self._query[1]
        pts = np.ascontiguousarray(stride(query.points, _REFINE_POINTS))
        source = None
        if len(pts) > self.config.refine.neighbours:
            source = small_gicp.PointCloud(pts)
            tree = small_gicp.KdTree(source)
            small_gicp.estimate_covariances(source, tree, self.config.refine.neighbours)
        self._query = (query, source)
        return source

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


def _carried(hypotheses: list[tuple[np.ndarray, float, float]], config: RelatoConfig) -> list:
    """The pair's best hypothesis, and the next distinct one when it fits the keyframe nearly as
    well (``_PAIR_MARGIN``): a rival the map must decide between."""
    if not hypotheses:
        return []
    h = config.hypotheses
    best, fit = hypotheses[0][0], hypotheses[0][1]
    out = [best]
    for T, f, _rmse in hypotheses[1 : _HYPOTHESES + 2]:
        if f < fit - _PAIR_MARGIN:
            break
        if not _same(T, best, h.distinct_translation, h.distinct_rotation_deg):
            out.append(T)
            break
    return out


def _same(T: np.ndarray, U: np.ndarray, translation: float, rotation_deg: float) -> bool:
    rot, trans = transform_errors(T, U)
    return bool(trans <= translation and rot <= rotation_deg)


def _settled(answers: list[Answer], tried: int, config: RelatoConfig) -> bool:
    """Whether the registrations so far settle it: at least two candidates, the best answer
    verified and found from two keyframes, and no distinct answer within the margin."""
    m = config.map
    if tried < 2 or not answers:
        return False
    ranked = sorted(answers, key=lambda a: -a.fitness)
    best = ranked[0]
    if not best.verified:
        return False
    support = set().union(
        *(
            a.support
            for a in answers
            if a.verified
            and _same(a.transform, best.transform, m.distinct_translation, m.distinct_rotation_deg)
        )
    )
    rivals = [a for a in ranked[1:] if a.fitness >= best.fitness - m.ambiguity_margin
              and not _same(a.transform, best.transform, m.distinct_translation,
                            m.distinct_rotation_deg)]  # fmt: skip
    return len(support) >= 2 and not rivals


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

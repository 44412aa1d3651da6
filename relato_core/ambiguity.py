"""Whether a registration is unique: the score searched along the cloud's weakest directions.

Fitness is no evidence where the world repeats: in a corridor of identical doors the pose one
door along scores as well as the true one, and a hall symmetric under a half turn fits its
180-degree image. :func:`ambiguity` looks for such an alias of a pose ``T`` and says how
nearly it matches: it searches along the two weakest translation directions of the
point-to-plane Hessian at ``T`` (the corridor's axis), a half turn about the vertical (about
the overlap's centre and about the sensor) and any rivals the caller has (other refined
hypotheses), refines each candidate by point-to-plane ICP, and compares the two poses by their
*discriminating support*.

Discriminating support of a pose ``X`` against the other pose: the source points that are
inliers at ``X`` and that the step between the two poses moves off their own surface (the
displacement has a component along the target normal at ``X``: ``|n . d| >= cos(60 deg) |d|``,
and ``|d|`` at least the inlier distance). Points that slide along their surface under the step
(the floor, the ceiling and the long walls under a shift along a corridor; the ground and the
facades along a street) fit both poses alike and tell nothing; what tells the poses apart are
the door jambs, pillars, poles and corners. The ratio ``support(alias) / support(T)`` is near 1
for a true alias (only the edge of the overlap differs) and small where the world does not
repeat (a street shifted by metres leaves its poles and tree trunks in the air).

The cost is a few KD-tree searches of a few hundred points and at most five small ICP runs
(the target's KD-tree and normals exist already): a few milliseconds. The function works on
arrays (and a target made once by :func:`target_from_points`), so that a relocalisation
against a map can use it as the pipeline's verify stage does.

Example:
    >>> target = target_from_points(target_points)  # doctest: +SKIP
    >>> result = ambiguity(source_points, target, T, AmbiguitySettings())  # doctest: +SKIP
    >>> result.ratio, result.message()  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import small_gicp
from scipy.fft import irfft2, next_fast_len, rfft2

from relato_core.fitness import stride
from relato_core.geometry import apply_transform, rot_z, transform_errors

__all__ = [
    'Alias',
    'Ambiguity',
    'AmbiguitySettings',
    'AmbiguityTarget',
    'alias_covariance',
    'ambiguity',
    'support',
    'target_from_points',
]

_COS_OFF_SURFACE = 0.5  # a point moves off its surface: |n . d| >= this |d| (60 degrees)
_SUPPORT_POINTS = 1500  # source points that enter a support comparison
_ICP_POINTS = 400  # source points of a candidate's point-to-plane ICP
_PEAKS = 2  # plan-view peaks per search (shift, half turn) that are refined and compared
_CELL = 0.5  # m, the plan view's grid
_WALL_NZ = 0.7  # a surface whose normal has less vertical component is a wall (plan view)
_PLAN_RADIUS = 30.0  # m from the sensor: the walls that enter the plan view


@dataclass(frozen=True)
class AmbiguitySettings:
    """How far and how finely to look for an alias (the ``verify`` section's ``ambiguity_*``).

    Attributes:
        max_ratio: an alias with at least this share of the pose's discriminating support
            makes the pose ambiguous (> 1: never; the threshold of the curve in
            docs/verification.md).
        search_range: m; the line search spans +/- this along each weak direction.
        step: m; the line search's step (about the inlier distance: a surface is not missed).
        inlier_distance: m; a point this near a target point fits.
        min_separation: m; an alias nearer the pose than this (and within ``min_turn_deg``) is
            the pose itself.
        min_turn_deg: degrees; see ``min_separation``.
        half_turn: also look for the pose's half turn about the vertical.
        plan_keep: a plan-view peak whose wall overlap is below this share of the pose's own
            (and below ``max_ratio`` of it) is neither refined nor compared: a true alias
            overlaps nearly as much (0.84-1.0 measured on the aliased scenes; the grid is
            coarse and dilated, so the overlap over-rates a false one: streets 0.4-0.66). 0:
            every peak is compared (the benchmark's full ratios).
        all_walls: also search the shifts of every source point's walls (not only the
            inliers at the pose): a wrong pose's truth, whose walls are outliers there.
        threads: KD-tree and ICP threads.
    """

    max_ratio: float = 0.55
    search_range: float = 12.0
    step: float = 0.3
    inlier_distance: float = 0.3
    min_separation: float = 1.0
    min_turn_deg: float = 5.0
    half_turn: bool = True
    plan_keep: float = 0.6
    all_walls: bool = True
    threads: int = 1


@dataclass
class AmbiguityTarget:
    """The target side: its points, their unit normals, a small_gicp cloud (with the normals)
    and KD-tree over the same points."""

    points: np.ndarray
    normals: np.ndarray
    cloud: Any
    tree: Any
    _walls: np.ndarray | None = field(default=None, repr=False)

    @property
    def walls(self) -> np.ndarray:
        """``(K, 2)`` plan-view positions of the points whose normal is not vertical."""
        if self._walls is None:
            self._walls = self.points[np.abs(self.normals[:, 2]) < _WALL_NZ, :2]
        return self._walls


def target_from_points(
    points: np.ndarray, neighbours: int = 10, threads: int = 1
) -> AmbiguityTarget:
    """An :class:`AmbiguityTarget` of ``(M, 3+)`` points (normals from ``neighbours``)."""
    xyz = np.ascontiguousarray(np.asarray(points)[:, :3], np.float64)
    cloud = small_gicp.PointCloud(xyz)
    tree = small_gicp.KdTree(cloud, num_threads=threads)
    small_gicp.estimate_normals(cloud, tree, neighbours, num_threads=threads)
    return AmbiguityTarget(xyz, cloud.normals()[:, :3], cloud, tree)


@dataclass
class Alias:
    """A distinct pose that fits nearly as well.

    Attributes:
        transform: ``(4, 4)`` ``T_target_source`` of the alias.
        ratio: its discriminating support over the pose's (:func:`support`).
        kind: ``'shift'`` (along a weak direction), ``'half_turn'`` or ``'rival'``.
        label: a rival's label, or where a shift or half turn was found.
        translation: m between the alias and the pose.
        rotation_deg: degrees between them.
        support: the pose's own discriminating support against it (points).
    """

    transform: np.ndarray
    ratio: float
    kind: str
    label: str
    translation: float
    rotation_deg: float
    support: int = 0


@dataclass
class Ambiguity:
    """What :func:`ambiguity` found.

    Attributes:
        ratio: the largest alias ratio (0.0: no distinct alias fits at all).
        alias: the alias of that ratio (``None``: none).
        aliases: every distinct candidate compared, best first.
        ambiguous: ``ratio >= max_ratio``.
    """

    ratio: float = 0.0
    alias: Alias | None = None
    aliases: list[Alias] = field(default_factory=list)
    ambiguous: bool = False

    def keep(self, aliases: list[Alias], max_ratio: float) -> None:
        """Only ``aliases`` (best first) count: ``ratio``, ``alias`` and ``ambiguous`` anew."""
        self.aliases = sorted(aliases, key=lambda a: -a.ratio)
        self.alias = self.aliases[0] if self.aliases else None
        self.ratio = self.alias.ratio if self.alias else 0.0
        self.ambiguous = self.ratio >= max_ratio

    def message(self) -> str:
        """One line for a log or a result's message."""
        a = self.alias
        if a is None:
            return 'unique: no distinct alias fits'
        what = 'half turn' if a.kind == 'half_turn' else a.label
        head = 'aliased' if self.ambiguous else 'unique'
        return (
            f'{head}: a pose {a.translation:.1f} m, {a.rotation_deg:.0f} deg away ({what}) has '
            f'{a.ratio:.2f} of the discriminating support ({a.support} points)'
        )


def _nearest(
    target: AmbiguityTarget, moved: np.ndarray, threads: int
) -> tuple[np.ndarray, np.ndarray]:
    idx, sq = target.tree.batch_knn_search(np.ascontiguousarray(moved), 1, num_threads=threads)
    return idx[:, 0].astype(np.int64), sq[:, 0]


def support(
    source: np.ndarray,
    target: AmbiguityTarget,
    T: np.ndarray,
    P: np.ndarray,
    inlier_distance: float,
    threads: int = 1,
) -> tuple[int, int]:
    """The discriminating support of ``T`` and of ``P`` against each other (points).

    Args:
        source: ``(N, 3)`` source points.
        target: the target side.
        T: ``(4, 4)`` one pose, ``T_target_source``.
        P: ``(4, 4)`` the other.
        inlier_distance: m.
        threads: KD-tree threads.

    Returns:
        ``(at_T, at_P)``: how many points the step ``T -> P`` moves off their surface, counted
        among the inliers of each pose (with that pose's target normals).
    """
    a = apply_transform(source, T)
    b = apply_transform(source, P)
    d = b - a
    length = np.linalg.norm(d, axis=1)
    moves = length >= inlier_distance
    counts = []
    for moved in (a, b):
        idx, sq = _nearest(target, moved, threads)
        along = np.abs(np.einsum('ij,ij->i', target.normals[idx], d))
        counts.append(
            int(np.sum(moves & (sq <= inlier_distance**2) & (along >= _COS_OFF_SURFACE * length)))
        )
    return counts[0], counts[1]


def _raster(xy: np.ndarray, origin: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Occupancy ``(nx, ny)`` of ``xy`` on the grid of ``_CELL`` from ``origin``."""
    ij = np.floor((xy - origin) / _CELL).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
    grid = np.zeros(shape[0] * shape[1])
    grid[ij[ok, 0] * shape[1] + ij[ok, 1]] = 1.0
    return grid.reshape(shape)


def _dilated(grid: np.ndarray) -> np.ndarray:
    """``grid`` grown by one cell each way (a point near a cell's edge still meets it)."""
    out = grid.copy()
    out[1:] = np.maximum(out[1:], grid[:-1])
    out[:-1] = np.maximum(out[:-1], grid[1:])
    grown = out.copy()
    grown[:, 1:] = np.maximum(grown[:, 1:], out[:, :-1])
    grown[:, :-1] = np.maximum(grown[:, :-1], out[:, 1:])
    return grown


def _plan_peaks(
    walls: np.ndarray, target: AmbiguityTarget, s: AmbiguitySettings, exclude: float
) -> tuple[list[tuple[np.ndarray, float]], float]:
    """The best ``_PEAKS`` horizontal shifts of ``walls`` (``(K, 2)``, target frame) onto the
    target's walls within ``+/- search_range``: the plan-view correlation of the two
    occupancy grids (``_CELL``), local maxima farther than ``exclude`` from no shift.

    Returns:
        ``([(shift (2,), share of the walls' cells met)], that share at no shift)``, best
        first.
    """
    r = int(np.ceil(s.search_range / _CELL))
    lo = walls.min(axis=0) - (r + 2) * _CELL
    size = np.ceil((walls.max(axis=0) + (r + 2) * _CELL - lo) / _CELL)
    shape = tuple(next_fast_len(int(n), real=True) for n in size)
    inside = np.all((target.walls >= lo) & (target.walls < lo + np.array(shape) * _CELL), axis=1)
    grid = _dilated(_raster(target.walls[inside], lo, shape))
    mine = _raster(walls, lo, shape)
    total = max(mine.sum(), 1.0)
    corr = irfft2(np.conj(rfft2(mine)) * rfft2(grid), s=shape) / total
    k = np.r_[0 : r + 1, -r:0]  # shifts -r..r cells, in FFT order
    corr = corr[np.ix_(k % shape[0], k % shape[1])]
    peak = np.ones(corr.shape, bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx or dy:
                peak &= corr >= np.roll(np.roll(corr, dx, 0), dy, 1)
    kx, ky = np.meshgrid(k, k, indexing='ij')
    shift = np.stack([kx, ky], axis=-1) * _CELL
    peak &= np.linalg.norm(shift, axis=-1) >= exclude
    order = np.argsort(-np.where(peak, corr, -1.0), axis=None)[:_PEAKS]
    out = [(shift.reshape(-1, 2)[i], float(corr.ravel()[i])) for i in order if peak.ravel()[i]]
    return out, float(corr[0, 0])


def _plan_starts(
    pts: np.ndarray,
    normals: np.ndarray,
    target: AmbiguityTarget,
    T: np.ndarray,
    s: AmbiguitySettings,
    every: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[tuple[str, str, np.ndarray]]:
    """Starts of the aliases in the plan view: the best horizontal shifts of the pose (a
    corridor's doors) and of its half turn about the vertical through the walls' centre (a
    symmetric hall; a half turn about any other vertical axis is that turn and a shift, so
    the centres within ``search_range / 2`` of the walls' are searched). ``every``: all
    source points and their own normals, whose plan view's shifts are searched too (the truth
    of a wrong ``T``: its walls are outliers at ``T``)."""
    walls = _plan_walls(pts, normals, T)
    if len(walls) < 10:
        return []
    out: list[tuple[str, str, np.ndarray]] = []
    peaks, own = _plan_peaks(walls, target, s, s.min_separation)
    keep = min(s.plan_keep, s.max_ratio) * own
    if every is not None and len(every[0]) >= 10:
        # the walls of every source point, inliers at T or not: a wrong T leaves out exactly
        # the walls that fit the truth, so the inliers' plan view misses it
        more, mine = _plan_peaks(_plan_walls(*every, T), target, s, s.min_separation)
        peaks += [(v, overlap * own / max(mine, 1e-9)) for v, overlap in more]
    for v, overlap in peaks:
        if overlap < keep:
            continue
        P = T.copy()
        P[:2, 3] += v
        out.append(('shift', 'shifted', P))
    if s.half_turn:  # about the walls' centre: a symmetric hall's, where the scan sees it
        c = walls.mean(axis=0)
        turn = rot_z(np.pi)
        turn[:2, 3] = 2.0 * c  # x -> 2 c - x
        turned = 2.0 * c - walls
        for v, overlap in _plan_peaks(turned, target, s, 0.0)[0]:
            if overlap < keep:
                continue
            P = turn @ T
            P[:2, 3] += v
            out.append(('half_turn', 'half turn', P))
    return out


def _plan_walls(pts: np.ndarray, normals: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``(K, 2)`` plan-view positions at ``T`` of the points of ``pts`` whose normal is not
    vertical, within ``_PLAN_RADIUS`` of the sensor."""
    moved = apply_transform(pts, T)
    near = np.linalg.norm(moved[:, :2] - T[:2, 3], axis=1) <= _PLAN_RADIUS
    return moved[(np.abs(normals[:, 2]) < _WALL_NZ) & near, :2]


def _source_normals(src: np.ndarray, threads: int) -> np.ndarray:
    """Unit normals of the ``(N, 3)`` source points in their own frame (10 neighbours)."""
    cloud = small_gicp.PointCloud(src)
    tree = small_gicp.KdTree(cloud, num_threads=threads)
    small_gicp.estimate_normals(cloud, tree, 10, num_threads=threads)
    return np.asarray(cloud.normals())[:, :3]


def _icp(
    source: np.ndarray,
    target: AmbiguityTarget,
    start: np.ndarray,
    s: AmbiguitySettings,
    schedule: tuple[float, ...],
) -> np.ndarray:
    """``start`` refined by point-to-plane ICP over ``schedule`` (correspondence distances)."""
    cloud = small_gicp.PointCloud(np.ascontiguousarray(stride(source, _ICP_POINTS)))
    T = start
    for dist in schedule:
        res = small_gicp.align(
            target.cloud, cloud, target.tree, T, 'PLANE_ICP',
            max_correspondence_distance=dist, num_threads=s.threads, max_iterations=10,
        )  # fmt: skip
        T = np.asarray(res.T_target_source)
    return T


def ambiguity(
    source: np.ndarray,
    target: AmbiguityTarget,
    T: np.ndarray,
    settings: AmbiguitySettings,
    rivals: Sequence[tuple[str, np.ndarray]] = (),
) -> Ambiguity:
    """How nearly the best distinct alias of ``T`` matches it (see the module's docstring).

    Args:
        source: ``(N, 3)`` source points (the refiner's grid).
        target: the target side (:func:`target_from_points`, or the pipeline's prepared target).
        T: ``(4, 4)`` the pose, ``T_target_source``.
        settings: the search.
        rivals: ``(label, transform)`` other (already refined) answers to compare too.

    Returns:
        The :class:`Ambiguity` (``ratio`` 0 and no alias when nothing distinct fits).
    """
    s = settings
    T = np.asarray(T, np.float64)
    src = np.ascontiguousarray(stride(np.asarray(source, np.float64)[:, :3], _SUPPORT_POINTS))
    idx, sq = _nearest(target, apply_transform(src, T), s.threads)
    inl = sq <= s.inlier_distance**2
    if inl.sum() < 10:
        return Ambiguity()
    pts, normals = src[inl], target.normals[idx[inl]]
    every = (src, _source_normals(src, s.threads) @ T[:3, :3].T) if s.all_walls else None
    starts = _plan_starts(pts, normals, target, T, s, every)
    candidates = [(kind, label, _icp(src, target, P, s, (1.0,))) for kind, label, P in starts]
    candidates += [('rival', label, np.asarray(P, np.float64)) for label, P in rivals]
    return _compare(src, target, T, candidates, s)


def _compare(
    src: np.ndarray,
    target: AmbiguityTarget,
    T: np.ndarray,
    candidates: list[tuple[str, str, np.ndarray]],
    s: AmbiguitySettings,
) -> Ambiguity:
    """The :class:`Ambiguity` of ``T`` among refined candidates (the distinct ones)."""
    aliases = []
    for kind, label, P in candidates:
        re, te = transform_errors(P, T)
        if not np.all(np.isfinite(P)) or (te < s.min_separation and re < s.min_turn_deg):
            continue
        at_T, at_P = support(src, target, T, P, s.inlier_distance, s.threads)
        ratio = (at_P + 1) / (at_T + 1)  # no evidence either way (a tube along itself): 1
        aliases.append(Alias(P, float(ratio), kind, label, float(te), float(re), at_T))
    out = Ambiguity()
    out.keep(aliases, s.max_ratio)
    return out


def alias_covariance(T: np.ndarray, aliases: Sequence[Alias], min_ratio: float) -> np.ndarray:
    """``(6, 6)`` spread of the aliases about ``T`` (x, y, z, roll, pitch, yaw; source frame),
    each alias with at least ``min_ratio`` weighted by its ratio: what a covariance must add to
    say that the pose may be any of them."""
    from relato_core.geometry import se3_log

    out = np.zeros((6, 6))
    inv = np.linalg.inv(T)
    for a in aliases:
        if a.ratio >= min_ratio:
            xi = se3_log(inv @ a.transform)
            out += min(a.ratio, 1.0) * np.outer(xi, xi)
    return out

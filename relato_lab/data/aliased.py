"""Deliberately aliased indoor scenes: a corridor of exactly repeating door recesses and a hall
symmetric under a half turn, ray cast with the simulator's sensor models.

They are the worst case of a building for a registration that trusts its fitness: a pose one
door period along the corridor, or the hall's 180-degree image, fits the scan as well as the
true one up to the edge of the overlap. Each scene has an unaliased twin (door spacing jittered,
one asymmetric feature in the hall) that a check of ambiguity must not refuse. Everything is
deterministic in its seed.

Example:
    >>> scene = AliasedScene('corridor', seed=0)  # doctest: +SKIP
    >>> source, target, T_true = scene.pair(np.random.default_rng(1))  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relato_core.geometry import rot_z
from relato_lab.data.sensors import LidarModel, sensor_model

__all__ = ['KINDS', 'AliasedScene', 'alias_of']

KINDS = ('corridor', 'corridor_jittered', 'hall', 'hall_asymmetric')
PERIOD = 3.5  # m between door recesses of the corridor (and of the hall's pillars)
_HEIGHT = 3.0  # m, floor to ceiling
_SENSOR_Z = 1.3  # m, a hand-held sensor
_CORRIDOR_HALF_WIDTH = 1.3  # m
_CORRIDOR_LENGTH = 200.0  # m: its ends are out of any scan's range
_HALL = (24.0, 14.0)  # m, x and y extent of the hall


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> np.ndarray:
    """``(12, 3, 3)`` triangles of an axis-aligned box."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64,
    )  # fmt: skip
    faces = [(0, 1, 2), (0, 2, 3), (4, 6, 5), (4, 7, 6), (0, 4, 5), (0, 5, 1),
             (1, 5, 6), (1, 6, 2), (2, 6, 7), (2, 7, 3), (3, 7, 4), (3, 4, 0)]  # fmt: skip
    return v[np.array(faces)]


def _corridor(rng: np.random.Generator, jitter: float) -> list[np.ndarray]:
    """Floor, ceiling and two walls with a door recess every ``PERIOD`` m on each side
    (0.3 m deep, 1.0 m wide, 2.1 m high) and a pillar after each; ``jitter``
    (m) moves each recess along the corridor at random (0: exact repetition)."""
    w, half = _CORRIDOR_HALF_WIDTH, _CORRIDOR_LENGTH / 2
    out = [_box((-half, -w - 1, -0.1), (half, w + 1, 0.0)),
           _box((-half, -w - 1, _HEIGHT), (half, w + 1, _HEIGHT + 0.1))]  # fmt: skip
    for side in (-1.0, 1.0):
        centres = np.arange(-half + 2.0, half - 2.0, PERIOD)
        if side > 0:
            centres = centres + 0.5 * PERIOD  # doors of the two sides alternate
        centres = centres + rng.uniform(-jitter, jitter, len(centres))
        edges = np.concatenate([[-half], np.ravel(np.c_[centres - 0.5, centres + 0.5]), [half]])
        wall = (w, w + 0.3) if side > 0 else (-w - 0.3, -w)
        for a, b in edges.reshape(-1, 2):  # the wall between doors
            out.append(_box((a, wall[0], 0.0), (b, wall[1], _HEIGHT)))
        back = (w + 0.3, w + 0.5) if side > 0 else (-w - 0.5, -w - 0.3)
        for c in centres:  # the recess: its back (the door), its lintel
            out.append(_box((c - 0.5, back[0], 0.0), (c + 0.5, back[1], _HEIGHT)))
            out.append(_box((c - 0.5, min(wall[0], back[0]), 2.1),
                            (c + 0.5, max(wall[1], back[1]), _HEIGHT)))  # fmt: skip
        for c in centres:  # a pillar against the wall, between two doors
            x = c + 0.5 * PERIOD
            y = (w - 0.25, w) if side > 0 else (-w, -w + 0.25)
            out.append(_box((x - 0.2, y[0], 0.0), (x + 0.2, y[1], _HEIGHT)))
    return out


def _hall(asymmetric: bool) -> list[np.ndarray]:
    """A hall symmetric under a half turn about its centre (the origin): walls, floor,
    ceiling, two rows of pillars, a door recess in each long wall and a counter at each end,
    each the other's 180-degree image. ``asymmetric`` breaks the symmetry as a real hall does:
    one counter only, the pillars of one row moved 1.2 m along, a shelf on one long wall."""
    hx, hy, h = _HALL[0] / 2, _HALL[1] / 2, _HEIGHT
    out = [
        _box((-hx, -hy, -0.1), (hx, hy, 0.0)),
        _box((-hx, -hy, h), (hx, hy, h + 0.1)),
        _box((-hx - 0.2, -hy, 0.0), (-hx, hy, h)),
        _box((hx, -hy, 0.0), (hx + 0.2, hy, h)),
    ]
    for s in (-1.0, 1.0):  # each long wall with its door recess, the other's half turn
        door = (-2.0, -1.0) if s < 0 else (1.0, 2.0)
        wall = sorted((s * hy, s * (hy + 0.4)))
        recess = sorted((s * (hy + 0.4), s * (hy + 0.6)))
        out += [
            _box((-hx, wall[0], 0.0), (door[0], wall[1], h)),
            _box((door[1], wall[0], 0.0), (hx, wall[1], h)),
            _box((door[0], recess[0], 0.0), (door[1], recess[1], h)),
        ]
        shift = 1.2 if asymmetric and s > 0 else 0.0
        for x in np.arange(-2.5 * PERIOD, 2.6 * PERIOD, PERIOD):  # symmetric about x = 0
            c = (x + shift, s * hy / 2)
            out.append(_box((c[0] - 0.25, c[1] - 0.25, 0.0), (c[0] + 0.25, c[1] + 0.25, h)))
        if s > 0 or not asymmetric:  # a counter at the end: (x, y) -> (-x, -y) of the other
            lo, hi = (hx - 1.0, 1.0) if s > 0 else (-hx, -4.0)
            out.append(_box((lo, hi, 0.0), (lo + 1.0, hi + 3.0, 1.1)))
    if asymmetric:
        out.append(_box((3.0, -hy, 0.0), (7.0, -hy + 0.6, 2.0)))
    return out  # fmt: skip


def alias_of(kind: str, T_w_sensor: np.ndarray) -> list[np.ndarray]:
    """The poses that see the same as ``T_w_sensor`` in the exactly aliased scenes: one and
    two door pairs along the corridor each way, the hall's half turn (the unaliased twins:
    none)."""
    if kind == 'corridor':
        out = []
        for k in (-2, -1, 1, 2):  # the doors of the two sides repeat together every PERIOD
            T = T_w_sensor.copy()
            T[0, 3] += k * PERIOD
            out.append(T)
        return out
    if kind == 'hall':
        return [rot_z(np.pi) @ T_w_sensor]
    return []


@dataclass
class AliasedScene:
    """One deterministic aliased (or unaliased) indoor scene and its pairs.

    Args:
        kind: one of :data:`KINDS`.
        seed: the scene's seed (the jittered corridor's doors).
        sensor: a sensor model name of :mod:`relato_lab.data.sensors` (an OS0-like indoor
            sensor by default); ``azimuth_steps`` may be lowered for speed.
        azimuth_steps: columns per revolution (0: the model's).
    """

    kind: str = 'corridor'
    seed: int = 0
    sensor: str = 'os0-32'
    azimuth_steps: int = 1024

    def __post_init__(self) -> None:
        import open3d as o3d

        if self.kind not in KINDS:
            raise ValueError(f'unknown aliased scene {self.kind!r}; one of {KINDS}')
        rng = np.random.default_rng([self.seed, 38])
        if self.kind.startswith('corridor'):
            boxes = _corridor(rng, 0.6 if self.kind == 'corridor_jittered' else 0.0)
        else:
            boxes = _hall(self.kind == 'hall_asymmetric')
        tris = np.concatenate(boxes).astype(np.float32)
        verts = tris.reshape(-1, 3)
        faces = np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces))
        over = {'azimuth_steps': self.azimuth_steps} if self.azimuth_steps else {}
        self.model: LidarModel = sensor_model(self.sensor, min_range=0.3, **over)

    def scan(self, T_w_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``(N, 3)`` float64 points in the sensor frame, seen from ``T_w_sensor``: range
        noise, dropout and a random firing phase from ``rng``."""
        import open3d as o3d

        m = self.model
        local = m.directions(rng.uniform(0.0, 2 * np.pi / m.azimuth_steps)).astype(np.float64)
        world = local @ T_w_sensor[:3, :3].T
        origins = np.broadcast_to(T_w_sensor[:3, 3], world.shape)
        rays = np.concatenate([origins, world], axis=1).astype(np.float32)
        t = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)['t_hit'].numpy()
        ok = np.isfinite(t) & (t > m.min_range) & (t < m.max_range)
        ok &= rng.random(len(t)) >= m.dropout
        r = t[ok] + m.range_noise * rng.standard_normal(int(ok.sum()))
        return local[ok] * r[:, None]

    def start(self, rng: np.random.Generator) -> np.ndarray:
        """A random sensor pose inside the scene (``T_w_sensor``, upright, any yaw)."""
        if self.kind.startswith('corridor'):
            xy = (rng.uniform(-20.0, 20.0), rng.uniform(-0.4, 0.4))
        else:
            xy = (rng.uniform(-6.0, 6.0), rng.uniform(-2.0, 2.0))
        T = rot_z(rng.uniform(-np.pi, np.pi))
        T[:3, 3] = [xy[0], xy[1], _SENSOR_Z]
        return T

    def pair(
        self, rng: np.random.Generator, distance: tuple[float, float] = (2.0, 4.0)
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A target scan and a source scan ``distance`` m away (along the corridor; anywhere
        in the hall), the source turned by any yaw.

        Returns:
            ``(source, target, T_target_source, T_w_target)``.
        """
        T_t = self.start(rng)
        d = rng.uniform(*distance)
        if self.kind.startswith('corridor'):
            step = np.array([d * rng.choice([-1.0, 1.0]), rng.uniform(-0.3, 0.3)])
        else:
            a = rng.uniform(-np.pi, np.pi)
            step = d * np.array([np.cos(a), np.sin(a)])
        T_s = rot_z(rng.uniform(-np.pi, np.pi))
        T_s[:3, 3] = [T_t[0, 3] + step[0], T_t[1, 3] + step[1], _SENSOR_Z]
        if not self.kind.startswith('corridor'):
            T_s[:2, 3] = np.clip(T_s[:2, 3], [-9.0, -4.5], [9.0, 4.5])
        T_true = np.linalg.inv(T_t) @ T_s
        return self.scan(T_s, rng), self.scan(T_t, rng), T_true, T_t

"""Indoor scenes for the simulator: a two-storey building, and a hand-held walk through it.

The building (``BuildingLayout.random(seed)``, meshed by ``BuildingScene``), in a world frame
with z up and the ground floor at z = 0:

- **ground floor, deliberately aliased**: a hall in the middle (glazed long sides, a 3 x 2 grid
  of pillars, benches in pairs) between two corridors, east and west, each with ``doors``
  closed doors per side at exactly ``period`` m, pilasters between them and ceiling lights
  above them. Everything on this floor is the 180 deg image of itself about the hall's centre
  (the west corridor is the east one turned), and each corridor repeats under a shift by
  ``period`` along it and a half turn about any point of its centre line at a door or a
  pilaster. The east corridor ends in the stairwell (the only break of the symmetry), the west
  one in a wall.
- **stairs**: two flights with a landing between them, a glass balustrade above.
- **upper floor, varied**: a lounge over the hall (tables, sofas, plants, a glass meeting room),
  a corridor over the east one whose doors are closed, open or glass at random, with furnished
  rooms behind them (windows at the back), clutter along the walls and people standing.

Glass: a ray passes through a glass pane unless it meets the pane within ~14 deg of its normal
(a missing return, as lidars see glass), so the hall sees the outside through its windows.
People stand still: the truth is exact for every point (the scene does not move).

Hand-held motion (``HandheldWalk``): a route that loops through the building (the hall, the
east corridor, up the stairs, into a room, around the lounge, down again, through the west
corridor, back to the start: every lap revisits the same places), walked at 1-1.5 m/s (slower in
corners and on the stairs), with the sensor held 1.45 m above the floor: a rate- and
acceleration-limited heading that follows the route and swings (looking around, up to 90 deg/s),
pitch and roll up to +-15 deg, and the gait's bob and sway (a few cm).

Aliasing: ``BuildingLayout.symmetries`` are the rigid motions of the world that map a region
onto itself (exactly on the ground floor; the upper corridor's structure only, approximately);
``pair_aliases`` gives, for a scan pair, the transforms a registration could return instead of
the truth because the world repeats there, and ``alias_of`` tells whether an estimate is one of
them (a confident-wrong answer explained by the aliasing).

Example:
    >>> sim = SceneSimulator(3, scene='building', frames=40, hz=2.0)  # doctest: +SKIP
    >>> sim.scene.layout.pair_aliases(sim.poses[0], sim.poses[4])  # doctest: +SKIP
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from relato_core.errors import DataError
from relato_core.geometry import transform_errors
from relato_lab.data.synth import RayScene, _MeshBuilder, _unit_meshes

__all__ = [
    'BUILDING_FILE',
    'HAND_HEIGHT',
    'Alias',
    'BuildingLayout',
    'BuildingScene',
    'HandheldWalk',
    'Symmetry',
    'read_building',
]

BUILDING_FILE = 'building.json'  # next to a simulated building sequence: layout + world pose
HAND_HEIGHT = 1.45  # m, the sensor above the floor walked on
WALL = 0.15  # m, wall thickness
SLAB = 0.25  # m, floor slab thickness
GLASS_COS = 0.97  # a ray returns from glass only within acos(0.97) ~ 14 deg of its normal
# fixed reflectances of the aliased floor's parts (no random variation: it repeats exactly)
_FIXED = {'wall': 0.45, 'door': 0.30, 'metal': 0.55, 'floor': 0.30, 'facade': 0.40}


@dataclass(frozen=True)
class Symmetry:
    """Rigid motions ``S`` (world, 4x4) that map the world inside ``box`` onto itself.

    ``kind``: ``'shift'`` (translations by ``k * period`` along x) or ``'turn'`` (half turns
    about vertical axes at ``x = x0 + m * period / 2`` on the line ``y = y0``; ``'turn1'``: about
    the one axis through ``(x0, y0)``). ``box``: ``(x0, x1, y0, y1, z0, z1)``. ``exact``: False
    where only the structure repeats (the upper corridor: its walls and door openings do, the
    doors' states, the clutter and the people do not).
    """

    name: str
    kind: str
    box: tuple[float, float, float, float, float, float]
    period: float = 0.0
    x0: float = 0.0
    y0: float = 0.0
    exact: bool = True

    def contains(self, xyz: np.ndarray) -> bool:
        x0, x1, y0, y1, z0, z1 = self.box
        x, y, z = (float(v) for v in xyz[:3])
        return x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1

    def motions(self, xyz: np.ndarray, max_offset: float) -> list[tuple[str, np.ndarray]]:
        """The motions ``(label, S)`` that move the point ``xyz`` by at most ``max_offset``."""
        out = []
        if self.kind == 'shift':
            for k in range(1, int(max_offset / self.period) + 1):
                for sign in (1, -1):
                    S = np.eye(4)
                    S[0, 3] = sign * k * self.period
                    out.append((f'{self.name}: shift {sign * k * self.period:+.2f} m', S))
        else:
            axes = [self.x0]
            if self.kind == 'turn':
                half = self.period / 2
                m0 = math.floor((xyz[0] - self.x0) / half)
                span = int(max_offset / self.period) + 1
                axes = [self.x0 + m * half for m in range(m0 - span, m0 + span + 2)]
            for ax in axes:
                S = np.diag([-1.0, -1.0, 1.0, 1.0])
                S[0, 3], S[1, 3] = 2 * ax, 2 * self.y0
                out.append((f'{self.name}: half turn about x={ax:.2f} m', S))
        return [
            (label, S)
            for label, S in out
            if np.linalg.norm((S @ np.append(xyz[:3], 1.0))[:3] - xyz[:3]) <= max_offset
        ]


@dataclass(frozen=True)
class Alias:
    """A transform a registration could return instead of the truth: ``T_i_j`` (4x4) if scan
    ``j`` had been taken at ``S @ pose_j`` (which sees the same world)."""

    label: str
    T_ij: np.ndarray


@dataclass(frozen=True)
class BuildingLayout:
    """The building's plan (every size in m); ``random(seed)`` draws one.

    Attributes:
        period: door spacing of the corridors.
        doors: doors per side of each corridor.
        width: corridor width (wall to wall).
        room_depth: rooms behind the corridor walls (upper floor).
        hall: ``(length along x, width along y)`` of the hall.
        floor_height: floor to floor.
        seed: the seed it was drawn from.
    """

    period: float
    doors: int
    width: float
    room_depth: float
    hall: tuple[float, float]
    floor_height: float = 3.2
    seed: int = 0
    stair_length: float = 7.0
    stair_width: float = 4.0

    @classmethod
    def random(cls, seed: int, doors: int | None = None) -> BuildingLayout:
        rng = np.random.default_rng([seed, 5])
        width = float(rng.uniform(2.2, 2.8))
        depth = float(rng.uniform(4.0, 5.5))
        hall_y = 2 * (width / 2 + WALL + depth + WALL) + float(rng.uniform(0.8, 3.0))
        return cls(
            period=float(rng.choice([3.6, 4.0, 4.5])),
            doors=int(doors if doors is not None else rng.integers(9, 13)),
            width=width,
            room_depth=depth,
            hall=(float(rng.uniform(14.0, 20.0)), hall_y),
            seed=int(seed),
        )

    @property
    def hx(self) -> float:
        """x of the hall's east wall (the west one is at ``-hx``)."""
        return self.hall[0] / 2

    @property
    def xs(self) -> float:
        """x where the east corridor ends and the stairwell begins."""
        return self.hx + self.doors * self.period

    def door_x(self) -> np.ndarray:
        """x of the east corridor's doors (the west corridor's are at ``-door_x``)."""
        return self.hx + self.period * (np.arange(self.doors) + 0.5)

    @property
    def symmetries(self) -> list[Symmetry]:
        H, w, p = self.floor_height, self.width / 2, self.period
        upper = (self.hx + p, self.xs - p, -w, w, H, 2 * H)
        return [
            Symmetry('east corridor', 'shift', (self.hx + p, self.xs - p, -w, w, 0, H), p),
            Symmetry('east corridor', 'turn', (self.hx + p, self.xs - p, -w, w, 0, H), p, self.hx),
            Symmetry('west corridor', 'shift', (-self.xs + p, -self.hx - p, -w, w, 0, H), p),
            Symmetry(
                'west corridor', 'turn', (-self.xs + p, -self.hx - p, -w, w, 0, H), p, -self.hx
            ),
            Symmetry(
                'ground floor (hall centre)',
                'turn1',
                (-self.xs, self.xs, -self.hall[1] / 2, self.hall[1] / 2, 0, H),
            ),
            Symmetry('upper corridor (approximate)', 'shift', upper, p, exact=False),
            Symmetry('upper corridor (approximate)', 'turn', upper, p, self.hx, exact=False),
        ]

    def pair_aliases(
        self,
        pose_i: np.ndarray,
        pose_j: np.ndarray,
        max_offset: float = 15.0,
        exact_only: bool = False,
    ) -> list[Alias]:
        """The aliases of a scan pair (world poses ``T_w_velo``): where the world repeats around
        both scans, the ``T_i_j`` of scan ``j`` moved by each symmetry (by at most
        ``max_offset`` m), which sees the same surroundings; empty where nothing repeats.
        ``exact_only``: leave out the symmetries of the structure alone (``Symmetry.exact``).
        """
        out = []
        pi, pj = np.asarray(pose_i)[:3, 3], np.asarray(pose_j)[:3, 3]
        for sym in self.symmetries:
            if exact_only and not sym.exact:
                continue
            if not (sym.contains(pi) and sym.contains(pj)):
                continue
            for label, S in sym.motions(pj, max_offset):
                moved = S @ pose_j
                if sym.contains(moved[:3, 3]):
                    out.append(Alias(label, np.linalg.inv(pose_i) @ moved))
        return out

    def alias_of(
        self,
        T_est: np.ndarray,
        pose_i: np.ndarray,
        pose_j: np.ndarray,
        re_deg: float = 3.0,
        te_m: float = 0.5,
    ) -> str | None:
        """The label of the alias the estimate ``T_i_j`` lands on (within ``re_deg`` and
        ``te_m``), or None (right, wrong elsewhere, or no alias)."""
        for alias in self.pair_aliases(pose_i, pose_j):
            re, te = transform_errors(np.asarray(T_est), alias.T_ij)
            if re < re_deg and te < te_m:
                return alias.label
        return None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> BuildingLayout:
        data = dict(data)
        data['hall'] = tuple(data['hall'])
        return cls(**data)


def read_building(seq_dir: str | Path) -> tuple[BuildingLayout, np.ndarray] | None:
    """``(layout, T_world_first)`` of a simulated building sequence (``building.json``), or
    None for any other sequence. World poses of its scans: ``T_world_first @ pose_velo(k)``."""
    path = Path(seq_dir) / BUILDING_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        return BuildingLayout.from_dict(data['layout']), np.asarray(data['T_world_first'])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DataError(f'{path}: not a building description ({err})') from err


# ---------------------------------------------------------------------------------------------
# The mesh.


@dataclass
class _Builder(_MeshBuilder):
    """The mesh builder, also recording which triangles are glass."""

    glass: list[np.ndarray] = field(default_factory=list)

    def add_mesh(self, verts, tris, material, reflectance=None, texture=0.03) -> None:
        super().add_mesh(verts, tris, material, reflectance, texture)
        self.glass.append(np.full(len(tris), material == 'glass'))

    def box(self, lo, hi, material: str, fixed: bool = False) -> None:
        """An axis-aligned box from corner ``lo`` to corner ``hi`` (x, y, z)."""
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        if np.any(hi - lo < 1e-4):
            return
        base = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
        refl = _FIXED.get(material) if fixed else None
        self.add('box', tuple(hi - lo), 0.0, base, material, refl, texture=0.0 if fixed else 0.03)

    def twin(self, lo, hi, material: str) -> None:
        """A box and its half-turned image about the z axis (the aliased ground floor)."""
        self.box(lo, hi, material, fixed=True)
        flip = np.array([-1.0, -1.0, 1.0])
        self.box(np.asarray(lo) * flip, np.asarray(hi) * flip, material, fixed=True)


def _wall_pieces(lo: float, hi: float, holes: list[tuple[float, float, float]], h: float):
    """``(a, b, z0, z1)`` pieces of a wall from ``lo`` to ``hi`` (its height ``h``) around
    ``holes`` ``(centre, width, height)``, sorted along it."""
    out, at = [], lo
    for centre, width, height in sorted(holes):
        a, b = centre - width / 2, centre + width / 2
        out.append((at, a, 0.0, h))
        if height < h:
            out.append((a, b, height, h))
        at = b
    out.append((at, hi, 0.0, h))
    return [p for p in out if p[1] - p[0] > 1e-4]


class BuildingScene(RayScene):
    """The building's mesh, ready for ray casting (``scan`` as the street ``Scene``).

    Args:
        layout: the plan.
        seed: the upper floor's furniture, people and door states.

    Attributes:
        layout: the plan.
        num_triangles: triangles in the scene.
        glass: ``(F,)`` bool, which triangles are glass.
    """

    def __init__(self, layout: BuildingLayout, seed: int = 0) -> None:
        import open3d as o3d

        self.layout = layout
        self.rng = np.random.default_rng([seed, 6])
        b = _Builder(_unit_meshes(), self.rng)
        self._slabs(b)
        self._ground_floor(b)
        self._stairs(b)
        self._upper_floor(b)
        self.vertices = np.concatenate(b.vertices)
        self.triangles = np.concatenate(b.triangles).astype(np.uint32)
        self.materials = np.concatenate(b.materials)
        self.glass = np.concatenate(b.glass)
        self.num_triangles = len(self.triangles)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))

    def cast(self, origins: np.ndarray, directions: np.ndarray, threads: int = 0) -> dict:
        """Cast rays; a ray that meets glass away from its normal goes on through it."""
        hit = super().cast(origins, directions, threads)
        t = hit['t_hit'].astype(np.float64)
        for _ in range(4):  # panes behind panes
            prim = hit['primitive_ids']
            ok = np.isfinite(hit['t_hit'])
            through = np.zeros(len(t), dtype=bool)
            through[ok] = self.glass[prim[ok]]
            cos = np.abs(np.sum(hit['normals'] * directions, axis=1))
            through &= cos < GLASS_COS
            idx = np.nonzero(through)[0]
            if not len(idx):
                break
            step = t[idx] + 1e-3
            again = super().cast(
                origins[idx] + directions[idx] * step[:, None], directions[idx], threads
            )
            for key in ('primitive_ids', 'normals'):
                hit[key][idx] = again[key]
            t[idx] = step + again['t_hit']
            hit['t_hit'] = t.astype(np.float32)
        hit['t_hit'] = t.astype(np.float32)
        return hit

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance ``(N,)`` of world points ``(N, 3)`` to the nearest surface (glass too)."""
        import open3d as o3d

        query = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
        return self._scene.compute_distance(query).numpy()

    # -- structure ---------------------------------------------------------------------------

    def _slabs(self, b: _Builder) -> None:
        L = self.layout
        H, hy = L.floor_height, L.hall[1] / 2
        wing = L.width / 2 + WALL + L.room_depth + WALL
        far = L.xs + L.stair_length + 30.0
        b.box((-far, -60.0, -0.3), (far, 60.0, 0.0), 'floor', fixed=True)  # ground, symmetric
        sw = L.stair_width / 2 + WALL
        for z in (H, 2 * H):
            b.twin((-L.hx, -hy, z - SLAB), (0.0, hy, z), 'floor')
            if z == H:  # the corridors' ceilings, and the upper landing
                b.twin((L.hx, -wing, z - SLAB), (L.xs, wing, z), 'floor')
                b.box((L.xs, -sw, z - SLAB), (L.xs + 1.5, sw, z), 'floor')
            else:  # the roof over the upper floor and the stairwell
                b.box((L.hx, -wing, z - SLAB), (L.xs, wing, z), 'floor')
                b.box((L.xs, -sw, z - SLAB), (L.xs + L.stair_length + WALL, sw, z), 'floor')

    def _wall_x(self, b, y, lo, hi, z0, h, holes=(), material='wall', fixed=False, twin=False):
        """A wall along x (its face towards the corridor at ``y``, thickness away from 0)."""
        t = WALL if y >= 0 else -WALL
        for a, c, za, zb in _wall_pieces(lo, hi, list(holes), h):
            lo3, hi3 = (a, y, z0 + za), (c, y + t, z0 + zb)
            b.twin(lo3, hi3, material) if twin else b.box(lo3, hi3, material, fixed)

    def _wall_y(self, b, x, lo, hi, z0, h, holes=(), material='wall', fixed=False, twin=False):
        """A wall along y at ``x`` (thickness away from 0)."""
        t = WALL if x >= 0 else -WALL
        for a, c, za, zb in _wall_pieces(lo, hi, list(holes), h):
            lo3, hi3 = (x, a, z0 + za), (x + t, c, z0 + zb)
            b.twin(lo3, hi3, material) if twin else b.box(lo3, hi3, material, fixed)

    def _ground_floor(self, b: _Builder) -> None:
        """The hall and the two corridors: every part added with its half-turned twin."""
        L = self.layout
        H, w, hy = L.floor_height, L.width / 2, L.hall[1] / 2
        h = H - SLAB
        door = (1.0, 2.1)
        # the hall's end walls with the corridor openings (east; the twin is the west one)
        self._wall_y(b, L.hx, -hy, hy, 0.0, h, [(0.0, L.width, h - 0.4)], twin=True)
        # its long sides: plinth, glass, band above; mullions every 1.6 m
        for x0 in np.arange(-L.hx, L.hx - 1e-6, 1.6):  # north side; the twins are the south
            x1 = min(x0 + 1.6, L.hx)
            b.twin((x0, hy, 0.0), (x1, hy + WALL, 0.3), 'wall')
            b.twin((x0, hy + WALL / 2 - 0.01, 0.3), (x1, hy + WALL / 2 + 0.01, 2.6), 'glass')
            b.twin((x0, hy, 2.6), (x1, hy + WALL, h), 'wall')
            b.twin((x1 - 0.05, hy - 0.1, 0.0), (x1 + 0.05, hy + WALL, h), 'metal')
        for px, py in ((L.hx / 2, L.hall[1] / 4), (0.0, L.hall[1] / 4), (L.hx / 2, -hy / 2)):
            b.twin((px - 0.3, py - 0.3, 0.0), (px + 0.3, py + 0.3, h), 'wall')  # pillars
        for bx, by in ((L.hx / 3, hy - 1.2), (-L.hx / 3, hy - 1.2), (L.hx / 1.5, -hy + 1.5)):
            b.twin((bx - 0.9, by - 0.25, 0.0), (bx + 0.9, by + 0.25, 0.45), 'metal')  # benches
        # the east corridor (and by the twin the west one): doors exactly every period
        holes = [(float(x), door[0], door[1]) for x in L.door_x()]
        for y in (w, -w):
            self._wall_x(b, y, L.hx + WALL, L.xs, 0.0, h, holes, twin=True)
            s = 1.0 if y > 0 else -1.0
            for x in L.door_x():  # closed doors, set back in their frames
                lo = (x - 0.48, s * (w + WALL - 0.06), 0.0)
                b.twin(lo, (x + 0.48, s * (w + WALL - 0.02), 2.08), 'door')
            for k in range(1, L.doors):  # pilasters between the doors
                x = L.hx + k * L.period
                b.twin((x - 0.15, s * (w - 0.12), 0.0), (x + 0.15, s * w, h), 'wall')
        for x in L.door_x():  # ceiling lights
            b.twin((x - 0.6, -0.15, h - 0.08), (x + 0.6, 0.15, h), 'metal')
        # the west corridor's end wall (the east one opens into the stairwell)
        self._wall_y(b, -L.xs, -w - WALL, w + WALL, 0.0, h, fixed=True)

    def _stairs(self, b: _Builder) -> None:
        """Two flights (east, then back west) and a landing, from the ground to the upper
        floor, at the east corridor's end."""
        L = self.layout
        H, xs, sw = L.floor_height, L.xs, L.stair_width / 2
        rise, going, n = H / 20, 0.3, 10
        for y in (sw, -sw):  # side walls, both floors
            self._wall_x(b, y, xs, xs + L.stair_length + WALL, 0.0, 2 * H - SLAB)
        self._wall_y(b, xs + L.stair_length, -sw, sw, 0.0, 2 * H - SLAB)
        for z0 in (0.0, H):  # the wall between the corridor and the stairwell
            h = H - SLAB
            self._wall_y(b, xs, -sw - WALL, sw + WALL, z0, h, [(0.0, L.width, h - 0.3)])
        for k in range(n):
            x0 = xs + 1.5 + going * k
            b.box((x0, -sw, 0.0), (x0 + going, -0.05, rise * (k + 1)), 'floor')  # flight 1
            x1 = xs + 4.5 - going * k
            b.box((x1 - going, 0.05, 0.0), (x1, sw, H / 2 + rise * (k + 1)), 'floor')  # flight 2
        b.box((xs + 4.5, -sw, 0.0), (xs + L.stair_length, sw, H / 2), 'floor')  # landing
        b.box((xs + 1.5, -0.05, 0.0), (xs + 4.5, 0.05, H / 2 + 1.0), 'wall')  # between flights
        b.box((xs + 1.5, -sw, H), (xs + 1.52, -0.05, H + 1.0), 'glass')  # balustrade
        b.box((xs + 1.5, -0.07, H), (xs + 4.5, -0.05, H + 1.0), 'glass')

    def _upper_floor(self, b: _Builder) -> None:
        L = self.layout
        H, hy = L.floor_height, L.hall[1] / 2
        h = H - SLAB
        rng = self.rng
        # the lounge over the hall: windows in its long sides, the corridor opening east
        self._wall_y(b, L.hx, -hy, hy, H, h, [(0.0, L.width, h - 0.4)])
        self._wall_y(b, -L.hx, -hy, hy, H, h)
        for y in (hy, -hy):
            self._wall_x(b, y, -L.hx, L.hx, H, h, [(0.0, 2 * L.hx - 2.0, 2.4)])
            t = 1.0 if y > 0 else -1.0
            b.box((-L.hx + 1.0, y, H), (L.hx - 1.0, y + t * WALL, H + 0.9), 'wall')
            b.box(
                (-L.hx + 1.0, y + t * 0.07, H + 0.9), (L.hx - 1.0, y + t * 0.09, H + 2.4), 'glass'
            )
        # a glass meeting room in the north-west corner, its door gap towards the lounge
        mx, my = -L.hx + 5.0, hy - 4.0
        for x0, x1 in ((-L.hx, mx - 1.6), (mx - 0.6, mx)):
            b.box((x0, my, H), (x1, my + 0.02, H + h), 'glass')
        b.box((mx, my, H), (mx + 0.02, hy, H + h), 'glass')
        b.box((mx - 3.6, my + 1.2, H), (mx - 1.0, my + 2.4, H + 0.75), 'furniture')
        for _ in range(int(rng.integers(5, 9))):  # tables, sofas, plants, clear of the route
            x = rng.uniform(-L.hx + 1.5, L.hx - 1.5)
            y = rng.choice([-1.0, 1.0]) * rng.uniform(3.2, hy - 1.2)
            if x < mx + 0.8 and y > my - 0.8:
                continue
            self._furniture(b, x, y, H)
        for _ in range(int(rng.integers(2, 5))):  # people in the lounge
            x = rng.uniform(-L.hx + 1.0, L.hx - 1.0)
            self._person(b, x, rng.choice([-1.0, 1.0]) * rng.uniform(2.8, hy - 0.6), H)
        self._upper_corridor(b)

    def _upper_corridor(self, b: _Builder) -> None:
        L = self.layout
        H, w = L.floor_height, L.width / 2
        h = H - SLAB
        rng = self.rng
        room_door = L.door_x()[L.doors // 2]
        holes = [(float(x), 1.0, 2.1) for x in L.door_x()]
        back = w + WALL + L.room_depth
        for y in (w, -w):
            s = 1.0 if y > 0 else -1.0
            self._wall_x(b, y, L.hx + WALL, L.xs, H, h, holes)
            self._wall_x(
                b, s * back, L.hx, L.xs, H, h, [((L.hx + L.xs) / 2, L.xs - L.hx - 1, 2.3)]
            )
            b.box((L.hx, s * back, H), (L.xs, s * (back + WALL), H + 1.0), 'wall')
            b.box((L.hx, s * (back + 0.07), H + 1.0), (L.xs, s * (back + 0.09), H + 2.3), 'glass')
            for k in range(L.doors + 1):  # partitions between the rooms
                x = L.hx + k * L.period
                b.box((x - WALL / 2, s * (w + WALL), H), (x + WALL / 2, s * back, H + h), 'wall')
            for x in L.door_x():
                state = (
                    'open'
                    if (x == room_door and s > 0)
                    else rng.choice(['closed', 'open', 'glass'], p=[0.35, 0.45, 0.2])
                )
                if state == 'open':  # swung into the room against the partition
                    yy = s * (w + WALL)
                    b.box((x - 0.5, yy, H), (x - 0.46, yy + s * 0.96, H + 2.08), 'door')
                else:
                    lo = (x - 0.48, s * (w + WALL - 0.06), H)
                    hi = (x + 0.48, s * (w + WALL - 0.04), H + 2.08)
                    b.box(lo, hi, 'door' if state == 'closed' else 'glass')
                self._room(b, x, s, H, clear=bool(x == room_door and s > 0))
            for k in range(1, L.doors):
                if rng.random() < 0.6:
                    x = L.hx + k * L.period
                    b.box((x - 0.15, s * (w - 0.12), H), (x + 0.15, s * w, H + h), 'wall')
            for _ in range(int(rng.integers(2, 5))):  # clutter along the wall
                x = rng.uniform(L.hx + 0.5, L.xs - 0.5)
                if np.min(np.abs(L.door_x() - x)) < 0.9 or abs(x - room_door) < 1.9:
                    continue
                size = rng.uniform([0.3, 0.3, 0.4], [1.2, 0.45, 1.3])
                lo = (x - size[0] / 2, s * (w - size[1]), H)
                b.box(lo, (x + size[0] / 2, s * w, H + size[2]), 'furniture')
            for _ in range(int(rng.integers(0, 3))):  # people standing against the wall
                x = rng.uniform(L.hx + 1.0, L.xs - 1.0)
                if np.min(np.abs(L.door_x() - x)) > 0.8 and abs(x - room_door) > 1.9:
                    self._person(b, x, s * (w - 0.3), H)
        for x in L.door_x():
            if rng.random() < 0.8:
                b.box((x - 0.6, -0.15, H + h - 0.08), (x + 0.6, 0.15, H + h), 'metal')

    def _room(self, b: _Builder, x: float, s: float, z: float, clear: bool = False) -> None:
        """A desk, a chair and a shelf in the room behind the door at ``x`` (side ``s``);
        ``clear``: the room the walk enters (its middle kept free)."""
        L, rng = self.layout, self.rng
        y0 = L.width / 2 + WALL
        half = L.period / 2 - WALL
        dx = rng.uniform(-half + 0.9, half - 0.9)
        dy = rng.uniform(2.2, L.room_depth - 0.6)
        if clear:
            b.box(
                (x - 0.7, s * (y0 + L.room_depth - 0.8), z),
                (x + 0.7, s * (y0 + L.room_depth), z + 0.75),
                'furniture',
            )
            side = rng.choice([-1.0, 1.0])
            b.box(
                (x + side * (half - 0.4), s * (y0 + 0.3), z),
                (x + side * half, s * (y0 + 1.5), z + 1.9),
                'furniture',
            )
            return
        b.box(
            (x + dx - 0.7, s * (y0 + dy - 0.35), z),
            (x + dx + 0.7, s * (y0 + dy + 0.35), z + 0.75),
            'furniture',
        )
        b.box(
            (x + dx - 0.25, s * (y0 + dy - 0.95), z),
            (x + dx + 0.25, s * (y0 + dy - 0.45), z + 0.9),
            'furniture',
        )
        side = rng.choice([-1.0, 1.0])
        b.box(
            (x + side * half - side * 0.4, s * (y0 + 1.3), z),
            (x + side * half, s * (y0 + 2.5), z + 1.9),
            'furniture',
        )
        if rng.random() < 0.25:
            self._person(b, x + dx, s * (y0 + dy - 1.3), z)

    def _furniture(self, b: _Builder, x: float, y: float, z: float) -> None:
        rng = self.rng
        kind = rng.random()
        if kind < 0.45:  # table
            sx, sy = rng.uniform(1.0, 1.8), rng.uniform(0.7, 1.0)
            b.box((x - sx / 2, y - sy / 2, z), (x + sx / 2, y + sy / 2, z + 0.75), 'furniture')
        elif kind < 0.8:  # sofa
            sx = rng.uniform(1.6, 2.4)
            b.box((x - sx / 2, y - 0.45, z), (x + sx / 2, y + 0.45, z + 0.8), 'furniture')
        else:  # plant: a pot and a crown
            b.add('cylinder', (0.25, 0.25, 0.5), 0.0, np.array([x, y, z]), 'furniture')
            crown = np.array([x, y, z + 0.9])
            b.add('ellipsoid', (0.5, 0.5, 0.6), 0.0, crown, 'foliage', lumpy=0.3)

    def _person(self, b: _Builder, x: float, y: float, z: float) -> None:
        rng = self.rng
        height = rng.uniform(1.55, 1.9)
        r = rng.uniform(0.16, 0.22)
        b.add(
            'cylinder',
            (r, r * 1.3, height - 0.25),
            rng.uniform(0, np.pi),
            np.array([x, y, z]),
            'person',
        )
        head = np.array([x, y, z + height - 0.22])
        b.add('ellipsoid', (0.1, 0.1, 0.12), 0.0, head, 'person')


# ---------------------------------------------------------------------------------------------
# Hand-held motion.


def _route(layout: BuildingLayout) -> tuple[np.ndarray, np.ndarray]:
    """One lap's waypoints ``(M, 3)`` (floor level) and each one's speed factor ``(M,)``."""
    L = layout
    H, hx, xs, hy, w = L.floor_height, L.hx, L.xs, L.hall[1] / 2, L.width / 2
    q = hy / 4
    up = [
        (xs - 1.5, 0, 0),
        (xs + 0.9, -1.0, 0),
        (xs + 1.5, -1.0, 0),
        (xs + 4.5, -1.0, H / 2),
        (xs + 5.7, -0.9, H / 2),
        (xs + 5.7, 0.9, H / 2),
        (xs + 4.5, 1.0, H / 2),
        (xs + 1.5, 1.0, H),
        (xs + 0.7, 0.5, H),
        (xs - 1.5, 0, H),
    ]
    xr = float(L.door_x()[L.doors // 2])
    room = [
        (xr + 1.4, 0, H),
        (xr, w - 0.3, H),
        (xr, w + 1.2, H),
        (xr + 0.7, w + 2.2, H),
        (xr - 0.7, w + 2.2, H),
        (xr, w + 1.2, H),
        (xr, w - 0.3, H),
        (xr - 1.4, 0, H),
    ]
    lounge = [
        (hx + 1.0, 0, H),
        (hx - 2.0, 1.6, H),
        (-hx + 2.0, 1.6, H),
        (-hx + 2.0, -1.6, H),
        (hx - 2.0, -1.6, H),
        (hx + 1.0, 0, H),
    ]
    west = [
        (hx - 1.0, 0, 0),
        (-hx + 1.0, 0, 0),
        (-xs + 2.6, 0, 0),
        (-xs + 1.6, 0.6, 0),
        (-xs + 1.2, 0, 0),
        (-xs + 1.6, -0.6, 0),
        (-xs + 2.6, 0, 0),
        (-hx - 1.0, 0, 0),
    ]
    points = [
        (0.0, -q, 0.0),
        (hx - 1.0, 0, 0),
        *up,
        *room,
        *lounge,
        (xs - 1.5, 0, H),
        *up[::-1],
        *west,
        (-hx + 1.5, -q / 2, 0.0),
        (0.0, -q, 0.0),
    ]
    pts = np.array(points, dtype=np.float64)
    pts = pts[np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])]
    return pts, np.where(pts[:, 0] > xs + 0.5, 0.55, 1.0)  # slower on the stairs


def _smooth(values: np.ndarray, window: int, passes: int = 2) -> np.ndarray:
    """A moving average along axis 0 (edge-padded), ``passes`` times."""
    kernel = np.ones(window) / window
    out = np.asarray(values, dtype=np.float64)
    for _ in range(passes):
        pad = np.pad(
            out, [(window // 2, window - 1 - window // 2)] + [(0, 0)] * (out.ndim - 1), mode='edge'
        )
        out = np.stack(
            [np.convolve(pad[:, a], kernel, 'valid') for a in range(out.shape[1])], axis=1
        )
    return out


class HandheldWalk:
    """A hand-held sensor carried around the building's route (see the module docstring).

    Args:
        layout: the building.
        duration: s of walking needed (laps repeat as often as that takes).
        seed: speeds, swings and sway.

    Attributes:
        max_yaw_rate: deg/s bound of the heading (90).
        tilt: deg bound of pitch and roll (15).
    """

    max_yaw_rate = 90.0
    max_yaw_accel = 360.0  # deg/s^2
    tilt = 15.0
    dt = 0.01

    def __init__(self, layout: BuildingLayout, duration: float, seed: int = 0) -> None:
        rng = np.random.default_rng([seed, 7])
        lap, factor = _route(layout)
        length = float(np.sum(np.linalg.norm(np.diff(lap, axis=0), axis=1)))
        laps = int(np.ceil((duration + 1.0) * 1.5 / length)) + 1  # at 1.5 m/s at most
        lap = np.concatenate([lap[:-1]] * laps + [lap[-1:]])  # laps joined before rounding
        factor = np.concatenate([factor[:-1]] * laps + [factor[-1:]])
        path, speed = self._path(lap, factor, rng)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        at_time = np.concatenate([[0.0], np.cumsum(np.diff(arc) / speed[:-1])])
        self.times = np.arange(0.0, duration + 2 * self.dt, self.dt)
        s = np.interp(self.times, at_time, arc)
        xyz = np.stack([np.interp(s, arc, path[:, a]) for a in range(3)], axis=1)
        self.walking_speed = np.interp(s, arc, speed)  # m/s along the route (no sway)
        heading = np.unwrap(np.arctan2(np.gradient(xyz[:, 1]), np.gradient(xyz[:, 0])))
        self.states = self._attitude(xyz, heading, rng)

    @staticmethod
    def _path(lap: np.ndarray, factor: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
        """The lap resampled every 2 cm and rounded (``(P, 3)``), and the speed there (m/s)."""
        seg = np.linalg.norm(np.diff(lap, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.arange(0.0, arc[-1], 0.02)
        pts = np.stack([np.interp(s, arc, lap[:, a]) for a in range(3)], axis=1)
        pts = _smooth(pts, 25)  # corners rounded over ~0.5 m
        base = rng.uniform(1.1, 1.4)
        wobble = 0.1 * np.sin(2 * np.pi * s / rng.uniform(20.0, 40.0) + rng.uniform(0, 6.3))
        v = np.clip(base + wobble, 1.0, 1.5) * np.interp(s, arc, factor)
        d1 = np.gradient(pts[:, :2], axis=0) / 0.02
        d2 = np.gradient(d1, axis=0) / 0.02
        curv = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(
            np.linalg.norm(d1, axis=1) ** 3, 1e-9
        )
        v = np.minimum(v, np.sqrt(0.8 / np.maximum(curv, 1e-6)))  # slower in corners
        v = np.maximum(_smooth(v[:, None], 101)[:, 0], 0.3)
        return pts, v

    def _attitude(self, xyz: np.ndarray, heading: np.ndarray, rng) -> np.ndarray:
        """``(T, 6)`` x, y, z, yaw, pitch, roll (rad) of the sensor at ``self.times``."""
        t = self.times
        f = rng.uniform([0.12, 0.45], [0.25, 0.7])
        ph = rng.uniform(0, 2 * np.pi, 8)
        target = heading + np.radians(25.0) * np.sin(2 * np.pi * f[0] * t + ph[0])
        target += np.radians(12.0) * np.sin(2 * np.pi * f[1] * t + ph[1])
        look_at = rng.uniform(3.0, 8.0)
        while look_at < t[-1]:  # looking around: a fast turn to one side and back
            span = rng.uniform(1.2, 2.0)
            tau = np.clip((t - look_at) / span, 0.0, 1.0)
            target += (
                np.radians(rng.choice([-1, 1]) * rng.uniform(50, 80)) * np.sin(np.pi * tau) ** 2
            )
            look_at += span + rng.uniform(6.0, 14.0)
        yaw = np.empty_like(t)
        yaw[0], rate = target[0], 0.0
        w_max, a_max = np.radians(self.max_yaw_rate), np.radians(self.max_yaw_accel)
        target_rate = np.gradient(target, self.dt)
        for k in range(1, len(t)):  # follow the target, rate and acceleration limited
            want = float(target_rate[k]) + 3.0 * float(target[k] - yaw[k - 1])
            want = min(max(want, -w_max), w_max)
            step = a_max * self.dt
            rate = min(max(rate + min(max(want - rate, -step), step), -w_max), w_max)
            yaw[k] = yaw[k - 1] + rate * self.dt
        gait = 2 * np.pi * rng.uniform(1.7, 2.0) * t  # two steps per gait cycle
        pitch = np.radians(
            8.0 * np.sin(2 * np.pi * 0.21 * t + ph[2])
            + 5.0 * np.sin(2 * np.pi * 0.53 * t + ph[3])
            + 2.0 * np.sin(gait + ph[4])
        )
        roll = np.radians(
            8.0 * np.sin(2 * np.pi * 0.17 * t + ph[5])
            + 5.0 * np.sin(2 * np.pi * 0.61 * t + ph[6])
            + 2.0 * np.sin(gait / 2 + ph[7])
        )
        fwd = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        left = np.stack([-fwd[:, 1], fwd[:, 0]], axis=1)
        out = np.empty((len(t), 6))
        out[:, :2] = xyz[:, :2] + 0.03 * np.sin(gait)[:, None] * fwd
        out[:, :2] += 0.04 * np.sin(gait / 2)[:, None] * left
        out[:, 2] = xyz[:, 2] + HAND_HEIGHT + 0.025 * np.sin(gait + 1.0)
        out[:, 3], out[:, 4], out[:, 5] = yaw, pitch, roll
        return out

    def __call__(self, times: np.ndarray) -> np.ndarray:
        """Sensor poses ``(K, 4, 4)`` ``T_w_velo`` at ``times`` (K,) s."""
        times = np.asarray(times, dtype=np.float64)
        if times.size and (times.max() > self.times[-1] + 1e-9 or times.min() < -1e-9):
            raise DataError(f'the walk covers 0-{self.times[-1]:.2f} s, not {times.max():.2f} s')
        s = np.stack([np.interp(times, self.times, self.states[:, a]) for a in range(6)], 1)
        return _poses(s)

    def rates(self) -> dict[str, np.ndarray]:
        """Yaw rate (deg/s), pitch and roll (deg), walking speed (m/s) at ``self.times``."""
        return {
            'yaw_rate': np.degrees(np.gradient(self.states[:, 3], self.dt)),
            'pitch': np.degrees(self.states[:, 4]),
            'roll': np.degrees(self.states[:, 5]),
            'walking_speed': self.walking_speed,
        }


def _poses(s: np.ndarray) -> np.ndarray:
    """``(K, 6)`` x, y, z, yaw, pitch, roll -> ``(K, 4, 4)`` (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    cy, sy = np.cos(s[:, 3]), np.sin(s[:, 3])
    cp, sp = np.cos(s[:, 4]), np.sin(s[:, 4])
    cr, sr = np.cos(s[:, 5]), np.sin(s[:, 5])
    out = np.tile(np.eye(4), (len(s), 1, 1))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = (
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
    )
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = (
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
    )
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = -sp, cp * sr, cp * cr
    out[:, :3, 3] = s[:, :3]
    return out


def walk_for(
    layout: BuildingLayout, seed: int, duration: float
) -> Callable[[np.ndarray], np.ndarray]:
    """The hand-held walk as a pose function (``times (K,)`` -> ``(K, 4, 4)``)."""
    return HandheldWalk(layout, duration, seed)

"""A KITTI-like spinning-lidar simulator over procedural street scenes (HDL-64E by default).

One ``Scene`` is built along a trajectory (a street that follows the path: ground with a gentle
slope, curbs and sidewalks, facades with recesses, parked cars, poles, signs, trees, bushes,
hedges, fences, open areas), then any number of scans are ray cast through it with Open3D's
``RaycastingScene`` (Embree; all rays of a scan in one batched call). ``simulate_sequence`` writes
KITTI's odometry layout, which ``relato_lab.data.kitti.KittiSequence`` reads unchanged.

Frames: the simulator works in a world frame with z up; sensor poses ``T_w_velo`` map velodyne
coordinates (x forward, y left, z up) into it. ``poses.txt`` holds camera-0 poses written with
KITTI's real ``Tr`` exactly like KITTI: ``P_k = Tr @ inv(T_w_velo_0) @ T_w_velo_k @ inv(Tr)``, so
``inv(Tr) @ inv(P_i) @ P_j @ Tr`` is the simulated motion ``T_i_j``.

Sensors: ``relato_lab.data.sensors`` (``SENSORS``: HDL-64E, HDL-32E, VLP-16, Ouster OS0/OS1/OS2).

Rolling acquisition (``rolling=True``): every column of a scan fires at its own time within
the revolution (``LidarModel.column_times``: clockwise from the scan's start azimuth, one
revolution in ``1 / rotation_hz`` s) and the sensor moves along the trajectory meanwhile (its
pose interpolated at each column's time). As a driver does, every point is written in the sensor
frame *at its own firing time* (the scan is distorted by the motion); the scan's stamp, its pose
in ``poses.txt`` and the reference of the per-point times are the scan's start (frame ``k`` at
``k / hz``). ``simulate_sequence`` then writes each scan's per-point times next to it:
``point_times/NNNNNN.npy``, float32 seconds after the stamp, one per point of
``velodyne/NNNNNN.bin``, and ``sensor.json`` (the model and the conventions).
Without it (the default of the Python API) every point of a scan is taken at its stamp.

Example:
    >>> sim = SceneSimulator(seed=3, trajectory='drive', frames=50)  # doctest: +SKIP
    >>> scan_i, scan_j, T_i_j = sim.pair(10, 15)  # doctest: +SKIP
    >>> simulate_sequence('out', frames=20, seed=3)  # doctest: +SKIP
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relato_core.errors import DataError
from relato_core.geometry import rot_z
from relato_lab.data.kitti import POINT_TIMES_DIR, SENSOR_FILE, read_poses, write_poses
from relato_lab.data.sensors import HDL64E, SENSORS, LidarModel, sensor_model

__all__ = [
    'HDL64E',
    'KITTI_TR',
    'KITTI_P',
    'MAX_YAW_ACCEL',
    'SCENES',
    'SENSORS',
    'LidarModel',
    'RayScene',
    'Scene',
    'SceneSimulator',
    'TRAJECTORIES',
    'make_trajectory',
    'poses_from_kitti_file',
    'sensor_info',
    'sensor_model',
    'simulate_sequence',
    'write_calib',
]

# KITTI odometry sequence 00 calibration (calib.txt), velodyne -> camera 0, 3x4 row-major.
# Calibration constants only; no KITTI scans are embedded anywhere.
KITTI_TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# The four camera projection matrices of the same calib.txt (3x4 each).
KITTI_P = {
    'P0': [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    'P1': [718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    'P2': [
        718.856,
        0.0,
        607.1928,
        45.38225,
        0.0,
        718.856,
        185.2157,
        -0.1130887,
        0.0,
        0.0,
        1.0,
        0.003779761,
    ],
    'P3': [
        718.856,
        0.0,
        607.1928,
        -337.2877,
        0.0,
        718.856,
        185.2157,
        2.369057,
        0.0,
        0.0,
        1.0,
        0.004915215,
    ],
}

TRAJECTORIES = ('straight', 'turns', 'spin', 'drive', 'turns-step', 'drive-step')
SCENES = ('street', 'building')


# ---------------------------------------------------------------------------------------------
# Trajectories: (K, 4, 4) velodyne poses T_w_velo at times k / hz.


# the steepest change of yaw rate of the generated street trajectories (rad/s^2): a driver
# turning the wheel into a 15 m curve at 8 m/s in about a second; ``-step`` kinds have none
MAX_YAW_ACCEL = 0.5


def _segments(
    kind: str, travel: float, speed: float, rng: np.random.Generator
) -> list[tuple[float, float, float]]:
    """The path's segments ``(arc length m, curvature 1/m, target speed m/s)`` for ``travel``
    m. Smooth ``'turns'`` fit their straights to the travel (a turn comes within the first
    fifth of it); ``'turns-step'`` keeps 40-90 m straights."""
    base, smooth = kind.removesuffix('-step'), not kind.endswith('-step')
    segments: list[tuple[float, float, float]] = []
    total = 0.0
    needed = travel * 1.5 + 50.0
    while total < needed:
        if base == 'straight':
            seg = (needed, 0.0, speed)
        elif base == 'turns':
            radius = rng.uniform(10.0, 20.0)
            if not segments or segments[-1][1] != 0.0:
                straight = rng.uniform(40.0, 90.0)
                if smooth:
                    straight = min(straight, max(3.0, 0.15 * travel))
                seg = (straight, 0.0, speed)
            else:
                seg = (radius * np.pi / 2, rng.choice([-1.0, 1.0]) / radius, speed)
        elif base == 'drive':
            roll = rng.random()
            target = speed * rng.uniform(0.6, 1.25)
            if roll < 0.4:
                seg = (rng.uniform(30.0, 120.0), 0.0, target)
            elif roll < 0.8:
                radius = rng.uniform(15.0, 80.0)
                angle = np.radians(rng.uniform(20.0, 100.0))
                seg = (radius * angle, rng.choice([-1.0, 1.0]) / radius, min(target, speed))
            elif roll < 0.9 and segments:
                seg = (rng.uniform(3.0, 12.0), 0.0, 0.0)  # stop (arc = seconds standing)
            else:
                radius = rng.uniform(8.0, 14.0)
                seg = (radius * np.pi / 2, rng.choice([-1.0, 1.0]) / radius, 0.6 * speed)
        else:
            raise DataError(f'unknown trajectory {kind!r}; use one of {TRAJECTORIES} or a file')
        segments.append(seg)
        total += seg[0]
    return segments


def _planar_path(
    kind: str, duration: float, speed: float, spin_rate: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Integrate a unicycle path. Returns times ``(T,)`` and states ``(T, 3)`` x, y, yaw.

    The yaw rate follows each segment's ``curvature * speed`` changing by at most
    ``MAX_YAW_ACCEL`` (continuous curvature, as a steered vehicle); ``-step`` kinds jump to it
    at once (an infinite steering rate: a stress case for deskewing and prediction).
    """
    dt = 0.01
    steps = int(np.ceil(duration / dt)) + 2
    times = np.arange(steps) * dt
    if kind == 'spin':
        yaw = np.radians(spin_rate) * times
        return times, np.stack([np.zeros(steps), np.zeros(steps), yaw], axis=1)
    segments = _segments(kind, speed * duration, speed, rng)
    smooth = not kind.endswith('-step')
    state = np.zeros((steps, 3))
    x = y = yaw = rate = 0.0
    v = speed
    seg_i, seg_done = 0, 0.0
    accel = 1.5  # m/s^2
    max_change = MAX_YAW_ACCEL * dt
    for k in range(steps):
        state[k] = x, y, yaw
        length, curvature, target = segments[min(seg_i, len(segments) - 1)]
        if target == 0.0:  # standing: brake, wait, go on
            v = max(0.0, v - accel * 2 * dt)
            seg_done += dt
        else:
            v += float(np.clip(target - v, -accel * dt, accel * dt))
            seg_done += v * dt
        x += v * np.cos(yaw) * dt
        y += v * np.sin(yaw) * dt
        wanted = curvature * v
        rate = rate + min(max(wanted - rate, -max_change), max_change) if smooth else wanted
        yaw += rate * dt
        if seg_done >= length:
            seg_i, seg_done = seg_i + 1, 0.0
    return times, state


@dataclass(frozen=True)
class _Terrain:
    """Gentle base slope of generated trajectories: h(x, y) = a x + b y + c sin(w . p + phi)."""

    a: float
    b: float
    c: float
    w: tuple[float, float]
    phi: float

    @classmethod
    def random(cls, rng: np.random.Generator) -> _Terrain:
        direction = rng.uniform(0, 2 * np.pi)
        wavelength = rng.uniform(150.0, 300.0)
        w = 2 * np.pi / wavelength * np.array([np.cos(direction), np.sin(direction)])
        return cls(
            rng.uniform(-0.015, 0.015),
            rng.uniform(-0.015, 0.015),
            rng.uniform(0.0, 1.0),
            (float(w[0]), float(w[1])),
            rng.uniform(0, 2 * np.pi),
        )

    def height(self, xy: np.ndarray) -> np.ndarray:
        arg = xy @ np.array(self.w) + self.phi
        return self.a * xy[:, 0] + self.b * xy[:, 1] + self.c * (np.sin(arg) - np.sin(self.phi))

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        arg = xy @ np.array(self.w) + self.phi
        return np.array([self.a, self.b]) + self.c * np.cos(arg)[:, None] * np.array(self.w)


def _vehicle_path(
    kind: str,
    frames: int,
    hz: float,
    speed: float,
    seed: int,
    spin_rate: float,
    sensor_height: float,
    margin_s: float = 0.0,
) -> Callable[[np.ndarray], np.ndarray]:
    """The vehicle's pose as a function of time: ``times (K,)`` s -> ``(K, 4, 4)`` ``T_w_velo``.

    Generated paths cover ``(frames - 1) / hz + margin_s`` seconds (the margin: the last scan's
    revolution under rolling acquisition); a pose file covers what it holds.
    """
    if frames < 1 or hz <= 0:
        raise DataError('frames must be >= 1 and hz > 0')
    if kind not in TRAJECTORIES:
        if not Path(kind).is_file():
            raise DataError(
                f'unknown trajectory {kind!r}: neither one of {TRAJECTORIES} nor a file'
            )
        cam = read_poses(kind)
        return lambda times: _resample_kitti_poses(cam, times, kind)
    rng = np.random.default_rng([seed, 0])
    terrain = _Terrain.random(rng)
    duration = float((frames - 1) / hz) + margin_s
    path_t, state = _planar_path(kind, duration, speed, spin_rate, rng)

    def vehicle_at(times: np.ndarray) -> np.ndarray:
        x = np.interp(times, path_t, state[:, 0])
        y = np.interp(times, path_t, state[:, 1])
        yaw = np.interp(times, path_t, state[:, 2])
        xy = np.stack([x, y], axis=1)
        z = terrain.height(xy) + sensor_height
        slope = np.sum(terrain.gradient(xy) * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=1)
        vehicle = np.tile(np.eye(4), (len(times), 1, 1))
        fwd = np.stack([np.cos(yaw), np.sin(yaw), slope], axis=1)
        fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
        left = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros(len(times))], axis=1)
        vehicle[:, :3, 0] = fwd
        vehicle[:, :3, 1] = left
        vehicle[:, :3, 2] = np.cross(fwd, left)
        vehicle[:, :3, 3] = np.stack([x, y, z], axis=1)
        return vehicle

    return vehicle_at


def _rot_z_many(angles: np.ndarray) -> np.ndarray:
    """``(K, 4, 4)`` rotations about z by ``angles`` (K,) radians."""
    out = np.tile(np.eye(4), (len(angles), 1, 1))
    c, s = np.cos(angles), np.sin(angles)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    return out


def make_trajectory(
    kind: str,
    frames: int,
    hz: float = 10.0,
    speed: float = 8.0,
    seed: int = 0,
    yaw_per_scan: float = 0.0,
    spin_rate: float = 36.0,
    sensor_height: float = 1.73,
) -> tuple[np.ndarray, np.ndarray]:
    """Generate velodyne poses along a synthetic or replayed trajectory.

    Args:
        kind: ``'straight'``, ``'turns'``, ``'spin'``, ``'drive'`` (steered smoothly: continuous
            curvature, yaw acceleration at most ``MAX_YAW_ACCEL``), ``'turns-step'`` and
            ``'drive-step'`` (the yaw rate jumps at every segment: a stress case) or a KITTI
            pose file path.
        frames: number of scans.
        hz: scan rate; scans are taken every ``1 / hz`` s along the trajectory.
        speed: m/s of generated trajectories (``'drive'`` varies around it and stops now and then).
        seed: randomizes turns, speeds and the terrain slope.
        yaw_per_scan: degrees; the sensor heading gains this much per scan on top of the path.
        spin_rate: deg/s of the ``'spin'`` trajectory (vehicle turning in place).
        sensor_height: m above the ground (generated trajectories follow the terrain).

    Returns:
        ``(sensor_poses, vehicle_poses)``, both ``(frames, 4, 4)`` ``T_w_velo``; the vehicle
        poses lack the extra yaw (the scene is built along them).

    Raises:
        DataError: unknown kind, unreadable pose file, or too few poses in it.
    """
    vehicle_at = _vehicle_path(kind, frames, hz, speed, seed, spin_rate, sensor_height)
    return _frame_poses(vehicle_at, frames, hz, yaw_per_scan)


def _frame_poses(
    vehicle_at: Callable[[np.ndarray], np.ndarray], frames: int, hz: float, yaw_per_scan: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(sensor, vehicle)`` poses ``(frames, 4, 4)`` at the scans' stamps ``k / hz``."""
    vehicle = vehicle_at(np.arange(frames) / hz)
    extra = np.stack([rot_z(np.radians(yaw_per_scan) * k) for k in range(frames)])
    return vehicle @ extra, vehicle


def poses_from_kitti_file(
    path: str | Path, times: np.ndarray, Tr: np.ndarray = KITTI_TR, file_hz: float = 10.0
) -> np.ndarray:
    """Velodyne poses from a KITTI camera-0 pose file, resampled at ``times``.

    Args:
        path: ``poses/NN.txt`` (3x4 per line, camera-0 frame, ``file_hz`` Hz).
        times: ``(K,)`` seconds from the first pose.
        Tr: velodyne -> camera 0 (KITTI's own by default).
        file_hz: rate of the pose file.

    Returns:
        ``(K, 4, 4)`` ``T_w_velo`` with ``w`` = the first pose's velodyne frame.

    Raises:
        DataError: unreadable file, or the times run past its end.
    """
    return _resample_kitti_poses(read_poses(path), times, path, Tr, file_hz)


def _resample_kitti_poses(
    cam: np.ndarray,
    times: np.ndarray,
    path: str | Path,
    Tr: np.ndarray = KITTI_TR,
    file_hz: float = 10.0,
) -> np.ndarray:
    """``poses_from_kitti_file`` on poses already read (``cam`` ``(F, 4, 4)``)."""
    from scipy.spatial.transform import Rotation, Slerp

    if len(cam) < 2:
        raise DataError(f'{path}: needs at least 2 poses')
    Tr_inv = np.linalg.inv(Tr)
    velo = Tr_inv @ np.linalg.inv(cam[0]) @ cam @ Tr
    index = np.asarray(times, dtype=np.float64) * file_hz
    if index.max() > len(cam) - 1 + 1e-9:
        raise DataError(
            f'{path}: {len(cam)} poses at {file_hz} Hz cover {(len(cam) - 1) / file_hz:.1f} s, '
            f'{index.max() / file_hz:.1f} s requested (fewer frames or a higher --hz; rolling '
            'acquisition needs one scan period more)'
        )
    # re-orthonormalize (Tr's rows are rounded) before interpolating rotations
    u, _, vt = np.linalg.svd(velo[:, :3, :3])
    rot = Rotation.from_matrix(u @ vt)
    slerp = Slerp(np.arange(len(cam), dtype=np.float64), rot)
    index = np.clip(index, 0, len(cam) - 1)
    out = np.tile(np.eye(4), (len(index), 1, 1))
    out[:, :3, :3] = slerp(index).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(index, np.arange(len(cam)), velo[:, axis, 3])
    # at the file's own frames keep its poses exactly (re-read with Tr they give the file back)
    exact = np.abs(index - np.round(index)) < 1e-9
    out[exact] = velo[np.round(index[exact]).astype(int)]
    return out


# ---------------------------------------------------------------------------------------------
# Scenes.

# name -> (reflectance, per-object spread, range-noise scale, extra dropout, penetration m)
# penetration: mean depth (exponential) a return reaches behind the surface (leaves, grass)
_MATERIALS: dict[str, tuple[float, float, float, float, float]] = {
    'road': (0.30, 0.04, 1.0, 0.0, 0.0),
    'sidewalk': (0.36, 0.04, 1.0, 0.0, 0.0),
    'terrain': (0.40, 0.06, 1.5, 0.02, 0.02),
    'facade': (0.36, 0.12, 1.0, 0.0, 0.0),
    'car': (0.25, 0.15, 1.0, 0.05, 0.0),
    'metal': (0.40, 0.08, 1.0, 0.05, 0.0),
    'sign': (0.90, 0.05, 1.0, 0.0, 0.0),
    'trunk': (0.30, 0.05, 1.5, 0.05, 0.0),
    'foliage': (0.40, 0.08, 2.0, 0.25, 0.35),
    'fence': (0.30, 0.08, 1.0, 0.10, 0.0),
    # indoors (relato_lab.data.building); glass is see-through there except near its normal
    'wall': (0.45, 0.08, 1.0, 0.0, 0.0),
    'floor': (0.30, 0.05, 1.0, 0.0, 0.0),
    'door': (0.35, 0.10, 1.0, 0.0, 0.0),
    'glass': (0.08, 0.02, 1.0, 0.0, 0.0),
    'furniture': (0.40, 0.15, 1.0, 0.02, 0.0),
    'person': (0.25, 0.10, 1.5, 0.05, 0.0),
}


def _unit_meshes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    box.translate((-0.5, -0.5, 0.0))
    cyl = o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=10)
    cyl.translate((0.0, 0.0, 0.5))
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=10)
    return {
        name: (np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, np.int64))
        for name, m in (('box', box), ('cylinder', cyl), ('ellipsoid', sphere))
    }


@dataclass
class _MeshBuilder:
    """Collects placed primitives into one triangle soup with per-triangle material values."""

    units: dict[str, tuple[np.ndarray, np.ndarray]]
    rng: np.random.Generator
    vertices: list[np.ndarray] = field(default_factory=list)
    triangles: list[np.ndarray] = field(default_factory=list)
    materials: list[np.ndarray] = field(default_factory=list)  # (F, 4) refl noise drop depth
    count: int = 0

    def add(
        self,
        shape: str,
        size: tuple[float, float, float],
        yaw: float,
        base: np.ndarray,
        material: str,
        reflectance: float | None = None,
        lumpy: float = 0.0,
        texture: float = 0.03,
    ) -> None:
        """Place a unit shape scaled by ``size`` (x, y, z extents; radii for round shapes).

        ``lumpy`` > 0 pushes each vertex in or out by up to that fraction (foliage).
        """
        verts, tris = self.units[shape]
        if lumpy > 0.0:
            verts = verts * (1.0 + lumpy * self.rng.uniform(-1.0, 1.0, (len(verts), 1)))
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        verts = (verts * np.asarray(size)) @ R.T + base
        self.add_mesh(verts, tris, material, reflectance, texture)

    def add_mesh(
        self,
        verts: np.ndarray,
        tris: np.ndarray,
        material: str,
        reflectance: float | None = None,
        texture: float = 0.03,
    ) -> None:
        refl, spread, noise, drop, depth = _MATERIALS[material]
        if reflectance is None:
            reflectance = refl + spread * self.rng.standard_normal()
        per_tri = np.empty((len(tris), 4), dtype=np.float32)
        per_tri[:, 0] = np.clip(
            reflectance + texture * self.rng.standard_normal(len(tris)), 0.02, 1
        )
        per_tri[:, 1] = noise
        per_tri[:, 2] = drop
        per_tri[:, 3] = depth
        self.vertices.append(np.asarray(verts, dtype=np.float32))
        self.triangles.append(np.asarray(tris, dtype=np.int64) + self.count)
        self.materials.append(per_tri)
        self.count += len(verts)


class RayScene:
    """A triangle soup with per-triangle materials, ray cast like a spinning lidar.

    Subclasses (the street ``Scene``, ``relato_lab.data.building.BuildingScene``) set
    ``vertices (V, 3)``, ``triangles (F, 3)``, ``materials (F, 4)`` (reflectance, range-noise
    scale, extra dropout, penetration depth) and ``_scene`` (an Open3D ``RaycastingScene``).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    materials: np.ndarray
    _scene: object

    def cast(self, origins: np.ndarray, directions: np.ndarray, threads: int = 0) -> dict:
        """Cast rays; returns ``t_hit (R,)``, ``primitive_ids (R,)``, ``normals (R, 3)``."""
        import open3d as o3d

        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        result = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
        return {
            't_hit': result['t_hit'].numpy(),
            'primitive_ids': result['primitive_ids'].numpy(),
            'normals': result['primitive_normals'].numpy(),
        }

    def scan(
        self,
        pose: np.ndarray,
        sensor: LidarModel,
        rng: np.random.Generator,
        motion: Callable[[np.ndarray], np.ndarray] | None = None,
        return_times: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Simulate one revolution whose stamp (start) is at ``pose``.

        Args:
            pose: ``(4, 4)`` ``T_w_velo`` at the scan's stamp.
            sensor: the sensor model.
            rng: noise, dropout and firing phase.
            motion: rolling acquisition: ``times (C,)`` s after the stamp -> ``(C, 4, 4)``
                sensor poses then, in the sensor frame at the stamp; every column is cast from
                its own pose. None: every ray from ``pose`` (the scan takes no time).
            return_times: also return each point's firing time.

        Returns:
            ``(N, 4)`` float32 x, y, z (sensor frame at each point's firing time), reflectance in
            [0, 1]; with ``return_times`` also ``(N,)`` float32 seconds after the stamp (zeros
            without ``motion``).
        """
        pose = np.asarray(pose, dtype=np.float64)
        phase = rng.uniform(0.0, 2 * np.pi / sensor.azimuth_steps)
        local = sensor.directions(phase)
        columns = sensor.azimuth_steps
        column_times = np.zeros(columns)
        if motion is None:
            world = local @ pose[:3, :3].T.astype(np.float32)
            origins = np.broadcast_to(pose[:3, 3].astype(np.float32), world.shape)
        else:
            column_times = sensor.column_times(phase)
            at = pose @ np.asarray(motion(column_times), dtype=np.float64)  # (C, 4, 4)
            rings = len(sensor.elevations_deg)
            rot = at[:, :3, :3].astype(np.float32)
            world = np.einsum('cij,rcj->rci', rot, local.reshape(rings, columns, 3))
            world = np.ascontiguousarray(world.reshape(-1, 3))
            origins = np.broadcast_to(at[None, :, :3, 3].astype(np.float32), (rings, columns, 3))
            origins = origins.reshape(-1, 3)
        hit = self.cast(origins, world, sensor.threads)
        t = hit['t_hit']
        ok = np.isfinite(t) & (t < sensor.max_range) & (t > sensor.min_range)
        idx = np.nonzero(ok)[0]
        t = t[idx]
        mat = self.materials[hit['primitive_ids'][idx]]
        frac = t / sensor.max_range
        p_drop = sensor.dropout + mat[:, 2] + 0.3 * frac**2
        keep = rng.random(len(idx)) >= p_drop
        idx, t, mat, frac = idx[keep], t[keep], mat[keep], frac[keep]
        rng_noise = rng.standard_normal(len(idx)).astype(np.float32)
        r = t + sensor.range_noise * mat[:, 1] * rng_noise
        r += mat[:, 3] * rng.standard_exponential(len(idx), dtype=np.float32)
        inside = (r < sensor.max_range) & (r > sensor.min_range)
        idx, r, mat, frac = idx[inside], r[inside], mat[inside], frac[inside]
        cos_inc = np.abs(np.sum(hit['normals'][idx] * world[idx], axis=1))
        refl = mat[:, 0] * (0.75 + 0.25 * cos_inc) * (1.0 - 0.2 * frac)
        refl = refl + 0.02 * rng.standard_normal(len(idx)).astype(np.float32)
        out = np.empty((len(idx), 4), dtype=np.float32)
        out[:, :3] = local[idx] * r[:, None]
        out[:, 3] = np.round(np.clip(refl, 0.0, 0.99), 2)
        if return_times:
            return out, column_times[idx % columns].astype(np.float32)
        return out


class Scene(RayScene):
    """A procedural street scene built along a trajectory, ready for ray casting.

    Args:
        vehicle_poses: ``(K, 4, 4)`` ``T_w_velo`` the street follows (the sensor is
            ``sensor_height`` above the ground beneath each pose).
        seed: randomizes the layout.
        sensor_height: m.
        margin: m of ground around the street (the range that can be seen).
        ground_step: m; ground grid spacing (curbs are as sharp as this).
        extension: m of street added before the first and after the last pose.

    Attributes:
        num_triangles: triangles in the scene.
        half_width: m, half the road width (curb to curb).
    """

    def __init__(
        self,
        vehicle_poses: np.ndarray,
        seed: int = 0,
        sensor_height: float = 1.73,
        margin: float = 90.0,
        ground_step: float = 0.5,
        extension: float = 100.0,
    ) -> None:
        import open3d as o3d
        from scipy.spatial import cKDTree

        poses = np.asarray(vehicle_poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 1:
            raise DataError(f'vehicle_poses must be (K, 4, 4), got {poses.shape}')
        rng = np.random.default_rng([seed, 1])
        self.rng = rng
        self.half_width = rng.uniform(4.5, 7.5)
        self.sidewalk = rng.uniform(1.8, 4.0)
        self.curb = rng.uniform(0.10, 0.18)
        self._undulation = (rng.uniform(0.2, 1.0), rng.uniform(25, 70), rng.uniform(25, 70))
        self._phase = rng.uniform(0, 2 * np.pi, 2)

        # ground heights beneath the trajectory, for interpolation anywhere
        ground_pts = poses[:, :3, 3] - np.array([0.0, 0.0, sensor_height])
        keep = _thin(ground_pts[:, :2], 0.5)
        self._gxy, self._gz = ground_pts[keep, :2], ground_pts[keep, 2]
        self._gtree = cKDTree(self._gxy)

        # the street polyline: path with straight extensions, resampled at 0.5 m
        self.street, self.tangent = _street_polyline(poses, self._gxy, extension, 0.5)
        self._stree = cKDTree(self.street)

        builder = _MeshBuilder(_unit_meshes(), rng)
        self._build_ground(builder, margin, ground_step)
        self._build_objects(builder)
        self.vertices = np.concatenate(builder.vertices)
        self.triangles = np.concatenate(builder.triangles).astype(np.uint32)
        self.materials = np.concatenate(builder.materials)
        self.num_triangles = len(self.triangles)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))

    # -- ground ------------------------------------------------------------------------------

    def street_distance(self, xy: np.ndarray, upper: float = np.inf) -> np.ndarray:
        """Distance ``(N,)`` of points ``(N, 2)`` to the street's centre line (``inf`` past
        ``upper``)."""
        return self._stree.query(xy, k=1, distance_upper_bound=upper)[0]

    def ground_height(self, xy: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """Ground height ``(N,)`` at ``(N, 2)``: path heights + curb/sidewalk + off-road relief.

        ``d``: the points' street distances when already known.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        k = min(6, len(self._gxy))
        dist, idx = self._gtree.query(xy, k=k)
        dist, idx = dist.reshape(len(xy), k), idx.reshape(len(xy), k)
        w = 1.0 / (dist + 0.5) ** 2
        base = np.sum(w * self._gz[idx], axis=1) / np.sum(w, axis=1)
        d = self.street_distance(xy) if d is None else d
        curb = self.curb * np.clip((d - self.half_width) / 0.2 + 0.5, 0.0, 1.0)
        camber = -0.02 * np.minimum(d, self.half_width)  # roads drain to the curbs
        amp, lx, ly = self._undulation
        edge = self.half_width + self.sidewalk + 3.0
        ramp = np.clip((d - edge) / 15.0, 0.0, 1.0) ** 2
        relief = np.sin(xy[:, 0] / lx + self._phase[0]) * np.sin(xy[:, 1] / ly + self._phase[1])
        return base + curb + camber + amp * ramp * relief

    def _build_ground(self, builder: _MeshBuilder, margin: float, step: float) -> None:
        lo = self.street.min(axis=0) - margin
        hi = self.street.max(axis=0) + margin
        nx = int(np.ceil((hi[0] - lo[0]) / step)) + 1
        ny = int(np.ceil((hi[1] - lo[1]) / step)) + 1
        gx, gy = np.meshgrid(lo[0] + step * np.arange(nx), lo[1] + step * np.arange(ny))
        xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
        d = self.street_distance(xy, upper=margin + 2 * step)
        near = np.isfinite(d)
        z = np.zeros(len(xy))  # vertices off the kept cells stay unused (never NaN: BVH)
        z[near] = self.ground_height(xy[near], d[near])
        rough = np.where(d > self.half_width + self.sidewalk, 0.04, 0.008)  # grass vs paving
        z += rough * self.rng.standard_normal(len(z))
        cell = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None]).ravel()
        quads = np.stack([cell, cell + 1, cell + nx + 1, cell + nx], axis=1)
        quads = quads[np.all(near[quads], axis=1)]
        tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        verts = np.concatenate([xy, z[:, None]], axis=1)
        centre_d = d[tris].mean(axis=1)
        kinds = np.where(
            centre_d < self.half_width,
            0,
            np.where(centre_d < self.half_width + self.sidewalk, 1, 2),
        )
        for value, material in enumerate(('road', 'sidewalk', 'terrain')):
            sel = tris[kinds == value]
            if len(sel):
                used, local = np.unique(sel, return_inverse=True)
                builder.add_mesh(verts[used], local.reshape(-1, 3), material, texture=0.04)

    # -- objects -----------------------------------------------------------------------------

    def _local(self, s_index: int, side: float, offset: float, along: float = 0.0):
        i = int(np.clip(s_index, 0, len(self.street) - 1))
        t = self.tangent[i]
        n = np.array([-t[1], t[0]]) * side
        xy = self.street[i] + n * offset + t * along
        return xy, float(np.arctan2(t[1], t[0])), n

    def _clear(self, xy: np.ndarray, yaw: float, length: float, width: float, min_d: float):
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[a, b] for a in (-0.5, 0.0, 0.5) for b in (-0.5, 0.0, 0.5)])
        pts = xy + (corners * [length, width]) @ np.array([[c, s], [-s, c]])
        return bool(np.all(self.street_distance(pts) >= min_d))

    def _base(self, xy: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[a, b] for a in (-0.5, 0.5) for b in (-0.5, 0.5)] + [[0.0, 0.0]])
        pts = xy + (corners * [length, width]) @ np.array([[c, s], [-s, c]])
        return np.array([xy[0], xy[1], self.ground_height(pts).min() - 0.05])

    def _build_objects(self, b: _MeshBuilder) -> None:
        rng = self.rng
        hw, sw = self.half_width, self.sidewalk
        step = 0.5
        n = len(self.street)
        for side in (1.0, -1.0):
            i = 0
            while i < n:
                zone_len = int(rng.uniform(15, 50) / step)
                kind = rng.choice(
                    ['buildings', 'trees', 'fence', 'hedge', 'open'],
                    p=[0.36, 0.22, 0.08, 0.24, 0.10],
                )
                self._zone(b, kind, i, i + zone_len, side)
                if kind != 'open' and rng.random() < 0.7:
                    self._parked_cars(b, i, i + zone_len, side)
                self._clutter(b, i, i + zone_len, side)
                i += zone_len
            # street furniture along the whole side
            i = int(rng.uniform(0, 30) / step)
            while i < n:
                xy, yaw, nrm = self._local(i, side, hw + 0.45)
                if self._clear(xy, yaw, 0.4, 0.4, hw + 0.2):
                    base = self._base(xy, yaw, 0.3, 0.3)
                    if rng.random() < 0.7:
                        height = rng.uniform(5.0, 9.0)
                        radius = rng.uniform(0.08, 0.16)
                        b.add('cylinder', (radius, radius, height), 0.0, base, 'metal')
                        arm_yaw = float(np.arctan2(-nrm[1], -nrm[0]))
                        arm = base + np.array([-nrm[0], -nrm[1], 0.0]) * 0.9
                        arm[2] += height - 0.2
                        b.add('box', (1.8, 0.12, 0.12), arm_yaw, arm, 'metal')
                    else:
                        b.add('cylinder', (0.04, 0.04, 2.6), 0.0, base, 'metal')
                        plate = base + np.array([0.0, 0.0, 2.0])
                        b.add('box', (0.05, 0.7, 0.7), yaw, plate, 'sign')
                i += int(rng.uniform(18, 45) / step)
            # trees and bushes behind the first row
            i = int(rng.uniform(0, 10) / step)
            while i < n:
                xy, yaw, _ = self._local(i, side, hw + sw + rng.uniform(6.0, 25.0))
                if self._clear(xy, yaw, 4.0, 4.0, hw + sw + 2.0):
                    self._tree(b, xy, yaw) if rng.random() < 0.6 else self._bush(b, xy, yaw)
                i += int(rng.uniform(6, 20) / step)
            # a second row of buildings farther back
            i = int(rng.uniform(0, 40) / step)
            while i < n:
                offset = hw + sw + rng.uniform(20.0, 55.0)
                self._building(b, i, side, offset, rng.uniform(12, 35))
                i += int(rng.uniform(25, 60) / step)

    def _zone(self, b: _MeshBuilder, kind: str, start: int, stop: int, side: float) -> None:
        rng = self.rng
        hw, sw = self.half_width, self.sidewalk
        step = 0.5
        if kind == 'buildings':
            setback = rng.uniform(0.0, 5.0)
            i = start
            while i < stop:
                length = rng.uniform(8.0, 25.0)
                self._building(b, i + int(length / 2 / step), side, hw + sw + setback, length)
                if setback > 1.5 and rng.random() < 0.4:  # front hedge
                    xy, yaw, _ = self._local(i + int(length / 2 / step), side, hw + sw + 0.5)
                    if self._clear(xy, yaw, length, 1.0, hw + 0.5):
                        size = (length, rng.uniform(0.6, 1.2), rng.uniform(0.8, 2.0))
                        base = self._base(xy, yaw, length, 1.0)
                        b.add('box', size, yaw, base, 'foliage', lumpy=0.05)
                if setback > 2.5 and rng.random() < 0.5:  # front garden bushes
                    xy, yaw, _ = self._local(i, side, hw + sw + rng.uniform(0.5, setback - 0.8))
                    self._bush(b, xy, yaw)
                i += int((length + rng.uniform(0.0, 5.0)) / step)
        elif kind == 'trees':
            i = start
            while i < stop:
                offset = hw + sw - rng.uniform(0.5, 1.2)
                xy, yaw, _ = self._local(i, side, offset)
                if self._clear(xy, yaw, 1.0, 1.0, hw + 0.3):
                    self._tree(b, xy, yaw)
                if rng.random() < 0.6:
                    xy, yaw, _ = self._local(i, side, hw + sw + rng.uniform(2.0, 15.0))
                    if self._clear(xy, yaw, 3.0, 3.0, hw + 1.0):
                        self._bush(b, xy, yaw) if rng.random() < 0.5 else self._tree(b, xy, yaw)
                i += int(rng.uniform(5.0, 11.0) / step)
        elif kind in ('fence', 'hedge'):
            offset = hw + sw + rng.uniform(0.0, 2.0)
            height = rng.uniform(1.0, 2.0) if kind == 'fence' else rng.uniform(1.0, 1.8)
            panel = 2.5
            for i in range(start, stop, int(panel / step)):
                xy, yaw, _ = self._local(i, side, offset)
                if not self._clear(xy, yaw, panel, 1.0, hw + 0.5):
                    continue
                base = self._base(xy, yaw, panel, 0.2)
                if kind == 'fence':
                    b.add('box', (panel, 0.05, height), yaw, base, 'fence')
                    b.add('box', (0.1, 0.1, height + 0.1), yaw, base, 'metal')
                else:
                    b.add(
                        'box', (panel + 0.2, rng.uniform(0.7, 1.2), height), yaw, base, 'foliage'
                    )
            if kind == 'hedge':
                self._building(b, (start + stop) // 2, side, offset + rng.uniform(4, 10), 12.0)
        else:  # open: terrain, a few trees, maybe a parking lot
            for _ in range(int(rng.integers(2, 7))):
                i = int(rng.integers(start, stop))
                xy, yaw, _ = self._local(i, side, hw + sw + rng.uniform(1.0, 30.0))
                if self._clear(xy, yaw, 4.0, 4.0, hw + 1.0):
                    self._tree(b, xy, yaw) if rng.random() < 0.6 else self._bush(b, xy, yaw)
            if rng.random() < 0.35:
                for row in range(int(rng.integers(1, 3))):
                    offset = hw + sw + 4.0 + row * 6.0
                    for i in range(start, stop, int(2.6 / step)):
                        if rng.random() < 0.6:
                            xy, yaw, _ = self._local(i, side, offset)
                            self._car(b, xy, yaw + np.pi / 2 + rng.normal(0, 0.05), 1.5)

    def _clutter(self, b: _MeshBuilder, start: int, stop: int, side: float) -> None:
        """Small things on and behind the sidewalk: bins, bollards, low walls, bushes."""
        rng = self.rng
        hw, sw = self.half_width, self.sidewalk
        for _ in range(int(rng.poisson(0.08 * (stop - start) * 0.5))):
            i = int(rng.integers(start, max(start + 1, stop)))
            kind = rng.random()
            if kind < 0.35:  # bin / box
                xy, yaw, _ = self._local(i, side, hw + rng.uniform(0.4, sw))
                if self._clear(xy, yaw, 0.7, 0.7, hw + 0.2):
                    size = (rng.uniform(0.5, 1.2), rng.uniform(0.5, 0.9), rng.uniform(0.8, 1.4))
                    b.add('box', size, yaw + rng.normal(0, 0.3), self._base(xy, yaw, 1, 1), 'car')
            elif kind < 0.55:  # bollard
                xy, yaw, _ = self._local(i, side, hw + 0.3)
                if self._clear(xy, yaw, 0.2, 0.2, hw + 0.1):
                    base = self._base(xy, yaw, 0.2, 0.2)
                    b.add('cylinder', (0.08, 0.08, rng.uniform(0.7, 1.1)), 0.0, base, 'metal')
            elif kind < 0.75:  # low wall
                length = rng.uniform(3.0, 12.0)
                xy, yaw, _ = self._local(i, side, hw + sw + rng.uniform(0.0, 1.0))
                if self._clear(xy, yaw, length, 0.4, hw + 0.5):
                    size = (length, 0.3, rng.uniform(0.4, 1.0))
                    b.add('box', size, yaw, self._base(xy, yaw, length, 0.3), 'facade')
            else:  # bush
                xy, yaw, _ = self._local(i, side, hw + sw + rng.uniform(0.5, 6.0))
                if self._clear(xy, yaw, 2.0, 2.0, hw + 0.6):
                    self._bush(b, xy, yaw)

    def _building(self, b: _MeshBuilder, i: int, side: float, offset: float, length: float):
        rng = self.rng
        depth = rng.uniform(8.0, 15.0)
        xy0, yaw, nrm = self._local(i, side, offset)
        tangent = np.array([np.cos(yaw), np.sin(yaw)])
        blocks = int(rng.integers(1, 5))
        edges = np.sort(rng.uniform(-length / 2, length / 2, blocks - 1))
        edges = np.concatenate([[-length / 2], edges, [length / 2]])
        height = rng.uniform(4.0, 18.0)
        refl = _MATERIALS['facade'][0] + _MATERIALS['facade'][1] * rng.standard_normal()
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            seg = hi - lo
            if seg < 1.0:
                continue
            recess = rng.uniform(0.0, 1.8) if blocks > 1 else 0.0
            xy = xy0 + tangent * (lo + hi) / 2 + nrm * (recess + depth / 2)
            if not self._clear(xy, yaw, seg, depth, self.half_width + 1.0):
                continue
            base = self._base(xy, yaw, seg, depth)
            h = height * rng.uniform(0.8, 1.2)
            b.add('box', (seg, depth, h + 0.05), yaw, base, 'facade', refl)
            if rng.random() < 0.3 and seg > 3:  # a balcony / porch roof sticking out
                out = xy0 + tangent * (lo + hi) / 2 + nrm * (recess - 0.6)
                lift = base + np.array([0.0, 0.0, rng.uniform(2.5, 4.0)])
                lift[:2] = out
                b.add('box', (seg * 0.6, 1.2, 0.25), yaw, lift, 'facade', refl)

    def _parked_cars(self, b: _MeshBuilder, start: int, stop: int, side: float) -> None:
        rng = self.rng
        i = start + int(rng.uniform(0, 6) / 0.5)
        while i < stop:
            if rng.random() < 0.7:
                xy, yaw, _ = self._local(i, side, self.half_width - 1.1)
                self._car(b, xy, yaw + rng.normal(0, 0.03), 2.4)
            i += int(rng.uniform(5.2, 8.0) / 0.5)

    def _car(self, b: _MeshBuilder, xy: np.ndarray, yaw: float, min_d: float) -> None:
        rng = self.rng
        length, width = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
        if not self._clear(xy, yaw, length, width, min_d):
            return
        base = self._base(xy, yaw, length, width)
        refl = float(np.clip(rng.uniform(0.05, 0.6), 0, 1))
        body = base + np.array([0.0, 0.0, 0.28])
        b.add('box', (length, width, rng.uniform(0.65, 0.85)), yaw, body, 'car', refl)
        cabin = base + np.array([0.0, 0.0, 1.0])
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0]) * rng.uniform(-0.4, 0.1)
        b.add('box', (length * 0.55, width * 0.9, rng.uniform(0.4, 0.55)), yaw, cabin + fwd, 'car')
        for a in (-0.32, 0.32):  # wheels show below the body
            wheel = base + np.array([np.cos(yaw), np.sin(yaw), 0.0]) * a * length
            b.add('box', (0.6, width * 0.95, 0.33), yaw, wheel, 'car', 0.08)

    def _tree(self, b: _MeshBuilder, xy: np.ndarray, yaw: float) -> None:
        rng = self.rng
        base = self._base(xy, yaw, 0.5, 0.5)
        trunk_h, trunk_r = rng.uniform(1.2, 3.0), rng.uniform(0.12, 0.3)
        b.add('cylinder', (trunk_r, trunk_r, trunk_h + 0.5), 0.0, base, 'trunk')
        rx, rz = rng.uniform(1.5, 3.5), rng.uniform(1.2, 3.5)
        crown = base + np.array([0.0, 0.0, trunk_h + 0.7 * rz])
        b.add('ellipsoid', (rx, rx * rng.uniform(0.8, 1.2), rz), yaw, crown, 'foliage', lumpy=0.3)

    def _bush(self, b: _MeshBuilder, xy: np.ndarray, yaw: float) -> None:
        rng = self.rng
        r = rng.uniform(0.5, 1.5)
        base = self._base(xy, yaw, r, r)
        b.add('ellipsoid', (r * rng.uniform(1, 2), r, r * 0.7), yaw, base, 'foliage', lumpy=0.3)


def _thin(xy: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of points kept so that consecutive kept points are >= ``spacing`` apart."""
    keep = [0]
    for k in range(1, len(xy)):
        if np.linalg.norm(xy[k] - xy[keep[-1]]) >= spacing:
            keep.append(k)
    if keep[-1] != len(xy) - 1 and len(xy) > 1:
        keep.append(len(xy) - 1)
    return np.array(keep)


def _street_polyline(
    poses: np.ndarray, path_xy: np.ndarray, extension: float, step: float
) -> tuple[np.ndarray, np.ndarray]:
    """Resampled street centre line ``(M, 2)`` and unit tangents ``(M, 2)``."""
    h0 = poses[0, :2, 0] / max(np.linalg.norm(poses[0, :2, 0]), 1e-9)
    h1 = poses[-1, :2, 0] / max(np.linalg.norm(poses[-1, :2, 0]), 1e-9)
    if len(path_xy) > 1:  # extend along the direction of travel where there is one
        d0, d1 = path_xy[1] - path_xy[0], path_xy[-1] - path_xy[-2]
        h0 = d0 / np.linalg.norm(d0) if np.linalg.norm(d0) > 1e-6 else h0
        h1 = d1 / np.linalg.norm(d1) if np.linalg.norm(d1) > 1e-6 else h1
    back = path_xy[0] - h0 * np.linspace(extension, step, int(extension / step))[:, None]
    fwd = path_xy[-1] + h1 * np.linspace(step, extension, int(extension / step))[:, None]
    line = np.concatenate([back, path_xy, fwd])
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    samples = np.arange(0.0, arc[-1], step)
    street = np.stack(
        [np.interp(samples, arc, line[:, 0]), np.interp(samples, arc, line[:, 1])], 1
    )
    tangent = np.gradient(street, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.where(norm > 1e-9, tangent / np.maximum(norm, 1e-9), [1.0, 0.0])
    # smooth tangents so objects at corners do not spin
    kernel = np.ones(9) / 9
    smooth = np.stack(
        [np.convolve(np.pad(tangent[:, a], 4, mode='edge'), kernel, 'valid') for a in range(2)],
        axis=1,
    )
    smooth /= np.maximum(np.linalg.norm(smooth, axis=1, keepdims=True), 1e-9)
    return street, smooth


# ---------------------------------------------------------------------------------------------
# The user-facing simulator.


class SceneSimulator:
    """One scene along one trajectory; scans at its poses (or anywhere) on demand.

    The scene is built once (about a second for a few hundred metres), each scan is one batched
    ray cast, so a training data loader can draw many pairs from one instance.

    Args:
        seed: scene, trajectory and noise seed (deterministic: same seed, same bytes).
        trajectory: street: ``'straight' | 'turns' | 'spin' | 'drive'`` (the default), their
            ``-step`` variants or a KITTI pose file; building: ``'walk'`` (the default).
        frames: scans along the trajectory.
        hz: scan rate (stamps ``k / hz``; a scan itself takes ``sensor.period``).
        speed: m/s of generated street trajectories (a walk goes at 1-1.5 m/s).
        yaw_per_scan: extra sensor yaw per scan, degrees (continuous in time when rolling).
        sensor: the sensor model (``HDL64E()`` by default; see ``SENSORS``).
        spin_rate: deg/s of the ``'spin'`` trajectory.
        rolling: rolling acquisition for the trajectory's scans (``scan``, ``pair``,
            ``random_pairs``; ``scan_at`` stays instantaneous).
        scene: ``'street'`` (``Scene``, along the trajectory) or ``'building'``
            (``relato_lab.data.building``: a building drawn from the seed, walked through with
            a hand-held sensor).

    Attributes:
        poses: ``(frames, 4, 4)`` sensor poses ``T_w_velo`` at the scans' stamps.
        scene: the ``Scene`` (or ``BuildingScene``, whose ``layout`` tells its aliases).
    """

    def __init__(
        self,
        seed: int = 0,
        trajectory: str | Path | None = None,
        frames: int = 200,
        hz: float = 10.0,
        speed: float = 8.0,
        yaw_per_scan: float = 0.0,
        sensor: LidarModel | None = None,
        spin_rate: float = 36.0,
        rolling: bool = False,
        scene: str = 'street',
    ) -> None:
        self.seed = int(seed)
        self.sensor = sensor or HDL64E()
        self.hz = float(hz)
        self.rolling = bool(rolling)
        self.yaw_per_scan = float(yaw_per_scan)
        self.scene_kind = scene
        margin = self.sensor.period if self.rolling else 0.0
        if scene == 'building':
            from relato_lab.data.building import BuildingLayout, BuildingScene, HandheldWalk

            if trajectory not in (None, 'walk'):
                raise DataError(f"a building is walked through ('walk'), not {trajectory!r}")
            if frames < 1 or hz <= 0:
                raise DataError('frames must be >= 1 and hz > 0')
            layout = BuildingLayout.random(self.seed)
            self._vehicle_at = HandheldWalk(layout, (frames - 1) / hz + margin, self.seed)
            self.poses, _ = _frame_poses(self._vehicle_at, frames, hz, yaw_per_scan)
            self.scene: Scene | RayScene = BuildingScene(layout, self.seed)
            return
        if scene != 'street':
            raise DataError(f'unknown scene {scene!r}; use one of {SCENES}')
        self._vehicle_at = _vehicle_path(
            str(trajectory or 'drive'),
            frames,
            hz,
            speed,
            self.seed,
            spin_rate,
            self.sensor.height,
            margin,
        )
        self.poses, vehicle = _frame_poses(self._vehicle_at, frames, hz, yaw_per_scan)
        if self.rolling:  # the last revolution must be on the trajectory too
            self._vehicle_at(np.array([(frames - 1) / hz + self.sensor.period]))
        self.scene = Scene(vehicle, self.seed, self.sensor.height)

    def __len__(self) -> int:
        return len(self.poses)

    def poses_at(self, times: np.ndarray) -> np.ndarray:
        """Sensor poses ``(K, 4, 4)`` ``T_w_velo`` at ``times`` (K,) s (scan ``k``'s stamp is
        ``k / hz``), interpolated along the trajectory."""
        times = np.asarray(times, dtype=np.float64)
        yaw = np.radians(self.yaw_per_scan) * times * self.hz
        return self._vehicle_at(times) @ _rot_z_many(yaw)

    def motion_during(self, k: int, times: np.ndarray) -> np.ndarray:
        """Poses ``(C, 4, 4)`` of the sensor ``times`` (C,) s after scan ``k``'s stamp, in the
        sensor frame at that stamp (the truth that deskewing scan ``k`` needs)."""
        return np.linalg.inv(self.poses[k]) @ self.poses_at(int(k) / self.hz + times)

    def _rng(self, key: int | tuple[int, ...] | None) -> np.random.Generator:
        keys = () if key is None else (key,) if isinstance(key, int) else tuple(key)
        return np.random.default_rng([self.seed, 2, *keys] if key is not None else None)

    def _motion(
        self, k: int, turn: np.ndarray | None = None
    ) -> Callable[[np.ndarray], np.ndarray] | None:
        if not self.rolling:
            return None
        if turn is None:
            return lambda times: self.motion_during(k, times)
        return lambda times: turn.T @ self.motion_during(k, times) @ turn

    def scan_at(
        self, pose_velo: np.ndarray, key: int | tuple[int, ...] | None = None
    ) -> np.ndarray:
        """Instantaneous scan ``(N, 4)`` float32 from sensor pose ``T_w_velo`` (4, 4).

        Args:
            pose_velo: where the sensor is.
            key: noise stream (non-negative ints); the same key gives the same scan
                (``None``: fresh noise).
        """
        return self.scene.scan(pose_velo, self.sensor, self._rng(key))

    def scan(self, k: int) -> np.ndarray:
        """Scan ``(N, 4)`` at trajectory frame ``k`` (deterministic; rolling if asked for)."""
        if self.rolling:
            return self.scan_with_times(k)[0]
        return self.scan_at(self.poses[k], key=int(k))

    def scan_with_times(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Scan ``k`` ``(N, 4)`` and each point's time ``(N,)`` float32, s after its stamp.

        The times are zeros without rolling acquisition. ``scan_at(poses[k], key=k)`` is the
        instantaneous scan with the same firing phase and noise stream.
        """
        rng = self._rng(int(k))
        out = self.scene.scan(self.poses[k], self.sensor, rng, self._motion(k), True)
        return out  # type: ignore[return-value]

    def relative(self, i: int, j: int) -> np.ndarray:
        """``T_i_j`` (4, 4): maps scan ``j`` into scan ``i``."""
        return np.linalg.inv(self.poses[i]) @ self.poses[j]

    def pair(
        self, i: int, j: int, yaw_deg: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scans ``i`` and ``j`` (the latter with the sensor turned by ``yaw_deg``) and ``T_i_j``.

        Returns:
            ``(scan_i (N, 4), scan_j (M, 4), T_i_j (4, 4))`` (poses at the stamps).
        """
        turn = rot_z(np.radians(yaw_deg))
        pose_j = self.poses[j] @ turn
        key_j = int(j) if yaw_deg == 0.0 else (int(j), round((yaw_deg % 360.0) * 1e4))
        scan_j = self.scene.scan(pose_j, self.sensor, self._rng(key_j), self._motion(j, turn))
        return self.scan(i), scan_j, np.linalg.inv(self.poses[i]) @ pose_j  # type: ignore

    def random_pairs(
        self,
        rng: np.random.Generator,
        max_gap: int = 10,
        max_yaw_deg: float = 0.0,
    ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Endless ``(scan_i, scan_j, T_i_j)`` with ``1 <= |j - i| <= max_gap`` frames apart and
        the source sensor turned by a uniform yaw in ``[-max_yaw_deg, max_yaw_deg]``.

        Each pair is two fresh ray casts with fresh noise; the scene is reused.
        """
        n = len(self.poses)
        if n < 2:
            raise DataError('random_pairs needs a trajectory of at least 2 frames')
        while True:
            i = int(rng.integers(0, n))
            gap = int(rng.integers(1, max(1, min(max_gap, n - 1)) + 1))
            j = i + gap if i + gap < n else i - gap
            j = int(np.clip(j, 0, n - 1))
            if j == i:
                continue
            yaw = rng.uniform(-max_yaw_deg, max_yaw_deg) if max_yaw_deg > 0 else 0.0
            turn = rot_z(np.radians(yaw))
            pose_j = self.poses[j] @ turn
            scan_i = self.scene.scan(self.poses[i], self.sensor, rng, self._motion(i))
            scan_j = self.scene.scan(pose_j, self.sensor, rng, self._motion(j, turn))
            yield scan_i, scan_j, np.linalg.inv(self.poses[i]) @ pose_j  # type: ignore[misc]


def write_calib(path: str | Path, Tr: np.ndarray = KITTI_TR) -> None:
    """Write a KITTI ``calib.txt`` (``P0..P3`` and ``Tr`` lines, 12 numbers each)."""
    lines = [f'{key}: ' + ' '.join(f'{v:.12e}' for v in vals) for key, vals in KITTI_P.items()]
    lines.append('Tr: ' + ' '.join(f'{v:.12e}' for v in np.asarray(Tr)[:3, :4].ravel()))
    Path(path).write_text('\n'.join(lines) + '\n')


def sensor_info(sensor: LidarModel, rolling: bool) -> dict:
    """What ``sensor.json`` says about a simulated sequence (the model and its conventions)."""
    return {
        'sensor': sensor.name,
        'vendor': sensor.vendor,
        'source': sensor.source,
        'beams': len(sensor.elevations_deg),
        'elevations_deg': [round(e, 6) for e in sensor.elevations_deg],
        'azimuth_steps': sensor.azimuth_steps,
        'rotation_hz': sensor.rotation_hz,
        'start_azimuth_deg': sensor.start_azimuth_deg,
        'clockwise': sensor.clockwise,
        'min_range': sensor.min_range,
        'max_range': sensor.max_range,
        'range_noise': sensor.range_noise,
        'rolling': rolling,
        'time_field': sensor.time_field,
        'stamp': 'scan start',
        'point_times': (
            f'{POINT_TIMES_DIR}/NNNNNN.npy: float32 (N,) s after the stamp, one per point'
            if rolling
            else None
        ),
    }


def simulate_sequence(
    out_dir: str | Path,
    frames: int,
    seed: int = 0,
    trajectory: str | Path | None = None,
    hz: float = 10.0,
    yaw_per_scan: float = 0.0,
    sequence: str = '00',
    speed: float = 8.0,
    progress: bool | Callable[[int], None] = True,
    sensor: LidarModel | None = None,
    rolling: bool = False,
    scene: str = 'street',
) -> Path:
    """Simulate a sequence and write it in KITTI odometry layout.

    Writes ``out_dir/sequences/<sequence>/velodyne/NNNNNN.bin``, ``poses.txt`` (camera 0,
    3x4, relative to the first frame, at the scans' stamps), ``calib.txt``, ``times.txt``,
    ``sensor.json`` and, with ``rolling``, ``point_times/NNNNNN.npy`` (float32 s after the
    stamp, one per point of the scan).

    Args:
        out_dir: the dataset root.
        frames: number of scans.
        seed: everything random follows from it.
        trajectory: ``'straight' | 'turns' | 'spin' | 'drive'`` or a KITTI pose file.
        hz: scan rate.
        yaw_per_scan: extra sensor yaw per scan (deg).
        sequence: the sequence folder name.
        speed: m/s of generated trajectories.
        progress: ``True`` for a tqdm bar, ``False`` for none, or a callback per scan.
        sensor: the sensor model (``HDL64E()`` by default).
        rolling: rolling acquisition (see the module docstring).
        scene: ``'street'`` or ``'building'`` (then also ``building.json``: the layout and the
            first scan's world pose, for ``relato_lab.data.building.read_building``).

    Returns:
        The sequence folder.
    """
    sim = SceneSimulator(
        seed, trajectory, frames, hz, speed, yaw_per_scan, sensor, rolling=rolling, scene=scene
    )
    seq_dir = Path(out_dir) / 'sequences' / sequence
    velodyne = seq_dir / 'velodyne'
    velodyne.mkdir(parents=True, exist_ok=True)
    write_calib(seq_dir / 'calib.txt')
    Tr_inv = np.linalg.inv(KITTI_TR)
    rel = np.linalg.inv(sim.poses[0]) @ sim.poses
    write_poses(seq_dir / 'poses.txt', KITTI_TR @ rel @ Tr_inv)
    (seq_dir / 'times.txt').write_text(''.join(f'{k / hz:.6e}\n' for k in range(frames)))
    (seq_dir / SENSOR_FILE).write_text(json.dumps(sensor_info(sim.sensor, rolling), indent=1))
    layout = getattr(sim.scene, 'layout', None)
    if layout is not None:
        from relato_lab.data.building import BUILDING_FILE

        info = {'layout': layout.to_dict(), 'T_world_first': sim.poses[0].tolist()}
        (seq_dir / BUILDING_FILE).write_text(json.dumps(info, indent=1))
    point_times = seq_dir / POINT_TIMES_DIR
    if rolling:
        point_times.mkdir(exist_ok=True)
    indices: Iterator[int] = iter(range(frames))
    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=frames, unit='scan', desc=f'synth {sequence}')
    for k in indices:
        if rolling:
            points, times = sim.scan_with_times(k)
            np.save(point_times / f'{k:06d}.npy', times)
        else:
            points = sim.scan(k)
        points.tofile(velodyne / f'{k:06d}.bin')
        if bar is not None:
            bar.update(1)
        elif callable(progress):
            progress(k)
    if bar is not None:
        bar.close()
    return seq_dir

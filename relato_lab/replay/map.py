"""The map of a replay: the registered scans in one voxel-downsampled cloud, as PLY and PNG.

Each scan ``k`` (sensor frame) goes into the odom frame by the node's odometry and the mounting:
``p_odom = T_odom_base_k @ T_base_sensor @ p_sensor``. The scans are voxel-downsampled one by one,
then all together (relato_core's ``voxel_downsample``: a centroid per occupied voxel), so memory
stays small for long drives. A crisp map (thin walls, single poles) says the odometry is
consistent; a smeared one (doubled walls, fans of poles) says it drifts or jumps.

* ``map.ply``: binary little-endian PLY, ``x y z`` float32 and ``red green blue`` coloured by
  height (what the PNG shows), readable by open3d, CloudCompare, MeshLab, Foxglove.
* ``map.png``: top view (matplotlib, offscreen): the highest point per 0.2 m cell coloured by
  height, the sensor's path by the odometry and, when the bag has it, the ground truth (anchored
  at the first scan) on top.

Pure numpy + matplotlib: no ROS needed, except for :func:`write_run_map` (the map of a
recorded run: odometry messages, the clouds, the mounting from ``/tf_static``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.errors import DataError

__all__ = [
    'MapResult',
    'accumulate',
    'height_colors',
    'read_ply',
    'render_top_view',
    'write_map',
    'write_ply',
    'write_run_map',
]

DEFAULT_VOXEL_M = 0.2
MAX_RANGE_M = 60.0  # points farther from the sensor are left out (sparse, noisy)
_CMAP = 'turbo'


@dataclass
class MapResult:
    """What :func:`write_map` wrote."""

    ply: Path
    png: Path
    num_scans: int
    num_points: int
    voxel_m: float

    def summary(self) -> dict[str, object]:
        return {
            'ply': str(self.ply),
            'png': str(self.png),
            'scans': self.num_scans,
            'points': self.num_points,
            'voxel_m': self.voxel_m,
        }


def accumulate(
    scans: Iterable[tuple[np.ndarray, np.ndarray]],
    voxel: float = DEFAULT_VOXEL_M,
    max_range: float = MAX_RANGE_M,
) -> tuple[np.ndarray, int]:
    """The scans in one frame, voxel-downsampled.

    Args:
        scans: ``(xyz (N, 3) in the sensor frame, T_map_sensor (4, 4))`` per scan.
        voxel: voxel edge (m, ``>= 0``; 0: no downsampling).
        max_range: points farther than this from their sensor are dropped.

    Returns:
        ``(points (M, 3) float64 in the map frame, number of scans used)``.
    """
    # on first use: relato_core.geometry loads torch, and `relato replay --help` stays fast
    from relato_core.geometry.neighbours import voxel_downsample

    parts, used = [], 0
    for xyz, T in scans:
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        xyz = xyz[np.linalg.norm(xyz, axis=1) <= max_range]
        T = np.asarray(T, dtype=np.float64)
        if len(xyz) == 0 or not np.all(np.isfinite(T)):
            continue
        parts.append(voxel_downsample(xyz @ T[:3, :3].T + T[:3, 3], voxel))
        used += 1
    if not parts:
        return np.zeros((0, 3)), 0
    return voxel_downsample(np.concatenate(parts), voxel), used


def _height_range(z: np.ndarray) -> tuple[float, float]:
    if len(z) == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(z, [2.0, 98.0])
    return float(lo), float(max(hi, lo + 0.5))


def height_colors(z: np.ndarray, z_range: tuple[float, float] | None = None) -> np.ndarray:
    """``(N, 3)`` uint8 colours of heights ``z`` ``(N,)`` (the PNG's colour map)."""
    from matplotlib import colormaps

    lo, hi = z_range or _height_range(z)
    rgba = colormaps[_CMAP](np.clip((np.asarray(z) - lo) / (hi - lo), 0.0, 1.0))
    return (255.0 * rgba[:, :3] + 0.5).astype(np.uint8)


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> Path:
    """A binary little-endian PLY of ``xyz`` ``(N, 3)`` (float32) with ``rgb`` ``(N, 3)`` uint8."""
    xyz = np.asarray(xyz, dtype='<f4').reshape(-1, 3)
    fields = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
    props = ['property float x', 'property float y', 'property float z']
    if rgb is not None:
        fields += [('red', 'u1'), ('green', 'u1'), ('blue', 'u1')]
        props += ['property uchar red', 'property uchar green', 'property uchar blue']
    data = np.empty(len(xyz), dtype=fields)
    data['x'], data['y'], data['z'] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb is not None:
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
        data['red'], data['green'], data['blue'] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = '\n'.join(
        [
            'ply',
            'format binary_little_endian 1.0',
            f'element vertex {len(xyz)}',
            *props,
            'end_header',
        ]  # fmt: skip
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'wb') as f:
        f.write(header.encode('ascii') + b'\n')
        f.write(data.tobytes())
    return path


def read_ply(path: str | Path) -> np.ndarray:
    """``(N, 3)`` float64 of a PLY written by :func:`write_ply`.

    Raises:
        DataError: not such a PLY.
    """
    raw = Path(path).read_bytes()
    end = raw.find(b'end_header\n')
    if not raw.startswith(b'ply\n') or end < 0:
        raise DataError(f'{path}: not a PLY file')
    header = raw[:end].decode('ascii', errors='replace').splitlines()
    if 'format binary_little_endian 1.0' not in header:
        raise DataError(f'{path}: only binary little-endian PLY is read here')
    count = next(int(h.split()[2]) for h in header if h.startswith('element vertex'))
    has_rgb = any(h.endswith(' red') for h in header)
    dtype = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
    if has_rgb:
        dtype += [('red', 'u1'), ('green', 'u1'), ('blue', 'u1')]
    data = np.frombuffer(raw, dtype=dtype, count=count, offset=end + len(b'end_header\n'))
    return np.stack([data['x'], data['y'], data['z']], axis=1).astype(np.float64)


def render_top_view(
    path: str | Path,
    points: np.ndarray,
    path_xy: np.ndarray,
    ground_truth_xy: np.ndarray | None = None,
    title: str = '',
    cell_m: float = DEFAULT_VOXEL_M,
    margin_m: float = 25.0,
) -> Path:
    """The map from above: the highest point per cell coloured by height, paths on top.

    Args:
        path: the PNG.
        points: ``(M, 3)`` map points.
        path_xy: ``(K, 2)`` the sensor's positions by the odometry.
        ground_truth_xy: ``(K', 2)`` the same by the ground truth, or None.
        title: the figure title.
        cell_m: pixel size (m).
        margin_m: the view is the paths' bounding box grown by this (clipped to the map).
    """
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib import colormaps
    from matplotlib.colors import Normalize

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    path_xy = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    tracks = [path_xy] + ([np.asarray(ground_truth_xy).reshape(-1, 2)] if
                          ground_truth_xy is not None else [])  # fmt: skip
    anchor = np.concatenate(tracks) if len(path_xy) else points[:, :2]
    if len(anchor) == 0:
        anchor = np.zeros((1, 2))
    lo = anchor.min(axis=0) - margin_m
    hi = anchor.max(axis=0) + margin_m
    if len(points):
        lo = np.maximum(lo, points[:, :2].min(axis=0))
        hi = np.minimum(hi, points[:, :2].max(axis=0))
    hi = np.maximum(hi, lo + cell_m)
    inside = np.all((points[:, :2] >= lo) & (points[:, :2] < hi), axis=1)
    view = points[inside]
    shape = np.maximum(np.ceil((hi - lo) / cell_m).astype(int), 1)  # (nx, ny)
    image = np.full((shape[1], shape[0]), np.nan)
    z_range = _height_range(view[:, 2])
    if len(view):
        ij = np.minimum(((view[:, :2] - lo) / cell_m).astype(int), shape - 1)
        order = np.argsort(view[:, 2], kind='stable')  # the highest point of a cell wins
        image[ij[order, 1], ij[order, 0]] = view[order, 2]
    norm = Normalize(*z_range)
    extent = (lo[0], lo[0] + shape[0] * cell_m, lo[1], lo[1] + shape[1] * cell_m)
    aspect = (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-6)
    width = 9.0
    fig, ax = plt.subplots(figsize=(width, float(np.clip(width * aspect, 4.0, 14.0)) + 0.6))
    ax.set_facecolor('#101014')
    cmap = colormaps[_CMAP].with_extremes(bad='#101014')
    shown = ax.imshow(np.ma.masked_invalid(image), origin='lower', extent=extent, cmap=cmap,
                      norm=norm, interpolation='nearest')  # fmt: skip
    if ground_truth_xy is not None and len(tracks[1]):
        ax.plot(tracks[1][:, 0], tracks[1][:, 1], '-', color='white', lw=4.0, alpha=0.9,
                label='ground truth')  # fmt: skip
    if len(path_xy):
        ax.plot(path_xy[:, 0], path_xy[:, 1], '.-', color='#ff2d95', lw=1.4, ms=4,
                label='odometry (sensor)')  # fmt: skip
        ax.plot(path_xy[0, 0], path_xy[0, 1], 'o', color='#ff2d95', mec='white', ms=8,
                label='first scan')  # fmt: skip
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect('equal')
    ax.set_xlabel('x in odom (m)')
    ax.set_ylabel('y in odom (m)')
    bar = fig.colorbar(shown, ax=ax, fraction=0.035, pad=0.02)
    bar.set_label('height in odom (m), highest point per cell')
    ax.legend(loc='upper right', fontsize=8, framealpha=0.85)
    ax.set_title(title or 'registered scans, top view', fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150, bbox_inches='tight')
    plt.close(fig)
    return path


def write_map(
    out_dir: str | Path,
    scans: Iterable[tuple[np.ndarray, np.ndarray]],
    path_xy: np.ndarray,
    ground_truth_xy: np.ndarray | None = None,
    *,
    voxel: float = DEFAULT_VOXEL_M,
    title: str = '',
) -> MapResult:
    """Accumulates ``scans`` and writes ``out_dir/map.ply`` and ``out_dir/map.png``.

    Args:
        out_dir: the folder.
        scans: ``(xyz (N, 3) sensor frame, T_odom_sensor (4, 4))`` per registered scan.
        path_xy: ``(K, 2)`` sensor positions by the odometry.
        ground_truth_xy: ``(K', 2)`` by the ground truth in the same frame, or None.
        voxel: map voxel (m).
        title: PNG title.

    Raises:
        DataError: no scan had points.
    """
    points, used = accumulate(scans, voxel)
    if used == 0:
        raise DataError('no registered scan to build a map from')
    out_dir = Path(out_dir)
    ply = write_ply(out_dir / 'map.ply', points, height_colors(points[:, 2]))
    png = render_top_view(out_dir / 'map.png', points, path_xy, ground_truth_xy, title, voxel)
    return MapResult(ply=ply, png=png, num_scans=used, num_points=len(points), voxel_m=voxel)


def write_run_map(
    out_dir: str | Path,
    bag: Path,
    scans: list[tuple[int, bytes]],
    odometry: list[tuple[int, bytes]],
    tf_static: list[tuple[int, bytes]],
    mount: list[float] | None,
    store: Any,
    voxel: float = DEFAULT_VOXEL_M,
) -> MapResult | None:
    """``map.ply`` + ``map.png`` of a replay: the scans that got an odometry, in ``odom``.

    ``T_odom_sensor = T_odom_base @ T_base_sensor``: the mounting from the input's
    ``/tf_static`` (as the node takes it), else ``mount``.

    Args:
        out_dir: the run's folder.
        bag: the input bag (its ``/ground_truth`` is drawn, anchored at the first scan).
        scans: ``(header stamp ns, serialized PointCloud2)`` as replayed.
        odometry: ``(header stamp ns, serialized nav_msgs/Odometry)`` the node published.
        tf_static: ``(log time, serialized TFMessage)`` of the input's ``/tf_static``.
        mount: the ``base_link -> sensor`` x y z roll pitch yaw given to the node, or None.
        store: the rosbags typestore the messages are deserialized with.
        voxel: map voxel (m).

    Returns:
        What was written; None when no scan has an odometry (nothing to map).

    Raises:
        DataError, ValueError, OSError: the ground truth or the files could not be read or
            written.
    """
    from relato_core.geometry.transforms import xyzrpy_to_transform
    from relato_lab.scoring import read_odometry
    from relato_ros.pointcloud import CloudFormatError, cloud_to_numpy
    from relato_ros.tf import StaticTfBuffer, TfLookupError

    poses, base = {}, 'base_link'
    for stamp, raw in odometry:
        msg = store.deserialize_cdr(raw, 'nav_msgs/msg/Odometry')
        poses.setdefault(stamp, _pose(msg.pose.pose.position, msg.pose.pose.orientation))
        base = msg.child_frame_id or base
    registered = [(stamp, raw) for stamp, raw in scans if stamp in poses]
    if not registered:
        return None
    static = StaticTfBuffer()
    for _t, raw in tf_static:
        static.add_message(store.deserialize_cdr(raw, 'tf2_msgs/msg/TFMessage'))
    T_base_sensor = np.eye(4)
    if mount is not None:
        T_base_sensor = np.asarray(xyzrpy_to_transform(np.asarray(mount)), np.float64)
    frame = store.deserialize_cdr(registered[0][1], 'sensor_msgs/msg/PointCloud2').header.frame_id
    if frame == base:
        T_base_sensor = np.eye(4)
    else:
        try:
            T_base_sensor = static.lookup(base, frame)
        except TfLookupError:
            pass
    sensor = {stamp: poses[stamp] @ T_base_sensor for stamp, _raw in registered}  # T_odom_sensor

    def clouds():  # one at a time: a long drive never sits in memory
        for stamp, raw in registered:
            try:
                cloud = cloud_to_numpy(store.deserialize_cdr(raw, 'sensor_msgs/msg/PointCloud2'))
            except CloudFormatError:
                continue
            yield cloud.xyz, sensor[stamp]

    path_xy = np.array([T[:2, 3] for T in sensor.values()])
    gt = read_odometry(bag, '/ground_truth')
    gt_by_stamp = dict(zip(gt.stamps_ns.tolist(), gt.poses, strict=True))
    first = next((s for s in sensor if s in gt_by_stamp), None)
    gt_xy = None
    if first is not None:  # the ground truth anchored at the first registered scan
        anchor = sensor[first] @ np.linalg.inv(gt_by_stamp[first])
        gt_xy = np.array([(anchor @ T)[:2, 3] for T in gt.poses])
    name = f'{bag.parent.name}/{bag.name}' if bag.parent.name else bag.name
    title = f'{name}: {len(registered)} registered scans, map voxel {voxel:g} m'
    return write_map(out_dir, clouds(), path_xy, gt_xy, voxel=voxel, title=title)


def _pose(p: Any, q: Any) -> np.ndarray:
    """``(4, 4)`` of a ``geometry_msgs`` position and orientation."""
    from relato_core.geometry.transforms import matrix_from_quaternion

    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(np.array([q.x, q.y, q.z, q.w], dtype=np.float64))
    T[:3, 3] = [p.x, p.y, p.z]
    return T

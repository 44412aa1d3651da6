"""``relato map build INPUT --out MAP`` and ``relato map show MAP``: the saved map artifact.

``build`` reads a KITTI-format sequence folder (``velodyne/``, ``poses.txt`` and ``calib.txt``
for ``Tr``; the map frame is the velodyne frame of its first frame) or the output folder of
``relato replay BAG --out R`` (the scans that got an odometry, placed by the node's ``/odom`` and
the mounting: the map frame is the replay's ``odom``; the clouds are read from ``R/bag`` when it
holds them, ``--storage mcap``, else from the input bag the replay names) and writes one
``.npz`` (relato_core/localisation/mapfile.py). Keyframes every ``map.keyframe_distance`` m or
``map.keyframe_angle_deg`` of turn (``--distance``, ``--angle``), or every N-th scan
(``--every N``). ``show`` prints its size, extent and keyframes and writes a top-view PNG.

Example:
    relato map build ../shared/data/kitti_raw_0005/sequences/00 --out drive.npz --distance 3
    relato replay drive.bag --out run && relato map build run --out drive.npz
    relato map show drive.npz --png drive.png
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig, load_config
from relato_core.errors import DataError
from relato_core.localisation import MapBuilder, MapData, load_map, save_map

__all__ = ['configure', 'run', 'build_map', 'kitti_scans', 'replay_scans', 'write_top_view']


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``build`` and ``show`` sub-commands."""
    sub = parser.add_subparsers(dest='action', metavar='ACTION', required=True)
    build = sub.add_parser('build', help='build a map from a KITTI sequence or a replay')
    build.add_argument(
        'input',
        type=Path,
        help='KITTI-format sequence folder (velodyne/, poses.txt, calib.txt) or the --out '
        'folder of relato replay',
    )
    build.add_argument('--out', type=Path, required=True, help='the map file to write (.npz)')
    build.add_argument('--config', type=Path, help='YAML config (sections as config.py)')
    build.add_argument('--every', type=int, default=0, help='a keyframe every N-th scan')
    build.add_argument(
        '--distance', type=float, help='keyframe spacing (m; map.keyframe_distance)'
    )
    build.add_argument('--angle', type=float, help='keyframe turn (deg; map.keyframe_angle_deg)')
    build.add_argument('--voxel', type=float, help='map grid (m; map.voxel_size)')
    build.add_argument('--frames', type=str, help='frame range FIRST:LAST (inclusive) to use')
    show = sub.add_parser('show', help='print a map and write its top view')
    show.add_argument('map', type=Path, help='the map file')
    show.add_argument('--png', type=Path, help='top view PNG (default: MAP with .png)')


def kitti_scans(
    folder: Path, frames: str | None = None
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(frame, scan, T_map_velo)`` of a KITTI sequence with poses, map = frame 0's velodyne.

    Raises:
        DataError: not a sequence, or no poses.
    """
    from relato_lab.data.kitti import KittiSequence

    seq = KittiSequence(folder)
    if not seq.has_poses:
        raise DataError(f"{folder}: no poses.txt (a map needs the scans' poses)")
    chosen = _frame_range(seq.frames, frames)
    for frame in chosen:
        if frame >= len(seq.poses_cam):
            break
        yield frame, seq.scan(frame), seq.pose_velo(frame)


def replay_scans(
    folder: Path, frames: str | None = None
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(index, scan, T_odom_sensor)`` of a ``relato replay --out`` folder: each replayed scan
    the node published an odometry for (matched by header stamp), in the replay's ``odom``.
    ``T_odom_sensor = T_odom_base @ T_base_sensor``, the mounting from the ``/tf_static``
    recorded with the run (as the node took it), else the replay's ``extrinsic``.

    Raises:
        DataError: no odometry in it, or its clouds are nowhere (not in ``R/bag`` and the input
            bag it names is gone).
    """
    from relato_lab.scoring import REPLAY_METADATA_KEY, read_custom_data, read_odometry

    bag = folder / 'bag'
    odom = read_odometry(bag, '/odom')
    if len(odom) == 0:
        raise DataError(f"{folder}: the replay has no /odom (a map needs the scans' poses)")
    poses = dict(zip(odom.stamps_ns.tolist(), odom.poses, strict=True))
    info = read_custom_data(bag, REPLAY_METADATA_KEY) or {}
    source = _replay_clouds(folder, bag, info)
    T_base_sensor = None
    index, bounds = -1, _frame_bounds(frames)
    for stamp, cloud in _stamped_clouds(source):
        if stamp not in poses:
            continue
        index += 1
        if bounds is not None and not bounds[0] <= index <= bounds[1]:
            continue
        if T_base_sensor is None:
            T_base_sensor = _mount(bag, odom.child_frame_id or 'base_link', cloud, info)
        scan = (
            cloud.xyz if cloud.intensity is None else np.column_stack([cloud.xyz, cloud.intensity])
        )
        yield index, scan, poses[stamp] @ T_base_sensor


def _replay_clouds(folder: Path, bag: Path, info: dict) -> Path:
    """The bag that holds a replay's clouds: its own (``--storage mcap``) or its input."""
    if _has_clouds(bag):
        return bag
    source = Path(info.get('source_bag', ''))
    if not info.get('source_bag') or not source.exists():
        raise DataError(
            f'{folder}: the replay did not keep its clouds and its input bag '
            f'{info.get("source_bag") or "(not named)"} is not there (replay with '
            '--storage mcap to keep them)'
        )
    return source


def _has_clouds(bag: Path) -> bool:
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        return any(c.msgtype == 'sensor_msgs/msg/PointCloud2' for c in reader.connections)


def _stamped_clouds(bag: Path) -> Iterator[tuple[int, Any]]:
    """``(header stamp ns, relato_core Cloud)`` of every readable PointCloud2 of a bag."""
    from relato_core.pointcloud2 import CloudFormatError, cloud_to_numpy
    from relato_lab.replay.bag import bag_clouds

    if not _has_clouds(bag):  # (bag_clouds would read every message of a bag without any)
        return
    for msg in bag_clouds(bag):
        try:
            cloud = cloud_to_numpy(msg)
        except CloudFormatError:
            continue
        yield cloud.stamp_ns, cloud


def _mount(bag: Path, base: str, cloud: Any, info: dict) -> np.ndarray:
    """``T_base_sensor`` of a replay: its recorded ``/tf_static``, else its ``extrinsic``."""
    from relato_lab.data.kitti2bag import typestore
    from relato_lab.replay.bag import read_topic
    from relato_ros.tf import StaticTfBuffer, TfLookupError

    if cloud.frame_id == base:
        return np.eye(4)
    static = StaticTfBuffer()
    store = typestore()
    for _t, raw in read_topic(bag, '/tf_static'):
        static.add_message(store.deserialize_cdr(raw, 'tf2_msgs/msg/TFMessage'))
    try:
        return np.asarray(static.lookup(base, cloud.frame_id), np.float64)
    except TfLookupError:
        pass
    if info.get('extrinsic'):
        return np.asarray(info['extrinsic'], np.float64).reshape(4, 4)
    return np.eye(4)


def _frame_bounds(spec: str | None) -> tuple[int, int] | None:
    """``--frames FIRST:LAST`` as ``(first, last)`` (None: every frame)."""
    if not spec:
        return None
    try:
        first, last = (int(v) for v in spec.split(':'))
    except ValueError as err:
        raise DataError(f'--frames: expected FIRST:LAST, got {spec!r}') from err
    return first, last


def build_map(
    scans: Iterator[tuple[int, np.ndarray, np.ndarray]],
    config: RelatoConfig,
    every: int = 0,
    source: str = '',
) -> MapData:
    """The map of ``(frame, scan, T_map_sensor)`` items."""
    builder = MapBuilder(config, every=every, source=source)
    for frame, scan, pose in scans:
        builder.add(scan, pose, frame)
    return builder.finish()


def write_top_view(path: Path, data: MapData, title: str = '') -> None:
    """Top view of the map points (height-coloured) and the keyframes' path."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    pts = data.map_points[:: max(1, len(data.map_points) // 400_000)]
    fig, ax = plt.subplots(figsize=(9, 9))
    z = pts[:, 2]
    lo, hi = np.percentile(z, [2, 98]) if len(z) else (0.0, 1.0)
    ax.scatter(pts[:, 0], pts[:, 1], s=0.05, c=z, cmap='viridis', vmin=lo, vmax=hi)
    xy = data.kf_poses[:, :2, 3]
    ax.plot(xy[:, 0], xy[:, 1], '-', c='tab:red', lw=0.8)
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c='tab:red', label=f'{len(data)} keyframes')
    ax.set_aspect('equal')
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.legend(loc='upper right')
    ax.set_title(title or 'map')
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Runs ``build`` or ``show``; 0 on success (errors: one line, exit 1)."""
    if args.action == 'show':
        return _show(args)
    config = _build_config(args)
    start = time.perf_counter()
    folder = args.input
    if not folder.is_dir():
        raise DataError(f'{folder}: not a folder (a KITTI sequence or a replay output)')
    if (folder / 'bag' / 'metadata.yaml').is_file():
        scans = replay_scans(folder, args.frames)
    elif (folder / 'velodyne').is_dir():
        scans = kitti_scans(folder, args.frames)
    else:
        raise DataError(
            f'{folder}: neither a KITTI-format sequence (velodyne/, poses.txt) nor a replay '
            'output (bag/ of relato replay --out)'
        )
    data = build_map(scans, config, args.every, str(folder))
    path = save_map(args.out, data)
    lo, hi = data.extent
    print(
        f'wrote {path}: {len(data)} keyframes over {data.path_length():.0f} m, '
        f'{len(data.map_points)} map points ({hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m), '
        f'{path.stat().st_size / 1e6:.1f} MB, in {time.perf_counter() - start:.1f} s'
    )
    return 0


def _build_config(args: argparse.Namespace) -> RelatoConfig:
    config = load_config(args.config)
    values = {'keyframe_distance': args.distance, 'keyframe_angle_deg': args.angle,
              'voxel_size': args.voxel}  # fmt: skip
    values = {k: v for k, v in values.items() if v is not None}
    return config.replace('map', **values) if values else config


def _show(args: argparse.Namespace) -> int:
    data = load_map(args.map)
    lo, hi = data.extent
    size = args.map.stat().st_size / 1e6
    print(f'map {args.map}: {size:.1f} MB, from {data.source or "?"}')
    print(
        f'  {len(data.map_points)} points, voxel {data.config.get("map", {}).get("voxel_size")} m'
    )
    print(
        f'  extent x {lo[0]:.1f} .. {hi[0]:.1f}, y {lo[1]:.1f} .. {hi[1]:.1f}, '
        f'z {lo[2]:.1f} .. {hi[2]:.1f} m ({hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m)'
    )
    print(f'  {len(data)} keyframes over {data.path_length():.0f} m of path')
    step = max(1, len(data) // 10)
    for k in range(0, len(data), step):
        t = data.kf_poses[k, :3, 3]
        yaw = np.degrees(np.arctan2(data.kf_poses[k, 1, 0], data.kf_poses[k, 0, 0]))
        print(f'    keyframe {k:4d} (frame {data.kf_frames[k]}): ({t[0]:.1f}, {t[1]:.1f}, '
              f'{t[2]:.1f}) m, yaw {yaw:.0f} deg')  # fmt: skip
    png = args.png or args.map.with_suffix('.png')
    write_top_view(png, data, f'{args.map.name}: {len(data)} keyframes')
    print(f'wrote {png}')
    return 0


def _frame_range(frames: list[int], spec: str | None) -> list[int]:
    bounds = _frame_bounds(spec)
    if bounds is None:
        return frames
    chosen = [f for f in frames if bounds[0] <= f <= bounds[1]]
    if not chosen:
        print(f'relato map build: no frames in {spec}', file=sys.stderr)
    return chosen

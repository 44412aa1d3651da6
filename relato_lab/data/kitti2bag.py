"""``relato kitti2bag``: a KITTI odometry sequence (real or simulated) as a ROS 2 bag.

Pure Python with ``rosbags`` (no ROS installation, no rclpy). The bag holds:

- ``--topic`` (default ``/points``): ``sensor_msgs/PointCloud2``, x, y, z, intensity FLOAT32,
  ``point_step`` 16, ``frame_id`` ``velodyne``, one message per scan. A scan with per-point
  times (``point_times/NNNNNN.npy``, written by ``relato synth`` with rolling acquisition) gets
  them as a fifth field at offset 16 (``point_step`` 20), in the convention of the sensor's
  driver (``sensor.json``'s ``time_field``): Velodyne ``time`` FLOAT32 seconds relative to the
  stamp, Ouster ``t`` UINT32 nanoseconds since the scan's start (the stamp). Real KITTI has no
  per-point times, so its clouds have no time field.
- ``/ground_truth``: ``nav_msgs/Odometry`` of the velodyne in a ``world`` frame that is the
  velodyne frame of the first scan written (so the first pose is the identity). KITTI gives
  camera-0 poses ``P``; the velodyne pose is ``inv(Tr) @ inv(P_first) @ P_k @ Tr`` with ``Tr``
  (velodyne -> camera 0) from ``calib.txt``, its rotation projected onto SO(3) (KITTI's ``Tr``
  is rounded, not exactly orthonormal). Twist: the increment from the previous scan written,
  in the child (velodyne) frame, over the stamp difference (zero for the first scan).
  ``--ground-truth reference`` chains the dense-ICP pairs of ``reference_pairs_icp.txt``
  instead (found next to the sequence or up to two folders above it), one pair per two
  consecutive written frames: KITTI's official poses of sequence 00, frames 0-13, move at a
  constant 0.86 m/frame where the scans say 0.69-0.82 (../shared/data/README.md).
- ``/tf_static``: ``tf2_msgs/TFMessage`` with ``base_link -> velodyne`` (``--mount``, default
  the identity: the odometry's base frame is the sensor) and ``velodyne -> camera_0``
  (``inv(Tr)``), written once with transient-local QoS.

Stamps: KITTI's ``times.txt`` holds seconds since the start of the recording. A stamp is
``epoch + times[frame]`` with a fixed ``--epoch`` (default 1,300,000,000 s, 2011-03-13 UTC):
non-zero, monotonic, and reproducible. Without ``times.txt`` (a raw drive) frames are 0.1 s
apart. The bag's log time of each message is its header stamp.

Frame selection: frames ``start, start + N, start + 2N, ... <= end`` (``--every N``). A
selected frame whose scan is absent (KITTI sequence 00 in ../shared/data has 0-10 and 15) is
skipped and listed in the summary; the ground truth of the frames written stays exact.

Extra yaw (``--yaw-per-scan D``, a sensor that spins): the k-th scan written (k = 0, 1, ...)
is rotated by ``k * D`` degrees about its z axis, ``p' = Rz(k D) p``. The rotated scan lives in
a frame ``velodyne'_k = velodyne_k`` turned by ``-k D``, so its ground-truth pose is
``T_world_velodyne_k @ Rz(-k D)`` and the relative motion between written scans i and j
becomes ``Rz(i D) @ T_i_j @ Rz(-j D)`` (for consecutive scans: ``Rz(i D) T_i_j Rz(-(i+1) D)``;
the first scan is not rotated). The mount in ``/tf_static`` describes the unrotated sensor.

The conversion's settings, frames written and frames missing are in the bag's
``metadata.yaml`` under ``custom_data['relato.kitti2bag']`` (JSON).

Example:
    relato kitti2bag ../shared/data/kitti_odometry_00/sequences/00 /tmp/seq00 --every 5
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from relato_core.errors import DataError
from relato_core.point_times import TIME_FIELDS, to_field
from relato_lab.data.kitti import KittiSequence

__all__ = [
    'BASE_FRAME',
    'CAMERA_FRAME',
    'DEFAULT_EPOCH_S',
    'DEFAULT_TOPIC',
    'GT_SOURCES',
    'GT_FRAME',
    'GT_TOPIC',
    'METADATA_KEY',
    'SENSOR_FRAME',
    'STORAGES',
    'TF_STATIC_TOPIC',
    'BagSummary',
    'cloud_with_times',
    'configure',
    'convert',
    'ground_truth_poses',
    'orthonormalize',
    'read_summary',
    'rot_z_deg',
    'run',
    'select_frames',
    'sequence_folder',
    'typestore',
]

DEFAULT_TOPIC = '/points'
GT_TOPIC = '/ground_truth'
TF_STATIC_TOPIC = '/tf_static'
SENSOR_FRAME = 'velodyne'
GT_FRAME = 'world'
BASE_FRAME = 'base_link'
CAMERA_FRAME = 'camera_0'
DEFAULT_EPOCH_S = 1_300_000_000
METADATA_KEY = 'relato.kitti2bag'
STORAGES = ('sqlite3', 'mcap')
GT_SOURCES = ('poses', 'reference')
_NS = 1_000_000_000
_RAW_PERIOD_S = 0.1  # frame spacing without times.txt (KITTI's 10 Hz)
_BAG_VERSION = 8  # rosbag2 metadata version that Jazzy's ros2 bag reads


@dataclass
class BagSummary:
    """What ``convert`` wrote.

    Attributes:
        path: the bag folder.
        sequence: the KITTI folder it came from.
        topic: the PointCloud2 topic.
        frames: KITTI frame ids written, in order.
        missing: selected frame ids whose scan was absent (skipped).
        stamps_ns: header stamp of each written scan.
        every: frame step.
        yaw_per_scan_deg: extra yaw per written scan.
        epoch_s: the stamp offset.
        storage: ``'sqlite3'`` or ``'mcap'``.
        has_ground_truth: whether ``/ground_truth`` was written.
        num_points: points written in total.
        mount: ``base_link -> velodyne`` [x, y, z, roll, pitch, yaw].
        ground_truth: ``'poses'``, ``'reference'`` or ``'none'``.
        time_field: the per-point time field written (``'time'``, ``'t'``) or None.
    """

    path: str
    sequence: str
    topic: str
    frames: list[int]
    missing: list[int]
    stamps_ns: list[int]
    every: int
    yaw_per_scan_deg: float
    epoch_s: float
    storage: str
    has_ground_truth: bool
    num_points: int = 0
    mount: list[float] = field(default_factory=lambda: [0.0] * 6)
    ground_truth: str = 'poses'
    time_field: str | None = None

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def typestore() -> Any:
    """The rosbags type store of ROS 2 Jazzy (messages as dataclasses, CDR (de)serializer)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def rot_z_deg(angle_deg: float) -> np.ndarray:
    """``(4, 4)`` rotation by ``angle_deg`` degrees about z."""
    from relato_core.geometry.transforms import rot_z

    return np.asarray(rot_z(math.radians(angle_deg)), dtype=np.float64)


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform: rotation block projected onto SO(3) (SVD), same translation.

    Args:
        T: ``(4, 4)``.

    Returns:
        ``(4, 4)`` float64 with an exactly orthonormal rotation.
    """
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    T[:3, :3] = U @ D @ Vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def select_frames(
    seq: KittiSequence, start: int | None = None, end: int | None = None, every: int = 1
) -> tuple[list[int], list[int]]:
    """Frames to write: ``start, start + every, ... <= end``, split into present and missing.

    Args:
        seq: the sequence.
        start: first frame id (default: the first scan present).
        end: last frame id, inclusive (default: the last scan present).
        every: step (>= 1).

    Returns:
        ``(present, missing)`` frame id lists.

    Raises:
        DataError: ``every < 1`` or an empty range.
    """
    if every < 1:
        raise DataError(f'--every must be >= 1, got {every}')
    first = seq.frames[0] if start is None else int(start)
    last = seq.frames[-1] if end is None else int(end)
    if last < first:
        raise DataError(f'empty frame range {first}..{last}')
    present, missing = [], []
    available = set(seq.frames)
    for frame in range(first, last + 1, every):
        (present if frame in available else missing).append(frame)
    if not present:
        raise DataError(f'{seq.path}: no scan in frames {first}..{last} (step {every})')
    return present, missing


def ground_truth_poses(
    seq: KittiSequence,
    frames: list[int],
    yaw_per_scan_deg: float = 0.0,
    source: str = 'poses',
) -> np.ndarray:
    """Velodyne poses of ``frames`` in the velodyne frame of ``frames[0]``, spin included.

    Args:
        seq: a sequence with poses (``source='poses'``) or reference pairs (``'reference'``).
        frames: frame ids, in the order written.
        yaw_per_scan_deg: extra yaw of the k-th written scan is ``k * yaw_per_scan_deg``.
        source: ``'poses'``: KITTI's ``poses.txt`` (``T_first_k``, rotation projected onto
            SO(3)); ``'reference'``: the dense-ICP pairs of ``reference_pairs_icp.txt`` chained
            along the written frames (``T_0_k = T_0_1 @ ... @ T_(k-1)_k``, a missing pair made of
            the single-step pairs between; accurate to cm where the official poses are not,
            e.g. sequence 00 frames 0-13).

    Returns:
        ``(F, 4, 4)`` float64: ``T_first_k @ Rz(-k * yaw)``.

    Raises:
        DataError: no ground truth for some frame, or no reference pair between two written
            consecutive frames.
    """
    if source not in GT_SOURCES:
        raise DataError(f'--ground-truth must be one of {GT_SOURCES}, got {source!r}')
    if source == 'poses':
        chain = [orthonormalize(seq.relative(frames[0], frame)) for frame in frames]
    else:
        pairs = {(i, j): T for i, j, T, _f, _r in seq.reference_pairs()}
        if not pairs:
            raise DataError(f'{seq.path}: no reference_pairs_icp.txt for --ground-truth reference')
        chain = [np.eye(4)]
        for i, j in zip(frames, frames[1:], strict=False):
            if (i, j) in pairs:
                step = pairs[(i, j)]
            elif (j, i) in pairs:
                step = np.linalg.inv(pairs[(j, i)])
            elif i < j and all((k, k + 1) in pairs for k in range(i, j)):
                # e.g. every 2nd frame: the single-step pairs chained across the skipped ones
                step = np.eye(4)
                for k in range(i, j):
                    step = step @ pairs[(k, k + 1)]
            else:
                raise DataError(f'{seq.path}: no reference pair ({i}, {j}) for the written frames')
            chain.append(chain[-1] @ orthonormalize(step))
    poses = np.stack(chain)
    for k in range(len(frames)):
        poses[k] = poses[k] @ rot_z_deg(-k * yaw_per_scan_deg)
    return poses


def _stamp(types: dict[str, type], ns: int) -> Any:
    sec, nanosec = divmod(int(ns), _NS)
    return types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)


def _quaternion(R: np.ndarray) -> np.ndarray:
    from relato_core.geometry.transforms import quaternion_from_matrix

    return np.asarray(quaternion_from_matrix(np.asarray(R, dtype=np.float64)))  # (x, y, z, w)


def _transform_msg(types: dict[str, type], T: np.ndarray) -> Any:
    q = _quaternion(T[:3, :3])
    return types['geometry_msgs/msg/Transform'](
        translation=types['geometry_msgs/msg/Vector3'](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
        rotation=types['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]),
    )


def _tf_static_msg(types: dict[str, type], stamp_ns: int, mount: np.ndarray, Tr: np.ndarray):
    header = types['std_msgs/msg/Header']
    stamped = types['geometry_msgs/msg/TransformStamped']
    transforms = [
        stamped(
            header=header(stamp=_stamp(types, stamp_ns), frame_id=BASE_FRAME),
            child_frame_id=SENSOR_FRAME,
            transform=_transform_msg(types, mount),
        ),
        stamped(
            header=header(stamp=_stamp(types, stamp_ns), frame_id=SENSOR_FRAME),
            child_frame_id=CAMERA_FRAME,
            transform=_transform_msg(types, orthonormalize(np.linalg.inv(Tr))),
        ),
    ]
    return types['tf2_msgs/msg/TFMessage'](transforms=transforms)


def odometry_msg(
    types: dict[str, type], stamp_ns: int, T: np.ndarray, twist: tuple[np.ndarray, np.ndarray]
) -> Any:
    vec = types['geometry_msgs/msg/Vector3']
    q = _quaternion(T[:3, :3])
    pose = types['geometry_msgs/msg/Pose'](
        position=types['geometry_msgs/msg/Point'](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
        orientation=types['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    linear, angular = twist
    return types['nav_msgs/msg/Odometry'](
        header=types['std_msgs/msg/Header'](stamp=_stamp(types, stamp_ns), frame_id=GT_FRAME),
        child_frame_id=SENSOR_FRAME,
        pose=types['geometry_msgs/msg/PoseWithCovariance'](
            pose=pose, covariance=np.zeros(36, dtype=np.float64)
        ),
        twist=types['geometry_msgs/msg/TwistWithCovariance'](
            twist=types['geometry_msgs/msg/Twist'](
                linear=vec(x=linear[0], y=linear[1], z=linear[2]),
                angular=vec(x=angular[0], y=angular[1], z=angular[2]),
            ),
            covariance=np.zeros(36, dtype=np.float64),
        ),
    )


def _twist(T_prev: np.ndarray, T_cur: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular velocity in the current child frame from the increment over dt."""
    from scipy.spatial.transform import Rotation

    if dt_s <= 0.0:
        return np.zeros(3), np.zeros(3)
    delta = np.linalg.inv(T_prev) @ T_cur  # T_prev_cur
    linear = delta[:3, :3].T @ delta[:3, 3] / dt_s
    angular = Rotation.from_matrix(delta[:3, :3]).as_rotvec() / dt_s
    return linear, angular


def _mount_matrix(mount: list[float]) -> np.ndarray:
    from relato_core.geometry.transforms import xyzrpy_to_transform

    if len(mount) != 6:
        raise DataError(f'--mount takes x y z roll pitch yaw (6 numbers), got {len(mount)}')
    return np.asarray(xyzrpy_to_transform(np.asarray(mount, dtype=np.float64)), np.float64)


def _stamps_ns(seq: KittiSequence, frames: list[int], epoch_s: float) -> list[int]:
    epoch_ns = round(epoch_s * _NS)
    if seq.times is None:
        return [epoch_ns + round(f * _RAW_PERIOD_S * _NS) for f in frames]
    if frames[-1] >= len(seq.times):
        raise DataError(f'{seq.path}/times.txt has {len(seq.times)} lines; frame {frames[-1]}')
    stamps = [epoch_ns + round(float(seq.times[f]) * _NS) for f in frames]
    if any(b <= a for a, b in zip(stamps, stamps[1:], strict=False)):
        raise DataError(f'{seq.path}/times.txt: timestamps are not increasing')
    return stamps


def sequence_folder(path: str | Path) -> Path:
    """``path`` itself when it holds ``velodyne/``, else its only ``sequences/NN`` (a dataset
    root as ``relato synth`` writes it).

    Raises:
        DataError: neither, or a root with several sequences (name one).
    """
    path = Path(path)
    if (path / 'velodyne').is_dir() or not (path / 'sequences').is_dir():
        return path
    found = sorted(p for p in (path / 'sequences').iterdir() if (p / 'velodyne').is_dir())
    if len(found) != 1:
        names = [p.name for p in found]
        raise DataError(f'{path}: {len(found)} sequences {names}; give sequences/NN')
    return found[0]


def _time_field(seq: KittiSequence) -> str:
    """The driver's time field for ``seq`` (``sensor.json``; Velodyne ``time`` without one)."""
    name = (seq.sensor_info or {}).get('time_field') or 'time'
    if name not in TIME_FIELDS:
        raise DataError(f'{seq.path}: time_field {name!r} is not one of {sorted(TIME_FIELDS)}')
    return name


def cloud_with_times(
    types: dict[str, type],
    xyz: np.ndarray,
    intensity: np.ndarray,
    times: np.ndarray,
    time_field: str,
    stamp_ns: int,
) -> Any:
    """A PointCloud2 (rosbags classes) with x, y, z, intensity FLOAT32 and a per-point time.

    Args:
        types: a rosbags typestore's ``types``.
        xyz: ``(N, 3)``.
        intensity: ``(N,)``.
        times: ``(N,)`` seconds after the stamp.
        time_field: a driver's field (:data:`relato_core.point_times.TIME_FIELDS`: ``'time'``,
            Velodyne FLOAT32 s relative to the stamp; ``'t'``, Ouster UINT32 ns since the
            scan's start, which is the stamp; ...), written by its convention.
        stamp_ns: the header stamp.

    Returns:
        The message: the time field at offset 16 (``point_step`` 20 for a 4-byte field),
        ``height`` 1.

    Raises:
        DataError: an unknown field, or times the field cannot hold (an Ouster ``t`` before
            the stamp).
    """
    if time_field not in TIME_FIELDS:
        raise DataError(f'time field {time_field!r} is not one of {sorted(TIME_FIELDS)}')
    convention = TIME_FIELDS[time_field]
    num = len(xyz)
    if np.shape(times) != (num,) or np.shape(intensity) != (num,):
        raise DataError(f'{num} points need ({num},) times and intensities')
    raw_times = to_field(times, time_field, stamp_ns)
    names = ('x', 'y', 'z', 'intensity', time_field)
    packed = np.zeros(num, dtype=[(n, '<f4') for n in names[:4]] + [(time_field, raw_times.dtype)])
    with np.errstate(over='ignore', invalid='ignore'):
        for axis, name in enumerate('xyz'):
            packed[name] = xyz[:, axis]
        packed['intensity'] = intensity
    packed[time_field] = raw_times
    field_type = types['sensor_msgs/msg/PointField']
    fields = [
        field_type(
            name=name, offset=4 * k, datatype=7 if k < 4 else convention.datatypes[0], count=1
        )
        for k, name in enumerate(names)
    ]
    xyzi = np.stack([packed[n] for n in names[:4]], axis=1)
    return types['sensor_msgs/msg/PointCloud2'](
        header=types['std_msgs/msg/Header'](stamp=_stamp(types, stamp_ns), frame_id=SENSOR_FRAME),
        height=1,
        width=num,
        fields=fields,
        is_bigendian=False,
        point_step=packed.itemsize,
        row_step=packed.itemsize * num,
        data=packed.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(xyzi).all()),
    )


def convert(
    sequence_dir: str | Path,
    out: str | Path,
    *,
    topic: str = DEFAULT_TOPIC,
    every: int = 1,
    yaw_per_scan_deg: float = 0.0,
    start: int | None = None,
    end: int | None = None,
    storage: str = 'sqlite3',
    epoch_s: float = DEFAULT_EPOCH_S,
    mount: list[float] | None = None,
    ground_truth: str = 'poses',
    progress: bool = True,
) -> BagSummary:
    """Writes a KITTI sequence as a ROS 2 bag (see the module docstring for the layout).

    Args:
        sequence_dir: ``sequences/NN`` (velodyne/, calib.txt, times.txt, poses.txt), a raw
            drive (velodyne/ only: no ground truth, 0.1 s spacing), or a dataset root with one
            ``sequences/NN``.
        out: the bag folder to create (must not exist).
        topic: PointCloud2 topic.
        every: write every N-th frame.
        yaw_per_scan_deg: the k-th written scan is rotated by ``k * yaw`` about z.
        start: first frame id (default: first scan present).
        end: last frame id, inclusive (default: last scan present).
        storage: ``'sqlite3'`` or ``'mcap'``.
        epoch_s: added to ``times.txt``.
        mount: ``base_link -> velodyne`` as ``[x, y, z, roll, pitch, yaw]`` (m, rad).
        ground_truth: ``'poses'`` (poses.txt) or ``'reference'`` (chained
            reference_pairs_icp.txt); see ``ground_truth_poses``.
        progress: show a tqdm bar.

    Returns:
        The summary (also stored in the bag's metadata).

    Raises:
        DataError: bad folder, options, or an existing ``out``.
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
    from tqdm import tqdm

    if storage not in STORAGES:
        raise DataError(f'--storage must be one of {STORAGES}, got {storage!r}')
    if not topic.startswith('/'):
        topic = '/' + topic
    seq = KittiSequence(sequence_folder(sequence_dir))
    frames, missing = select_frames(seq, start, end, every)
    stamps = _stamps_ns(seq, frames, epoch_s)
    gt = None
    if ground_truth == 'reference' or seq.has_poses:
        gt = ground_truth_poses(seq, frames, yaw_per_scan_deg, ground_truth)
    mount = [0.0] * 6 if mount is None else [float(v) for v in mount]
    mount_T = _mount_matrix(mount)
    time_field = _time_field(seq) if seq.point_times(frames[0]) is not None else None
    store = typestore()
    types = store.types
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    out = Path(out)
    summary = BagSummary(
        path=str(out),
        sequence=str(seq.path.resolve()),
        topic=topic,
        frames=frames,
        missing=missing,
        stamps_ns=stamps,
        every=every,
        yaw_per_scan_deg=float(yaw_per_scan_deg),
        epoch_s=float(epoch_s),
        storage=storage,
        has_ground_truth=gt is not None,
        mount=mount,
        ground_truth=ground_truth if gt is not None else 'none',
        time_field=time_field,
    )
    latched = Qos(
        QosHistory.KEEP_LAST,
        1,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        QosTime(0, 0),
        QosTime(0, 0),
        QosLiveliness.AUTOMATIC,
        QosTime(0, 0),
        False,
    )
    from relato_core.pointcloud2 import numpy_to_cloud

    try:
        writer = Writer(out, version=_BAG_VERSION, storage_plugin=plugin)
    except WriterError as err:
        raise DataError(f'cannot create bag {out}: {err}') from err
    with writer:
        cloud_conn = writer.add_connection(topic, 'sensor_msgs/msg/PointCloud2', typestore=store)
        tf_conn = writer.add_connection(
            TF_STATIC_TOPIC,
            'tf2_msgs/msg/TFMessage',
            typestore=store,
            offered_qos_profiles=[latched],
        )
        gt_conn = None
        if gt is not None:
            gt_conn = writer.add_connection(GT_TOPIC, 'nav_msgs/msg/Odometry', typestore=store)
        tf_msg = _tf_static_msg(types, stamps[0], mount_T, seq.Tr)
        writer.write(tf_conn, stamps[0], store.serialize_cdr(tf_msg, 'tf2_msgs/msg/TFMessage'))
        bar = tqdm(
            total=len(frames), desc=f'kitti2bag {seq.name}', unit='scan', disable=not progress
        )
        for k, (frame, stamp) in enumerate(zip(frames, stamps, strict=True)):
            points = seq.scan(frame)
            xyz = points[:, :3]
            if yaw_per_scan_deg:
                xyz = xyz.astype(np.float64) @ rot_z_deg(k * yaw_per_scan_deg)[:3, :3].T
            times = seq.point_times(frame)
            if (times is None) != (time_field is None):
                raise DataError(f'{seq.path}: frame {frame} has per-point times, others not')
            if times is not None:
                msg = cloud_with_times(types, xyz, points[:, 3], times, time_field, stamp)
            else:
                msg = numpy_to_cloud(
                    xyz,
                    points[:, 3],
                    frame_id=SENSOR_FRAME,
                    stamp_ns=stamp,
                    types=types,
                )
            writer.write(
                cloud_conn, stamp, store.serialize_cdr(msg, 'sensor_msgs/msg/PointCloud2')
            )
            summary.num_points += len(points)
            if gt is not None and gt_conn is not None:
                twist = (np.zeros(3), np.zeros(3))
                if k:
                    twist = _twist(gt[k - 1], gt[k], (stamp - stamps[k - 1]) / _NS)
                odom = odometry_msg(types, stamp, gt[k], twist)
                writer.write(gt_conn, stamp, store.serialize_cdr(odom, 'nav_msgs/msg/Odometry'))
            bar.update(1)
        bar.close()
        writer.set_custom_data(METADATA_KEY, summary.to_json())
    return summary


def read_summary(bag: str | Path) -> dict[str, Any] | None:
    """The ``kitti2bag`` summary stored in a bag's ``metadata.yaml``, or None.

    Raises:
        DataError: the bag folder has no readable ``metadata.yaml``.
    """
    path = Path(bag) / 'metadata.yaml'
    try:
        meta = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise DataError(f'{bag}: not a rosbag2 folder ({err})') from err
    custom = (meta.get('rosbag2_bagfile_information') or {}).get('custom_data') or {}
    text = custom.get(METADATA_KEY)
    return None if text is None else json.loads(text)


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato kitti2bag`` arguments."""
    parser.add_argument(
        'sequence',
        type=Path,
        help='KITTI sequences/NN folder, a raw drive, or a root with one sequences/NN',
    )
    parser.add_argument('out', type=Path, help='bag folder to create')
    parser.add_argument('--topic', default=DEFAULT_TOPIC, help='PointCloud2 topic')
    parser.add_argument('--every', type=int, default=1, help='write every N-th frame')
    parser.add_argument(
        '--yaw-per-scan',
        type=float,
        default=0.0,
        metavar='DEG',
        help='rotate the k-th written scan by k*DEG about z (ground truth follows)',
    )
    parser.add_argument('--start', type=int, default=None, help='first frame id')
    parser.add_argument('--end', type=int, default=None, help='last frame id (inclusive)')
    parser.add_argument('--storage', choices=STORAGES, default='sqlite3')
    parser.add_argument(
        '--epoch', type=float, default=DEFAULT_EPOCH_S, help='seconds added to times.txt'
    )
    parser.add_argument(
        '--mount',
        type=float,
        nargs=6,
        default=None,
        metavar=('X', 'Y', 'Z', 'ROLL', 'PITCH', 'YAW'),
        help='base_link -> velodyne in /tf_static (m, rad; default identity)',
    )
    parser.add_argument(
        '--ground-truth',
        choices=GT_SOURCES,
        default='poses',
        help='poses: KITTI poses.txt; reference: chained reference_pairs_icp.txt (dense ICP)',
    )
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> int:
    """Runs the conversion and prints what was written."""
    try:
        summary = convert(
            args.sequence,
            args.out,
            topic=args.topic,
            every=args.every,
            yaw_per_scan_deg=args.yaw_per_scan,
            start=args.start,
            end=args.end,
            storage=args.storage,
            epoch_s=args.epoch,
            mount=args.mount,
            ground_truth=args.ground_truth,
            progress=not args.no_progress,
        )
    except DataError as err:
        print(f'relato kitti2bag: error: {err}', file=sys.stderr)
        return 2
    span = (summary.stamps_ns[-1] - summary.stamps_ns[0]) / _NS
    print(
        f'kitti2bag: wrote {len(summary.frames)} scans (frames {summary.frames[0]}..'
        f'{summary.frames[-1]}, every {summary.every}, {span:.1f} s) to {summary.path} '
        f'on {summary.topic} [{summary.storage}]'
    )
    if summary.missing:
        print(f'kitti2bag: skipped {len(summary.missing)} missing frame(s): {summary.missing}')
    if summary.time_field:
        conv = TIME_FIELDS[summary.time_field]
        print(
            f'kitti2bag: per-point time field {summary.time_field!r} ({conv.driver}: '
            f'{conv.meaning})'
        )
    if summary.yaw_per_scan_deg:
        print(f'kitti2bag: scan k rotated by k * {summary.yaw_per_scan_deg:g} deg about z')
    if summary.has_ground_truth:
        print(
            f'kitti2bag: ground truth ({summary.ground_truth}) on {GT_TOPIC} (velodyne frame), '
            'extrinsics on /tf_static'
        )
    else:
        print('kitti2bag: no poses.txt: no ground truth written')
    return 0

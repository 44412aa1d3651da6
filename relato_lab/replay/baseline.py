"""KISS-ICP on the replayed bag's scans, in this process: the baseline scored beside relato.

``max_range`` 100 m, KISS-ICP's own voxel rule. When a cloud carries a per-point time field (Ouster
``t``, Velodyne ``time``, ...: ``cloud_to_numpy(..., with_times=True)``), KISS-ICP deskews it with
its own constant-velocity model from those times; a cloud without one (or with one time for all
its points, or a time field of the wrong datatype) is registered as it is, as with ``deskew``
off. KISS-ICP 1.3's preprocessor normalises the times to ``[0, 1]`` by their min/max and deskews
to the **last** point's time, so its pose is the sensor's there; it is moved back to the stamp
(times relative to the stamp: ``s0 = -t_min / (t_max - t_min)``) with the motion KISS-ICP
deskewed with, ``T_stamp = T_end exp((s0 - 1) log(delta))``, so that it is scored at the stamp
as relato's poses are (REP 105). Its "latency" is its compute time per scan. :func:`append_kiss`
adds its odometry to the replay's output bag as ``/kiss_icp/odom``, so that ``relato score``
scores both.
"""

from __future__ import annotations

import heapq
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from relato_lab.replay.bag import storage_plugin

__all__ = ['append_kiss', 'run_kiss_icp']


def run_kiss_icp(bag: str | Path) -> tuple[Any, list[float]]:
    """KISS-ICP over the bag's scans, in this process (:func:`append_kiss` records it).

    Args:
        bag: the input bag.

    Returns:
        ``(Trajectory of KISS-ICP poses, per-scan compute times in ms)``.
    """
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    from relato_core.geometry.se3 import se3_exp, se3_log
    from relato_core.pointcloud2 import CloudFormatError
    from relato_lab.replay.bag import bag_clouds
    from relato_lab.scoring import Trajectory
    from relato_ros.pointcloud import cloud_to_numpy

    config = KISSConfig()
    config.data.deskew = True  # only where a cloud brings usable times (else none are passed)
    config.data.max_range = 100.0
    config.mapping.voxel_size = config.data.max_range / 100.0  # kiss_icp's own default rule
    kiss = KissICP(config)
    stamps, poses, times = [], [], []
    for msg in bag_clouds(bag):
        try:
            cloud = cloud_to_numpy(msg, with_times=True)
        except CloudFormatError:  # a time field no driver writes: read without it
            cloud = cloud_to_numpy(msg)
        point_times = _usable_times(cloud.times, len(cloud.xyz))
        delta = kiss.last_delta.copy()  # the motion KISS-ICP deskews this scan with
        t = time.perf_counter()
        # empty timestamps: equal per-point stamps make KISS-ICP abort the process
        stamps_in = np.array([]) if point_times is None else point_times
        kiss.register_frame(np.ascontiguousarray(cloud.xyz), timestamps=stamps_in)
        times.append(1e3 * (time.perf_counter() - t))
        stamps.append(cloud.stamp_ns)
        pose = np.asarray(kiss.last_pose, np.float64).copy()
        if point_times is not None:  # the pose at the last point's time -> at the stamp
            lo, hi = float(point_times.min()), float(point_times.max())
            s0 = -lo / (hi - lo)
            pose = pose @ se3_exp((s0 - 1.0) * se3_log(delta))
        poses.append(pose)
    traj = Trajectory.from_poses(stamps, np.stack(poses), 'odom', 'velodyne')
    return traj, times


def _usable_times(times: np.ndarray | None, n: int) -> np.ndarray | None:
    """``(N,)`` float64 times KISS-ICP can deskew with, or None (none, NaN, all equal)."""
    if times is None or len(times) != n or n == 0:
        return None
    t = np.asarray(times, np.float64)
    if not np.isfinite(t).all() or float(t.max() - t.min()) <= 0.0:
        return None
    return np.ascontiguousarray(t)


def append_kiss(out_bag: Path, traj: Any, times_ms: list[float]) -> None:
    """Rewrites ``out_bag`` with ``/kiss_icp/odom`` added (rosbags writers cannot append).

    The bag is copied into ``out_bag.tmp`` with the new topic merged in time order (the same
    storage, its metadata with KISS-ICP's compute times added), then renamed over it.
    """
    from rosbags.rosbag2 import Reader, Writer

    from relato_lab.data.kitti2bag import odometry_msg, typestore
    from relato_lab.scoring import REPLAY_METADATA_KEY, read_custom_data

    store = typestore()
    tmp = out_bag.with_name(out_bag.name + '.tmp')
    info = read_custom_data(out_bag, REPLAY_METADATA_KEY) or {}
    info['kiss-icp'] = {'latencies_ms': times_ms, 'note': 'in-process compute time per scan'}
    storage = 'mcap' if any(out_bag.glob('*.mcap')) else 'sqlite3'
    with (
        Reader(out_bag) as reader,
        Writer(tmp, version=8, storage_plugin=storage_plugin(storage)) as writer,
    ):
        conns = {}
        for c in reader.connections:
            conns[c.id] = writer.add_connection(
                c.topic,
                c.msgtype,
                typestore=store,
                offered_qos_profiles=c.ext.offered_qos_profiles,
            )
        kconn = writer.add_connection('/kiss_icp/odom', 'nav_msgs/msg/Odometry', typestore=store)
        zero = (np.zeros(3), np.zeros(3))
        kiss = []
        for stamp, T in zip(traj.stamps_ns, traj.poses, strict=True):
            msg = odometry_msg(store.types, int(stamp), T, zero)
            msg.header.frame_id, msg.child_frame_id = 'kiss_odom', 'velodyne'
            kiss.append((int(stamp), kconn, store.serialize_cdr(msg, 'nav_msgs/msg/Odometry')))
        # both streams are in time order: merged, the bag stays one ordered timeline
        recorded = ((t, conns[conn.id], raw) for conn, t, raw in reader.messages())
        for t, conn, raw in heapq.merge(recorded, kiss, key=lambda e: e[0]):
            writer.write(conn, t, raw)
        writer.set_custom_data(REPLAY_METADATA_KEY, json.dumps(info))
    shutil.rmtree(out_bag)
    tmp.rename(out_bag)

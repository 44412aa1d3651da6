"""The bags of a replay: the input's scans and topics read, the output's entries and metadata.

The output bag is one timeline: each message at its header stamp (the scans'), and what has
none (``/diagnostics``) at its arrival mapped onto the scans' stamps (:class:`ScanClock`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.errors import DataError
from relato_lab.replay.recorder import RECORDED_TOPICS

__all__ = [
    'COPIED_TOPICS',
    'STORAGES',
    'ScanClock',
    'bag_clouds',
    'bag_mount',
    'copied_entries',
    'read_scans',
    'read_topic',
    'recorded_entries',
    'storage_plugin',
    'write_replay_metadata',
]

COPIED_TOPICS = ('/ground_truth', '/tf_static')
STORAGES = ('sqlite3', 'mcap')
_NS = 1_000_000_000


def read_scans(bag: Path, topic: str | None) -> tuple[str, list[tuple[int, bytes]]]:
    """(topic, [(header stamp ns, serialized PointCloud2)]) of the bag's cloud topic."""
    from rosbags.rosbag2 import Reader

    from relato_lab.data.kitti2bag import typestore

    store = typestore()
    try:
        reader = Reader(bag)
    except Exception as err:  # noqa: BLE001 - rosbags raises FileNotFoundError / ReaderError
        raise DataError(f'cannot open bag {bag}: {err}') from err
    with reader:
        clouds = [c for c in reader.connections if c.msgtype == 'sensor_msgs/msg/PointCloud2']
        if topic is not None:
            topic = topic if topic.startswith('/') else '/' + topic
            clouds = [c for c in clouds if c.topic == topic]
        if not clouds:
            raise DataError(f'{bag}: no sensor_msgs/PointCloud2 topic {topic or ""}'.strip())
        if len({c.topic for c in clouds}) > 1:
            raise DataError(f'{bag}: several cloud topics {[c.topic for c in clouds]}: --topic')
        scans = []
        for conn, _t, raw in reader.messages(connections=clouds):
            header = store.deserialize_cdr(raw, conn.msgtype).header
            scans.append((header.stamp.sec * _NS + header.stamp.nanosec, bytes(raw)))
    return clouds[0].topic, scans


def bag_clouds(bag: str | Path) -> Iterator[Any]:
    """Every ``sensor_msgs/PointCloud2`` message of a bag, deserialized, in log order (the
    peers' baselines run over them)."""
    from rosbags.rosbag2 import Reader

    from relato_lab.data.kitti2bag import typestore

    store = typestore()
    with Reader(Path(bag)) as reader:
        conns = [c for c in reader.connections if c.msgtype == 'sensor_msgs/msg/PointCloud2']
        if not conns:  # rosbags reads every connection when given none
            return
        for conn, _t, raw in reader.messages(connections=conns):
            yield store.deserialize_cdr(raw, conn.msgtype)


def read_topic(bag: Path, topic: str) -> list[tuple[int, bytes]]:
    """``[(log time, serialized message)]`` of one topic of a bag (empty when absent)."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            return []
        return [(t, bytes(raw)) for _c, t, raw in reader.messages(connections=conns)]


def bag_mount(bag: Path) -> list[float] | None:
    """The ``base_link -> velodyne`` mount a kitti2bag bag declares, when not the identity."""
    from relato_lab.data.kitti2bag import read_summary

    try:
        summary = read_summary(bag)
    except DataError:
        return None
    mount = (summary or {}).get('mount')
    if not mount or not any(float(v) for v in mount):
        return None
    return [float(v) for v in mount]


def storage_plugin(storage: str) -> Any:
    """rosbags' storage plugin of ``'sqlite3'`` or ``'mcap'``."""
    from rosbags.rosbag2 import StoragePlugin

    return StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3


class ScanClock:
    """Maps this process's ``time.monotonic()`` onto the scans' stamps (ns).

    Between two published scans linearly (their publish times -> their stamps), before the
    first and after the last at the wall clock's pace.
    """

    def __init__(self, publish_time: dict[int, float]) -> None:
        pairs = sorted((t, stamp) for stamp, t in publish_time.items())
        self.walls = np.array([t for t, _ in pairs], dtype=np.float64)
        self.stamps = np.array([s for _, s in pairs], dtype=np.float64)

    def __call__(self, t: float) -> int:
        if len(self.walls) == 0:
            return time.time_ns()
        if t <= self.walls[0]:
            return int(self.stamps[0] - (self.walls[0] - t) * _NS)
        if t >= self.walls[-1]:
            return int(self.stamps[-1] + (t - self.walls[-1]) * _NS)
        return int(np.interp(t, self.walls, self.stamps))


def recorded_entries(
    writer: Any, store: Any, recorded: list[tuple[str, float, int | None, bytes]], clock: Any
) -> list[tuple[int, Any, bytes]]:
    """(log time, connection, message) of what was recorded: its header stamp where it has one."""
    conns = {
        name: writer.add_connection(name, msgtype, typestore=store)
        for name, msgtype in RECORDED_TOPICS.items()
    }
    return [
        (stamp if stamp is not None else clock(arrival), conns[name], raw)
        for name, arrival, stamp, raw in recorded
    ]


def copied_entries(
    src: Path, writer: Any, store: Any, topics: tuple[str, ...]
) -> list[tuple[int, Any, bytes]]:
    """(log time, connection, message) of ``topics`` of ``src``, their connections added."""
    from rosbags.rosbag2 import Reader

    entries = []
    with Reader(src) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        if not conns:  # rosbags reads every connection when given none
            return []
        out = {}
        for c in conns:
            out[c.id] = writer.add_connection(
                c.topic,
                c.msgtype,
                typestore=store,
                offered_qos_profiles=c.ext.offered_qos_profiles,
            )
        for conn, t, raw in reader.messages(connections=conns):
            entries.append((t, out[conn.id], bytes(raw)))
    return entries


def write_replay_metadata(
    writer: Any, relato: dict[str, Any], mount: list[float] | None, bag: Path
) -> None:
    """The output bag's custom data: the run's summary, the source bag, the mounting.

    Args:
        writer: the open output bag.
        relato: the run's summary with its ``latencies_ms``.
        mount: ``base_link -> sensor`` x y z roll pitch yaw given to the node, or None.
        bag: the input bag (its kitti2bag summary names the sequence).
    """
    from relato_lab.data.kitti2bag import read_summary
    from relato_lab.scoring import REPLAY_METADATA_KEY

    info: dict[str, Any] = {'relato': relato}
    try:
        source = read_summary(bag)
    except DataError:
        source = None
    info['source_bag'] = str(bag.resolve())
    if mount is not None:
        from relato_core.geometry.transforms import xyzrpy_to_transform

        T = np.asarray(xyzrpy_to_transform(np.asarray(mount, dtype=np.float64)))
        info['extrinsic'] = T.reshape(-1).tolist()  # T_base_sensor, for the scoring
    if source is not None:
        info['source'] = {k: source[k] for k in ('sequence', 'every', 'yaw_per_scan_deg')}
    writer.set_custom_data(REPLAY_METADATA_KEY, json.dumps(info))

"""``relato replay BAG``: a bag through the live registration node over DDS, recorded and scored.

What it does, in order:

1. Starts ``registration_node`` as a user would: the executable of the colcon install
   (``<prefix of relato_ros>/lib/relato_ros/registration_node``, found through the ament
   index), in its own process, with ``-p node.reliable_qos:=true``, the node's ``points``
   remapped to the bag's cloud topic, ``-p node.diagnostics_period:=0.2`` (its counters say
   when a scan was consumed without odometry) and every ``--param k:=v`` given. Its log goes
   to ``OUT/node.log``.
2. Waits until the node is up (its ``/diagnostics`` arrive and it subscribed to the clouds).
3. Publishes the bag's PointCloud2 messages (the serialized bytes as recorded) over DDS:
   ``--rate recorded`` at the stamps' pace (``--speed`` times), never waiting: the node drops
   what it cannot keep up with and the drops are reported (the node's own counters, and
   ``not_received_by_node``: scans its DDS reader replaced before it took them);
   ``--rate fast``: the next scan
   goes out once the node answered the previous one (its odometry arrived, or its diagnostics
   counted the scan as skipped / failed / dropped), or after ``--timeout`` seconds, which is
   counted and reported. Nothing is dropped silently.
   The input's ``/tf_static`` (the mounting) is published to the node first, latched
   (transient local), as a robot's ``robot_state_publisher`` would.
4. Records what the node publishes (``/odom``, ``/tf``, ``/relative_transform``,
   ``/diagnostics``) into ``OUT/bag`` (rosbags; ``--storage sqlite3`` or ``mcap``), with copies
   of the input's ``/ground_truth`` and ``/tf_static`` and, with ``--compare-kiss``, KISS-ICP's
   odometry on ``/kiss_icp/odom``, so that ``relato score OUT/bag`` re-scores it alone. MCAP
   also records the clouds (``/points`` as published, in the sensor frame): Foxglove opens
   ``OUT/bag/bag.mcap`` as is (ros2msg schemas, cdr) and shows the clouds in ``odom``
   through ``/tf`` + ``/tf_static``. One timeline: each message at its header stamp (the
   scans'), ``/diagnostics`` at its arrival mapped onto the scans' stamps.
5. Writes the map: the registered scans accumulated into one voxel-downsampled cloud,
   ``OUT/map.ply`` and the top view ``OUT/map.png`` (``relato_ros.replay_map``).
6. Scores (``relato_lab.scoring``): prints a table, writes ``OUT/score.json`` and the
   top view ``OUT/trajectory.png``.

The latency reported is publish -> odometry arrival in this process (DDS transport of the
cloud, conversion, registration, publication). KISS-ICP runs in this process on the same
scans read from the bag (``deskew`` off, no per-point timestamps); its "latency" is its
compute time per scan.

Example:
    relato replay /tmp/seq00_bag --rate fast --out /tmp/seq00_run --compare-kiss
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.errors import DataError, RelatoError
from relato_ros.replay_map import DEFAULT_VOXEL_M

__all__ = [
    'DONE_COUNTERS',
    'ReplayError',
    'ReplayResult',
    'STORAGES',
    'configure',
    'find_node_executable',
    'replay',
    'run',
    'run_kiss_icp',
]

NODE_PACKAGE = 'relato_ros'
NODE_EXECUTABLE = 'registration_node'
# /diagnostics counters of the node whose sum is the number of scans it has finished with
DONE_COUNTERS = (
    'processed',
    'skipped',
    'failed',
    'dropped_busy',
    'dropped_stale',
    'dropped_reset',
)
RECORDED_TOPICS = {
    '/odom': 'nav_msgs/msg/Odometry',
    '/tf': 'tf2_msgs/msg/TFMessage',
    '/relative_transform': 'geometry_msgs/msg/TransformStamped',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
COPIED_TOPICS = ('/ground_truth', '/tf_static')
STORAGES = ('sqlite3', 'mcap')
OUTPUT_FILES = ('bag', 'bag.tmp', 'score.json', 'trajectory.png', 'node.log', 'map.ply', 'map.png')
_NS = 1_000_000_000


class ReplayError(RelatoError):
    """The node could not be started, or died, or the bag cannot be replayed."""


@dataclass
class ReplayResult:
    """What a replay did (everything but the scores)."""

    out_dir: Path
    out_bag: Path
    published: int = 0
    odometry: int = 0
    relative: int = 0
    timeouts: int = 0
    node_no_output: int = 0  # consumed by the node without odometry (its counters say so)
    not_received: int = 0  # published but never counted as received by the node (DDS history)
    node_counters: dict[str, int] = field(default_factory=dict)
    latencies_ms: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    node_command: list[str] = field(default_factory=list)
    rate: str = 'fast'
    mount: list[float] | None = None  # base_link -> sensor given to the node, when not identity
    storage: str = 'sqlite3'
    map: Any = None  # replay_map.MapResult, when the map was written
    map_error: str = ''  # why not, otherwise

    def summary(self) -> dict[str, Any]:
        return {
            'published': self.published,
            'odometry_received': self.odometry,
            'relative_received': self.relative,
            'timeouts': self.timeouts,
            'node_no_output': self.node_no_output,
            'not_received_by_node': self.not_received,
            'node_counters': self.node_counters,
            'wall_s': round(self.wall_s, 2),
            'rate': self.rate,
            'storage': self.storage,
            'map': self.map.summary() if self.map is not None else self.map_error,
            'node_command': ' '.join(self.node_command),
            'note': 'scan published -> its odometry received, over DDS',
        }


def find_node_executable() -> Path:
    """``lib/relato_ros/registration_node`` of the installed package (the ament index).

    Raises:
        ReplayError: the package is not installed (run tools/setup.sh, source tools/env.sh).
    """
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(NODE_PACKAGE))
    except PackageNotFoundError as err:
        raise ReplayError(
            f'package {NODE_PACKAGE!r} is not in the ament index (AMENT_PREFIX_PATH): run '
            'tools/setup.sh and `source tools/env.sh` first'
        ) from err
    exe = prefix / 'lib' / NODE_PACKAGE / NODE_EXECUTABLE
    if not os.access(exe, os.X_OK):
        raise ReplayError(f'{exe} is missing or not executable: rebuild with tools/setup.sh')
    return exe


def _read_scans(bag: Path, topic: str | None) -> tuple[str, list[tuple[int, bytes]]]:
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


class _Recorder:
    """The replay's own rclpy node: publisher of clouds, raw subscriptions written to the bag."""

    def __init__(self, context: Any, topic: str, store: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        self.node = Node('relato_replay', context=context)
        reliable = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=100,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        self.publisher = self.node.create_publisher(PointCloud2, topic, reliable)
        self.tf_static = None
        classes: dict[str, Any] = {'/odom': Odometry, '/relative_transform': TransformStamped}
        classes['/diagnostics'] = DiagnosticArray
        try:
            from tf2_msgs.msg import TFMessage

            from relato_ros.tf import TF_STATIC_TOPIC, tf_broadcaster_qos

            latched = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=1,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL,
            )
            self.tf_static = self.node.create_publisher(TFMessage, TF_STATIC_TOPIC, latched)
            classes['/tf'] = TFMessage
        except ImportError:  # no tf2_msgs (tools/setup.sh builds it): no /tf to record
            pass
        self.store = store
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.odom_arrival: dict[int, float] = {}
        self.relative_stamps: set[int] = set()
        self.counters: dict[str, int] = {}
        self.diagnostics = 0
        # sqlite3 objects stay in the thread that made them: the bag is written at the end;
        # (topic, monotonic arrival, header stamp ns or None, serialized message)
        self.recorded: list[tuple[str, float, int | None, bytes]] = []
        self.subscriptions = [
            self.node.create_subscription(
                classes[name],
                name,
                self._callback(name),
                tf_broadcaster_qos() if name == '/tf' else reliable,
                raw=True,
            )  # fmt: skip
            for name in RECORDED_TOPICS
            if name in classes
        ]

    def _callback(self, name: str):
        msgtype = RECORDED_TOPICS[name]

        def on_message(raw: bytes) -> None:
            now = time.monotonic()
            msg = self.store.deserialize_cdr(raw, msgtype)
            header = getattr(msg, 'header', None)
            if name == '/tf' and msg.transforms:
                header = msg.transforms[0].header
            stamp = None
            if header is not None and name != '/diagnostics':
                stamp = header.stamp.sec * _NS + header.stamp.nanosec
            with self.changed:
                self.recorded.append((name, now, stamp, raw))
                if name == '/odom':
                    self.odom_arrival.setdefault(stamp, now)
                elif name == '/relative_transform':
                    self.relative_stamps.add(stamp)
                elif name == '/diagnostics':
                    self.diagnostics += 1
                    for status in msg.status:
                        values = {kv.key: kv.value for kv in status.values}
                        if all(k in values for k in ('received', 'processed', 'failed')):
                            self.counters = {
                                k: int(v) for k, v in values.items() if v.lstrip('-').isdigit()
                            }
                self.changed.notify_all()

        return on_message

    def node_done(self) -> int:
        """Scans the node has finished with, by its own counters (lock held by the caller)."""
        return sum(self.counters.get(k, 0) for k in DONE_COUNTERS)

    def subscriber_count(self) -> int:
        return self.publisher.get_subscription_count()


def _bag_mount(bag: Path) -> list[float] | None:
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


def check_node_params(params: list[str], params_file: Path | None = None) -> None:
    """Refuses node overrides the node would refuse or ignore, before anything starts.

    ``section.field:=value`` is parsed as ROS parses it (YAML) and applied to the default
    config: an unknown name (rclpy would silently ignore it) or an invalid value (the node would
    die at start) is an error here, with the reason.

    Raises:
        ReplayError: a malformed override or a missing ``params_file``.
        ConfigError: an unknown parameter or an invalid value.
    """
    import yaml

    from relato_core.config import RelatoConfig
    from relato_core.errors import ConfigError
    from relato_ros.parameters import apply_changes

    changes = {}
    for p in params:
        name, sep, text = p.partition(':=')
        if not sep or not name:
            raise ReplayError(f'--param takes section.field:=value, got {p!r}')
        try:
            changes[name] = yaml.safe_load(text) if text else ''
        except yaml.YAMLError as err:
            raise ReplayError(f'--param {p!r}: the value is not valid YAML ({err})') from err
    try:
        apply_changes(RelatoConfig(), changes)
    except ConfigError as err:
        raise ConfigError(f'--param: {err}') from err
    if params_file is not None and not Path(params_file).is_file():
        raise ReplayError(f'--params-file {params_file}: no such file')


def _node_command(exe: Path, topic: str, params: list[str], params_file: Path | None) -> list:
    cmd = [str(exe), '--ros-args', '-r', f'points:={topic}', '-p', 'node.reliable_qos:=true']
    if not any(p.startswith('node.diagnostics_period:=') for p in params):
        cmd += ['-p', 'node.diagnostics_period:=0.2']
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    for p in params:
        if ':=' not in p:
            raise ReplayError(f'--param takes section.field:=value, got {p!r}')
        cmd += ['-p', p]
    return cmd


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    for sig, wait_s in ((signal.SIGINT, 10.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def _tail(path: Path, lines: int = 25) -> str:
    try:
        return '\n'.join(path.read_text(errors='replace').splitlines()[-lines:])
    except OSError:
        return ''


def replay(
    bag: str | Path,
    out_dir: str | Path,
    *,
    rate: str = 'fast',
    speed: float = 1.0,
    timeout_s: float = 30.0,
    startup_timeout_s: float = 120.0,
    params: list[str] | None = None,
    params_file: str | Path | None = None,
    topic: str | None = None,
    progress: bool = True,
    storage: str = 'sqlite3',
    map_voxel: float = DEFAULT_VOXEL_M,
) -> ReplayResult:
    """Replays a bag's clouds through a freshly started registration node and records it.

    Args:
        bag: input bag (``relato kitti2bag``).
        out_dir: folder for ``bag/``, ``node.log`` (created; must not hold a ``bag/``).
        rate: ``'fast'`` (lock-step with the node) or ``'recorded'`` (the stamps' pace).
        speed: pace factor for ``'recorded'``.
        timeout_s: per-scan wait in ``'fast'`` mode (counted when it expires).
        startup_timeout_s: how long the node may take to come up.
        params: ``section.field:=value`` ROS parameter overrides for the node.
        params_file: a ROS params YAML for the node.
        topic: the bag's cloud topic (default: its only PointCloud2 topic).
        progress: tqdm bar.
        storage: of the output bag, ``'sqlite3'`` or ``'mcap'`` (which also records the clouds).
        map_voxel: voxel of ``map.ply`` / ``map.png`` (m).

    Returns:
        The replay's counts and latencies (the output bag is closed; ``map`` written, or
        ``map_error`` says why not).

    Raises:
        DataError: unreadable bag. ReplayError: the node cannot be started or died.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosbags.rosbag2 import Writer
    from tqdm import tqdm

    from relato_lab.data.kitti2bag import typestore

    if rate not in ('fast', 'recorded'):
        raise ReplayError(f"--rate must be 'fast' or 'recorded', got {rate!r}")
    if storage not in STORAGES:
        raise ReplayError(f'--storage must be one of {STORAGES}, got {storage!r}')
    bag, out_dir = Path(bag), Path(out_dir)
    domain = os.environ.get('ROS_DOMAIN_ID', '0') or '0'
    if not domain.isdigit() or int(domain) > 232:  # Fast DDS aborts the process beyond 232
        raise ReplayError(f'ROS_DOMAIN_ID={domain!r}: must be an integer in 0..232')
    check_node_params(list(params or []), params_file)
    topic, scans = _read_scans(bag, topic)
    exe = find_node_executable()
    out_dir.mkdir(parents=True, exist_ok=True)
    out_bag = out_dir / 'bag'
    if out_bag.exists():
        raise ReplayError(f'{out_bag} exists already (choose another --out or --overwrite)')
    params = list(params or [])
    extrinsic = _bag_mount(bag)
    if extrinsic is not None and not any(p.startswith('node.sensor_extrinsic:=') for p in params):
        params.append('node.sensor_extrinsic:=[' + ', '.join(f'{v!r}' for v in extrinsic) + ']')
    cmd = _node_command(exe, topic, params, Path(params_file) if params_file else None)
    result = ReplayResult(out_dir=out_dir, out_bag=out_bag, node_command=cmd, rate=rate)
    result.mount = extrinsic
    result.storage = storage
    store = typestore()
    tf_static = _read_topic(bag, '/tf_static')
    log_path = out_dir / 'node.log'
    context = rclpy.Context()
    rclpy.init(context=context)
    writer = Writer(out_bag, version=8, storage_plugin=_plugin(storage))
    writer.open()
    proc = None
    rec = None
    executor = None
    spin_thread = None
    publish_time: dict[int, float] = {}
    t_start = time.monotonic()
    try:
        try:
            rec = _Recorder(context, topic, store)
        except Exception as err:  # noqa: BLE001 - rclpy raises RCLError and others
            raise ReplayError(f'cannot create the replay node: {err}') from err
        if rec.tf_static is not None:  # the mounting, latched, before the node starts
            for _t, raw in tf_static:
                rec.tf_static.publish(raw)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(rec.node)
        spin_thread = threading.Thread(target=executor.spin, daemon=True)
        spin_thread.start()
        with open(log_path, 'wb') as log:
            proc = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )

        def check_alive() -> None:
            if not spin_thread.is_alive():
                raise ReplayError('the replay executor stopped (see the traceback above)')
            if proc.poll() is not None:
                raise ReplayError(
                    f'registration_node exited with code {proc.returncode}; its log '
                    f'({log_path}):\n{_tail(log_path)}'
                )

        deadline = time.monotonic() + startup_timeout_s
        with rec.changed:
            while not (rec.diagnostics and rec.subscriber_count() >= 1):
                check_alive()
                if time.monotonic() > deadline:
                    raise ReplayError(
                        f'registration_node not up after {startup_timeout_s:.0f} s; its log:\n'
                        f'{_tail(log_path)}'
                    )
                rec.changed.wait(timeout=0.2)
        done_before = rec.node_done()
        received_before = rec.counters.get('received', 0)
        bar = tqdm(total=len(scans), desc='replay', unit='scan', disable=not progress)
        stamp0 = scans[0][0]
        t0 = time.monotonic()
        for k, (stamp, raw) in enumerate(scans):
            if rate == 'recorded':
                due = t0 + (stamp - stamp0) / _NS / speed
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            check_alive()
            publish_time[stamp] = time.monotonic()
            rec.publisher.publish(raw)
            result.published += 1
            if rate == 'fast':
                wait_until = time.monotonic() + timeout_s
                with rec.changed:
                    while stamp not in rec.odom_arrival and rec.node_done() - done_before <= k:
                        remaining = wait_until - time.monotonic()
                        if remaining <= 0:
                            result.timeouts += 1
                            break
                        rec.changed.wait(timeout=min(remaining, 0.5))
                        check_alive()
            bar.update(1)
        bar.close()
        # let the node finish: every scan answered; or all it received answered and nothing
        # new for a few diagnostics periods (the rest never reached it); or stuck for timeout_s
        last_change, last_state = time.monotonic(), None
        with rec.changed:
            while rec.node_done() - done_before < len(scans):
                state = (len(rec.odom_arrival), rec.node_done(), rec.counters.get('received'))
                if state != last_state:
                    last_state, last_change = state, time.monotonic()
                received = rec.counters.get('received', 0) - received_before
                idle = time.monotonic() - last_change
                if idle > timeout_s or (rec.node_done() - done_before >= received and idle > 2.0):
                    break
                rec.changed.wait(timeout=0.5)
        time.sleep(0.5)  # the last diagnostics and relative transform
        with rec.changed:
            result.odometry = sum(1 for s in publish_time if s in rec.odom_arrival)
            result.relative = len(rec.relative_stamps & set(publish_time))
            result.latencies_ms = [
                1e3 * (rec.odom_arrival[s] - t) for s, t in publish_time.items()
                if s in rec.odom_arrival
            ]  # fmt: skip
            result.node_counters = dict(rec.counters)
            done = rec.node_done() - done_before
            result.node_no_output = max(0, min(done, result.published) - result.odometry)
            received = rec.counters.get('received', 0) - received_before
            result.not_received = max(0, result.published - received)
    finally:
        if proc is not None:
            _stop(proc)
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        rclpy.try_shutdown(context=context)
        if spin_thread is not None:
            spin_thread.join(timeout=5.0)
        result.wall_s = time.monotonic() - t_start
        recorded = list(rec.recorded) if rec is not None else []
        clock = _ScanClock(publish_time)
        try:
            entries = _recorded_entries(writer, store, recorded, clock)
            if storage == 'mcap':
                conn = writer.add_connection(topic, 'sensor_msgs/msg/PointCloud2', typestore=store)
                entries += [(stamp, conn, raw) for stamp, raw in scans if stamp in publish_time]
            entries += _copied_entries(bag, writer, store, COPIED_TOPICS)
            entries.sort(key=lambda e: e[0])  # one timeline, in order
            for t, conn, raw in entries:
                writer.write(conn, t, raw)
        finally:
            _write_replay_metadata(writer, result, bag)
            writer.close()
    _write_map_of_run(result, bag, scans, recorded, tf_static, store, map_voxel)
    return result


def _plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin

    return StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3


class _ScanClock:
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


def _recorded_entries(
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


def _read_topic(bag: Path, topic: str) -> list[tuple[int, bytes]]:
    """``[(log time, serialized message)]`` of one topic of a bag (empty when absent)."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            return []
        return [(t, bytes(raw)) for _c, t, raw in reader.messages(connections=conns)]


def _copied_entries(
    src: Path, writer: Any, store: Any, topics: tuple[str, ...]
) -> list[tuple[int, Any, bytes]]:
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


def _write_map_of_run(
    result: ReplayResult,
    bag: Path,
    scans: list[tuple[int, bytes]],
    recorded: list[tuple[str, float, int | None, bytes]],
    tf_static: list[tuple[int, bytes]],
    store: Any,
    voxel: float,
) -> None:
    """``map.ply`` + ``map.png`` of the run into ``result`` (or why not into ``map_error``).

    The scans with an odometry, ``T_odom_sensor = T_odom_base @ T_base_sensor``; the mounting
    from the input's ``/tf_static`` (as the node takes it), else the one given to the node.
    """
    from relato_core.geometry.transforms import xyzrpy_to_transform
    from relato_lab.scoring import read_odometry
    from relato_ros.pointcloud import CloudFormatError, cloud_to_numpy
    from relato_ros.replay_map import write_map
    from relato_ros.tf import StaticTfBuffer, TfLookupError

    poses, base = {}, 'base_link'
    for name, _arrival, stamp, raw in recorded:
        if name == '/odom' and stamp is not None:
            msg = store.deserialize_cdr(raw, RECORDED_TOPICS[name])
            poses.setdefault(stamp, _pose(msg.pose.pose.position, msg.pose.pose.orientation))
            base = msg.child_frame_id or base
    registered = [(stamp, raw) for stamp, raw in scans if stamp in poses]
    if not registered:
        result.map_error = 'no odometry: no map'
        return
    static = StaticTfBuffer()
    for _t, raw in tf_static:
        static.add_message(store.deserialize_cdr(raw, 'tf2_msgs/msg/TFMessage'))
    mount = np.eye(4)
    if result.mount is not None:
        mount = np.asarray(xyzrpy_to_transform(np.asarray(result.mount)), np.float64)
    frame = store.deserialize_cdr(registered[0][1], 'sensor_msgs/msg/PointCloud2').header.frame_id
    if frame == base:
        mount = np.eye(4)
    else:
        try:
            mount = static.lookup(base, frame)
        except TfLookupError:
            pass
    sensor = {stamp: poses[stamp] @ mount for stamp, _raw in registered}  # T_odom_sensor

    def clouds():  # one at a time: a long drive never sits in memory
        for stamp, raw in registered:
            try:
                cloud = cloud_to_numpy(store.deserialize_cdr(raw, 'sensor_msgs/msg/PointCloud2'))
            except CloudFormatError:
                continue
            yield cloud.xyz, sensor[stamp]

    try:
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
        result.map = write_map(result.out_dir, clouds(), path_xy, gt_xy, voxel=voxel, title=title)
    except (DataError, ValueError, OSError) as err:
        result.map_error = f'no map: {err}'


def _pose(p: Any, q: Any) -> np.ndarray:
    from relato_core.geometry.transforms import matrix_from_quaternion

    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(np.array([q.x, q.y, q.z, q.w], dtype=np.float64))
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def _write_replay_metadata(writer: Any, result: ReplayResult, bag: Path) -> None:
    from relato_lab.data.kitti2bag import read_summary
    from relato_lab.scoring import REPLAY_METADATA_KEY

    info: dict[str, Any] = {'relato': {**result.summary(), 'latencies_ms': result.latencies_ms}}
    try:
        source = read_summary(bag)
    except DataError:
        source = None
    info['source_bag'] = str(bag.resolve())
    if result.mount is not None:
        from relato_core.geometry.transforms import xyzrpy_to_transform

        T = np.asarray(xyzrpy_to_transform(np.asarray(result.mount, dtype=np.float64)))
        info['extrinsic'] = T.reshape(-1).tolist()  # T_base_sensor, for the scoring
    if source is not None:
        info['source'] = {k: source[k] for k in ('sequence', 'every', 'yaw_per_scan_deg')}
    writer.set_custom_data(REPLAY_METADATA_KEY, json.dumps(info))


def run_kiss_icp(bag: str | Path, writer_bag: Path | None = None) -> tuple[Any, list[float]]:
    """KISS-ICP over the bag's scans, in this process.

    Args:
        bag: the input bag.
        writer_bag: an output bag folder to append ``/kiss_icp/odom`` to (rewritten in place:
            rosbags cannot append, so it is copied into a new bag).

    Returns:
        ``(Trajectory of KISS-ICP poses, per-scan compute times in ms)``.
    """
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP
    from rosbags.rosbag2 import Reader

    from relato_lab.data.kitti2bag import typestore
    from relato_lab.scoring import Trajectory
    from relato_ros.pointcloud import cloud_to_numpy

    config = KISSConfig()
    config.data.deskew = False
    config.data.max_range = 100.0
    config.mapping.voxel_size = config.data.max_range / 100.0  # kiss_icp's own default rule
    kiss = KissICP(config)
    store = typestore()
    stamps, poses, times = [], [], []
    with Reader(Path(bag)) as reader:
        conns = [c for c in reader.connections if c.msgtype == 'sensor_msgs/msg/PointCloud2']
        for conn, _t, raw in reader.messages(connections=conns):
            cloud = cloud_to_numpy(store.deserialize_cdr(raw, conn.msgtype))
            t = time.perf_counter()
            # empty timestamps: zero per-point stamps make KISS-ICP abort the process
            kiss.register_frame(np.ascontiguousarray(cloud.xyz), timestamps=np.array([]))
            times.append(1e3 * (time.perf_counter() - t))
            stamps.append(cloud.stamp_ns)
            poses.append(kiss.last_pose.copy())
    traj = Trajectory.from_poses(stamps, np.stack(poses), 'odom', 'velodyne')
    return traj, times


def _append_kiss(out_bag: Path, traj: Any, times_ms: list[float]) -> None:
    """Rewrites ``out_bag`` with ``/kiss_icp/odom`` added (rosbags writers cannot append)."""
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
        Writer(tmp, version=8, storage_plugin=_plugin(storage)) as writer,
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


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato replay`` arguments."""
    parser.add_argument('bag', type=Path, help='input bag (relato kitti2bag)')
    parser.add_argument(
        '--out', type=Path, default=None, help='output folder (default BAG_replay)'
    )
    parser.add_argument('--overwrite', action='store_true', help='replace an existing output')
    parser.add_argument(
        '--rate',
        choices=('fast', 'recorded'),
        default='fast',
        help="fast: next scan once the node answered; recorded: the stamps' pace",
    )
    parser.add_argument('--speed', type=float, default=1.0, help='pace factor (recorded)')
    parser.add_argument('--timeout', type=float, default=30.0, help='per-scan wait (s, fast)')
    parser.add_argument('--startup-timeout', type=float, default=120.0, help='node start (s)')
    parser.add_argument('--topic', default=None, help="the bag's cloud topic (default: its only)")
    parser.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='SECTION.FIELD:=VALUE',
        help='node parameter, e.g. pipeline.coarse:=fpfh (repeatable)',
    )
    parser.add_argument('--params-file', type=Path, default=None, help='ROS params YAML')
    parser.add_argument('--compare-kiss', action='store_true', help='also score KISS-ICP')
    parser.add_argument(
        '--storage',
        choices=STORAGES,
        default='sqlite3',
        help='output bag format; mcap also records the clouds (Foxglove opens it as is)',
    )
    parser.add_argument(
        '--map-voxel', type=float, default=DEFAULT_VOXEL_M, help='voxel of map.ply/png (m)'
    )
    parser.add_argument('--no-progress', action='store_true')


def _print_outputs(result: ReplayResult) -> None:
    if result.map is not None:
        m = result.map
        print(f'replay: map of {m.num_scans} scans, {m.num_points} points ({m.voxel_m:g} m '
              f'voxels): {m.ply}, {m.png}')  # fmt: skip
    else:
        print(f'replay: {result.map_error}')
    for mcap in sorted(result.out_bag.glob('*.mcap')):
        print(f'replay: MCAP for Foxglove (clouds, /tf, /odom, ground truth): {mcap}')


def run(args: argparse.Namespace) -> int:
    """Replays, scores, prints the table and where the files are."""
    from relato_lab.scoring import format_table, read_odometry, score_bags, write_report

    out = args.out or args.bag.with_name(args.bag.name + '_replay')
    if args.overwrite:
        for name in OUTPUT_FILES:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    try:
        print(f'replay: starting registration_node and replaying {args.bag} ({args.rate})')
        result = replay(
            args.bag,
            out,
            rate=args.rate,
            speed=args.speed,
            timeout_s=args.timeout,
            startup_timeout_s=args.startup_timeout,
            params=args.param,
            params_file=args.params_file,
            topic=args.topic,
            progress=not args.no_progress,
            storage=args.storage,
            map_voxel=args.map_voxel,
        )
        s = result.summary()
        print(
            f'replay: published {s["published"]} scans, odometry for {s["odometry_received"]}, '
            f'node consumed {s["node_no_output"]} without odometry, {s["timeouts"]} timeouts, '
            f'{s["wall_s"]} s'
        )
        if result.not_received:
            print(
                f'replay: {result.not_received} scan(s) never reached the node (its DDS reader '
                'kept only the newest node.queue_depth of them)'
            )
        if args.compare_kiss:
            print('replay: running KISS-ICP on the same scans (in-process)')
            traj, times = run_kiss_icp(args.bag)
            _append_kiss(result.out_bag, traj, times)
        _print_outputs(result)  # after the rewrite: the MCAP's final name
        if len(read_odometry(result.out_bag, '/ground_truth')) < 2:
            print(f'replay: {args.bag} has no /ground_truth: recorded, not scored')
            print(f'replay: recorded bag {result.out_bag}, node log {out / "node.log"}')
            return 0
        scores, gt, trajs = score_bags(result.out_bag, result.out_bag)
    except (RelatoError, DataError) as err:
        print(f'relato replay: error: {err}', file=sys.stderr)
        return 1
    print(format_table(scores))
    print(f'node parameters: {" ".join(args.param) or "(the defaults)"}')
    json_path, png_path = out / 'score.json', out / 'trajectory.png'
    title = f'{args.bag.name}, top view; node: {" ".join(args.param) or "defaults"}'
    write_report(scores, gt, trajs, json_path, png_path, title)
    print(f'replay: recorded bag {result.out_bag}')
    print(f'replay: scores {json_path}')
    print(f'replay: top view {png_path}')
    print(f'replay: node log {out / "node.log"}')
    return 0

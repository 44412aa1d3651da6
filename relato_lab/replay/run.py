"""The replay itself: start the node, play the bag into it over DDS, record what it publishes.

:func:`replay` does steps 1-5 of ``relato replay`` (see the package): the node is started
(``node_process``), the bag's clouds published by the replay's own node (``recorder``) at the
chosen rate, what the node publishes recorded into ``OUT/bag`` (``bag``) and the map written
(``map``). Scoring is the command's (``cli``).
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relato_core.errors import DataError
from relato_lab.replay.bag import (
    COPIED_TOPICS,
    STORAGES,
    ScanClock,
    bag_mount,
    copied_entries,
    read_scans,
    read_topic,
    recorded_entries,
    storage_plugin,
    write_replay_metadata,
)
from relato_lab.replay.map import DEFAULT_VOXEL_M, MapResult, write_run_map
from relato_lab.replay.node_process import (
    ReplayError,
    check_node_params,
    find_node_executable,
    log_tail,
    node_command,
    stop_node,
)
from relato_lab.replay.recorder import Recorder

__all__ = ['OUTPUT_FILES', 'ReplayResult', 'replay']

OUTPUT_FILES = ('bag', 'bag.tmp', 'score.json', 'trajectory.png', 'node.log', 'map.ply', 'map.png')
_NS = 1_000_000_000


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
    map: MapResult | None = None  # when the map was written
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
    if not map_voxel >= 0:
        raise ReplayError(f'--map-voxel must be >= 0 m, got {map_voxel!r}')
    bag, out_dir = Path(bag), Path(out_dir)
    domain = os.environ.get('ROS_DOMAIN_ID', '0') or '0'
    if not domain.isdigit() or int(domain) > 232:  # Fast DDS aborts the process beyond 232
        raise ReplayError(f'ROS_DOMAIN_ID={domain!r}: must be an integer in 0..232')
    check_node_params(list(params or []), params_file)
    topic, scans = read_scans(bag, topic)
    exe = find_node_executable()
    out_dir.mkdir(parents=True, exist_ok=True)
    out_bag = out_dir / 'bag'
    if out_bag.exists():
        raise ReplayError(f'{out_bag} exists already (choose another --out or --overwrite)')
    params = list(params or [])
    extrinsic = bag_mount(bag)
    if extrinsic is not None and not any(p.startswith('node.sensor_extrinsic:=') for p in params):
        params.append('node.sensor_extrinsic:=[' + ', '.join(f'{v!r}' for v in extrinsic) + ']')
    cmd = node_command(exe, topic, params, Path(params_file) if params_file else None)
    result = ReplayResult(out_dir=out_dir, out_bag=out_bag, node_command=cmd, rate=rate)
    result.mount = extrinsic
    result.storage = storage
    store = typestore()
    tf_static = read_topic(bag, '/tf_static')
    log_path = out_dir / 'node.log'
    context = rclpy.Context()
    rclpy.init(context=context)
    writer = Writer(out_bag, version=8, storage_plugin=storage_plugin(storage))
    writer.open()
    proc = None
    rec = None
    executor = None
    spin_thread = None
    publish_time: dict[int, float] = {}
    t_start = time.monotonic()
    try:
        try:
            rec = Recorder(context, topic, store)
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
                    f'({log_path}):\n{log_tail(log_path)}'
                )

        deadline = time.monotonic() + startup_timeout_s
        with rec.changed:
            while not (rec.diagnostics and rec.subscriber_count() >= 1):
                check_alive()
                if time.monotonic() > deadline:
                    raise ReplayError(
                        f'registration_node not up after {startup_timeout_s:.0f} s; its log:\n'
                        f'{log_tail(log_path)}'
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
            stop_node(proc)
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        rclpy.try_shutdown(context=context)
        if spin_thread is not None:
            spin_thread.join(timeout=5.0)
        result.wall_s = time.monotonic() - t_start
        recorded = list(rec.recorded) if rec is not None else []
        clock = ScanClock(publish_time)
        try:
            entries = recorded_entries(writer, store, recorded, clock)
            if storage == 'mcap':
                conn = writer.add_connection(topic, 'sensor_msgs/msg/PointCloud2', typestore=store)
                entries += [(stamp, conn, raw) for stamp, raw in scans if stamp in publish_time]
            entries += copied_entries(bag, writer, store, COPIED_TOPICS)
            entries.sort(key=lambda e: e[0])  # one timeline, in order
            for t, conn, raw in entries:
                writer.write(conn, t, raw)
        finally:
            relato = {**result.summary(), 'latencies_ms': result.latencies_ms}
            write_replay_metadata(writer, relato, result.mount, bag)
            writer.close()
    odometry = [(stamp, raw) for name, _t, stamp, raw in recorded
                if name == '/odom' and stamp is not None]  # fmt: skip
    try:
        result.map = write_run_map(
            out_dir, bag, scans, odometry, tf_static, result.mount, store, map_voxel
        )
        if result.map is None:
            result.map_error = 'no odometry: no map'
    except (DataError, ValueError, OSError) as err:
        result.map_error = f'no map: {err}'
    return result

#!/usr/bin/env python3
"""Benchmark (not a test): registration_node's scan-to-odometry latency and its memory over time.

Starts the installed ``registration_node`` in its own process (as ``ros2 run`` would), then

1. latency: publishes real 120k-point KITTI scans one at a time (the next only after the
   odometry of the previous came back) and measures publish -> ``odom`` received (median, p95,
   max), next to the node's own arrival -> publish figures from ``/diagnostics``;
2. memory: publishes ``--rss-scans`` scans free-running at ``--rate`` Hz (the node drops what it
   cannot keep up with) and samples the node's resident memory (VmRSS) as it goes.

Scans are recycled ping-pong (0, 1, ..., 10, 9, ..., 0, 1, ...) so consecutive scans are always
neighbours; stamps advance by 0.1 s. Usage (after tools/setup.sh, inside tools/env.sh)::

    python tools/bench_node_latency.py --scans 60 --rss-scans 1000 --rate 10
    python tools/bench_node_latency.py -p pipeline.coarse:=fpfh --scans 10 --rss-scans 0
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLE = ROOT / 'install' / 'relato_ros' / 'lib' / 'relato_ros' / 'registration_node'
DATA = Path(os.environ.get('RELATO_DATA', ROOT.parent / 'shared' / 'data'))


def rss_mib(pid: int) -> float:
    """Resident memory of ``pid`` in MiB (VmRSS), NaN when it is gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float('nan')


def ping_pong(frames: list[int]):
    order = frames + frames[-2:0:-1]
    while True:
        yield from order


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--scans', type=int, default=60, help='lock-step scans for latency')
    parser.add_argument('--rss-scans', type=int, default=1000, help='free-running scans (RSS)')
    parser.add_argument('--rate', type=float, default=10.0, help='Hz of the free-running phase')
    parser.add_argument('--yaw-step', type=float, default=0.0, help='deg of added yaw per scan')
    parser.add_argument('-p', '--param', action='append', default=[], help='node param k:=v')
    parser.add_argument('--timeout', type=float, default=30.0, help='s to wait for one odom')
    args = parser.parse_args()

    os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(101, 200)))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault(
        'FASTRTPS_DEFAULT_PROFILES_FILE', str(ROOT / 'config' / 'fastdds_big_shm.xml')
    )
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from relato_core.geometry.transforms import rot_z
    from relato_lab.data.kitti import KittiSequence
    from relato_ros.pointcloud import numpy_to_cloud

    seq = KittiSequence(DATA / 'kitti_odometry_00' / 'sequences' / '00')
    frames = [f for f in seq.frames if f <= 10]
    scans = {f: seq.scan(f) for f in frames}
    print(f'scans: KITTI 00 frames {frames}, {np.mean([len(s) for s in scans.values()]):.0f} '
          f'points each; node: {EXECUTABLE.relative_to(ROOT)} {" ".join(args.param)}')  # fmt: skip

    cmd = [str(EXECUTABLE), '--ros-args', '-p', 'node.max_scan_age:=5.0']
    for p in args.param:
        cmd += ['-p', p]
    node_log = open(ROOT / 'log' / 'bench_node_latency.node.log', 'w')  # noqa: SIM115
    proc = subprocess.Popen(cmd, stdout=node_log, stderr=subprocess.STDOUT)
    rclpy.init()
    client = Node('relato_bench_client')
    lock = threading.Condition()
    received: dict[int, float] = {}
    diagnostics: list[dict[str, str]] = []

    def on_odom(msg: Odometry) -> None:
        with lock:
            received[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = time.perf_counter()
            lock.notify_all()

    def on_diag(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if 'lidar odometry' in status.name:
                diagnostics.append({kv.key: kv.value for kv in status.values})

    client.create_subscription(Odometry, 'odom', on_odom, 50)
    client.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    pub = client.create_publisher(
        PointCloud2, 'points', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    )
    executor = SingleThreadedExecutor()
    executor.add_node(client)
    threading.Thread(target=executor.spin, daemon=True).start()

    t_start = time.monotonic()
    while pub.get_subscription_count() == 0:
        if proc.poll() is not None or time.monotonic() - t_start > 120:
            print('node did not start; see log/bench_node_latency.node.log')
            return 1
        time.sleep(0.1)
    print(f'node up after {time.monotonic() - t_start:.1f} s, RSS {rss_mib(proc.pid):.0f} MiB; '
          f'{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}')  # fmt: skip
    time.sleep(1.0)  # let discovery settle both ways

    frame_iter = ping_pong(frames)
    stamp = [10**9]  # ns
    yaw = [0.0]

    built: dict[int, PointCloud2] = {}

    def next_msg():
        frame = next(frame_iter)
        stamp[0] += 10**8
        if args.yaw_step:
            yaw[0] += np.deg2rad(args.yaw_step)
            xyz = scans[frame][:, :3] @ rot_z(yaw[0])[:3, :3].T
            msg = numpy_to_cloud(xyz, scans[frame][:, 3], frame_id='velodyne', stamp_ns=0)
        else:  # the 11 messages are built once; only the stamp changes
            if frame not in built:
                built[frame] = numpy_to_cloud(
                    scans[frame][:, :3], scans[frame][:, 3], frame_id='velodyne', stamp_ns=0
                )
            msg = built[frame]
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp[0], 10**9)
        return msg, stamp[0]

    # 0. warm-up: the first scan is the origin (no registration); repeat it until it arrives,
    # since the first message after discovery can be lost on a best-effort subscription.
    for _ in range(10):
        msg, s = next_msg()
        pub.publish(msg)
        with lock:
            if lock.wait_for(lambda s=s: s in received, timeout=3.0):
                break
    else:
        print('no odometry for the warm-up scan; see log/bench_node_latency.node.log')
        return 1

    # 1. latency, lock-step
    latencies, timeouts = [], 0
    for _ in range(args.scans):
        msg, s = next_msg()
        t0 = time.perf_counter()
        pub.publish(msg)
        with lock:
            ok = lock.wait_for(lambda s=s: s in received, timeout=args.timeout)
        if ok:
            latencies.append((received[s] - t0) * 1e3)
        else:
            timeouts += 1
    if latencies:
        lat = np.array(latencies)
        print(f'latency publish->odom over {len(lat)} scans: median {np.median(lat):.0f} ms, '
              f'p95 {np.percentile(lat, 95):.0f} ms, max {lat.max():.0f} ms; '
              f'{timeouts} without odometry')  # fmt: skip
    time.sleep(1.5)
    if diagnostics:
        d = diagnostics[-1]
        print(f"node's own arrival->publish (last 50): median {d['latency_median_ms']} ms, "
              f"max {d['latency_max_ms']} ms, of which the registrar (median) "
              f"{d.get('registration_median_ms', '?')} ms; processed {d['processed']}, "
              f"failed {d['failed']}, skipped {d['skipped']}")  # fmt: skip

    # 2. resident memory, free-running
    if args.rss_scans > 0:
        period = 1.0 / args.rate
        samples = [(0, rss_mib(proc.pid))]
        t_next = time.perf_counter()
        for k in range(1, args.rss_scans + 1):
            msg, _ = next_msg()
            pub.publish(msg)
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
            if k % 100 == 0:
                samples.append((k, rss_mib(proc.pid)))
                print(f'  {k:5d} scans: RSS {samples[-1][1]:.0f} MiB', flush=True)
        time.sleep(2.0)
        warm = min(1, len(samples) - 1)
        first = samples[warm][1]
        print(f'RSS over {args.rss_scans} scans at {args.rate:g} Hz: start {samples[0][1]:.0f} '
              f'MiB, after {samples[warm][0]} {first:.0f} MiB, end {samples[-1][1]:.0f} MiB '
              f'(growth after warm-up {samples[-1][1] - first:+.0f} MiB)')  # fmt: skip
        if diagnostics:
            d = diagnostics[-1]
            print(f"node counts: received {d['received']}, processed {d['processed']}, dropped "
                  f"busy {d['dropped_busy']}, stale {d['dropped_stale']}, failed {d['failed']}, "
                  f"rate in {d['input_rate_hz']} Hz")  # fmt: skip

    print(f'load average at the end {os.getloadavg()[0]:.1f}')
    proc.send_signal(2)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
    executor.shutdown()
    client.destroy_node()
    rclpy.try_shutdown()
    node_log.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())

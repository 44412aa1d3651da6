#!/usr/bin/env python3
"""Soak benchmark (not a test): a long simulated replay through the installed node.

Starts ``install/relato_ros/lib/relato_ros/registration_node`` in its own process (as
``ros2 run`` would, reliable QoS), then publishes ``--scans`` simulated HDL-64E scans lock-step
(the next one once the node answered the previous: odometry, or its counters moved; ``--timeout``
otherwise), and samples over time

* the node's resident memory (VmRSS of its process tree),
* the latency publish -> ``odom`` received, per scan,
* the pose error against the simulator's ground truth.

Scans: ``--unique`` scans of ``relato synth``'s simulator (cached in ``--cache``), recycled
ping-pong (0, 1, ..., n-1, n-2, ..., 0, 1, ...) so that consecutive scans are neighbours with
known motion; stamps advance by ``1 / --hz``. Every ``--unique - 1`` scans the vehicle is back
where it was, so the pose error then is the drift of one lap.

Writes ``OUT/soak.json`` (samples and summary) and ``OUT/soak.png``, and prints a verdict: RSS
*flat* when its fitted slope after the warm-up (first 10 %) stays under ``--max-rss-slope`` MB
per 1,000 scans, latency *flat* when the median of the second half (scans 55-100 %) is within
``--max-latency-ratio`` of the median of the first (10-55 %). The machine's load average is
sampled too: on a shared machine latency follows it, which the plot shows.

Usage (inside tools/env.sh)::

    OMP_NUM_THREADS=1 python tools/soak.py --scans 2000 --out /tmp/soak
    python tools/soak.py --scans 200 -p pipeline.coarse:=none --out /tmp/soak_quick
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    'NodeProcess',
    'Probe',
    'rss_tree_mb',
    'simulated_scans',
    'ping_pong',
    'main',
]

ROOT = Path(__file__).resolve().parents[1]
DONE = ('processed', 'skipped', 'failed', 'dropped_busy', 'dropped_stale', 'dropped_reset')
NS = 1_000_000_000


def dds_defaults() -> None:
    """Big shared-memory Fast DDS profile and localhost discovery, unless already set."""
    os.environ.setdefault(
        'FASTRTPS_DEFAULT_PROFILES_FILE', str(ROOT / 'config' / 'fastdds_big_shm.xml')
    )
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


# --- scans --------------------------------------------------------------------------------


def simulated_scans(
    n: int, seed: int, trajectory: str, cache: Path, hz: float = 10.0
) -> tuple[list[np.ndarray], np.ndarray]:
    """``n`` simulated scans ``(N_k, 3) float32`` and their poses ``(n, 4, 4)`` T_w_velo.

    Cached as ``cache/sim_<trajectory>_<seed>_<n>.npz`` (simulating takes ~1 s per scan).
    """
    path = cache / f'sim_{trajectory}_{seed}_{n}_{hz:g}.npz'
    if path.exists():
        data = np.load(path)
        return [data[f'scan{k}'] for k in range(n)], data['poses']
    from relato_lab.data.synth import SceneSimulator

    t0 = time.monotonic()
    sim = SceneSimulator(seed=seed, trajectory=trajectory, frames=n, hz=hz)
    scans = [np.ascontiguousarray(sim.scan(k)[:, :3], dtype=np.float32) for k in range(n)]
    poses = np.asarray(sim.poses, dtype=np.float64)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, poses=poses, **{f'scan{k}': s for k, s in enumerate(scans)})
    print(f'simulated {n} scans in {time.monotonic() - t0:.0f} s -> {path}', flush=True)
    return scans, poses


def ping_pong(n: int, total: int) -> list[int]:
    """Scan indices 0, 1, ..., n-1, n-2, ..., 1, 0, 1, ... (``total`` of them)."""
    lap = list(range(n)) + list(range(n - 2, 0, -1))
    return [lap[k % len(lap)] for k in range(total)]


# --- the node and a probe -------------------------------------------------------------------


def rss_tree_mb(pid: int) -> float:
    """Resident memory (MB) of ``pid`` and its descendants; NaN when it is gone."""
    total, seen, todo = 0.0, set(), [pid]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            for line in Path(f'/proc/{p}/status').read_text().splitlines():
                if line.startswith('VmRSS:'):
                    total += int(line.split()[1]) / 1024.0
            for task in Path(f'/proc/{p}/task').iterdir():
                children = (task / 'children').read_text().split()
                todo += [int(c) for c in children]
        except (OSError, ValueError):
            if p == pid:
                return float('nan')
    return total


class NodeProcess:
    """The installed registration_node in its own process group."""

    def __init__(self, params: list[str], log: Path, remap: str | None = None) -> None:
        from relato_lab.replay import find_node_executable

        cmd = [str(find_node_executable()), '--ros-args']
        if remap:
            cmd += ['-r', f'points:={remap}']
        for p in params:
            cmd += ['-p', p]
        self.cmd = cmd
        self.log = log
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, 'ab') as f:
            self.proc = subprocess.Popen(
                cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
            )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 20) -> str:
        return '\n'.join(self.log.read_text(errors='replace').splitlines()[-n:])

    def stop(self) -> None:
        for sig, wait in ((signal.SIGINT, 10.0), (signal.SIGKILL, 5.0)):
            if not self.alive():
                return
            try:
                os.killpg(self.proc.pid, sig)
                self.proc.wait(timeout=wait)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                continue


class Probe:
    """A client node: publishes clouds, records odometry arrival times and the diagnostics."""

    def __init__(self, context: Any, reliable: bool = True) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        from relato_ros.executor import PoolExecutor  # not rclpy's MultiThreadedExecutor: #1452

        self.node = Node(f'relato_probe_{os.getpid()}', context=context)
        self.cond = threading.Condition()
        self.odom: dict[int, tuple[float, Any]] = {}  # stamp -> (arrival, msg)
        self.counters: dict[str, int] = {}
        self.diagnostics = 0
        policy = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
        self.points = self.node.create_publisher(
            PointCloud2, 'points', QoSProfile(depth=5, reliability=policy)
        )
        self.node.create_subscription(Odometry, 'odom', self._on_odom, 50)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.executor = PoolExecutor(num_threads=2, context=context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_odom(self, msg: Any) -> None:
        now = time.monotonic()
        with self.cond:
            self.odom.setdefault(msg.header.stamp.sec * NS + msg.header.stamp.nanosec, (now, msg))
            self.cond.notify_all()

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if 'received' not in values:
                continue
            with self.cond:
                for key in (*DONE, 'received', 'held'):
                    try:
                        self.counters[key] = int(values.get(key, 0))
                    except ValueError:
                        pass
                self.diagnostics += 1
                self.cond.notify_all()

    def done(self) -> int:
        return sum(self.counters.get(k, 0) for k in DONE)

    def wait_up(self, node: NodeProcess, timeout: float = 180.0) -> None:
        deadline = time.monotonic() + timeout
        while self.points.get_subscription_count() == 0 or self.diagnostics == 0:
            if not node.alive():
                raise RuntimeError(f'registration_node exited:\n{node.tail()}')
            if time.monotonic() > deadline:
                raise RuntimeError(f'registration_node not up in {timeout:.0f} s:\n{node.tail()}')
            time.sleep(0.1)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()


def pose_of(msg: Any) -> np.ndarray:
    from relato_core.geometry.transforms import matrix_from_quaternion

    q, p = msg.pose.pose.orientation, msg.pose.pose.position
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(np.array([q.x, q.y, q.z, q.w]))
    T[:3, 3] = [p.x, p.y, p.z]
    return T


# --- verdicts and the plot ------------------------------------------------------------------


def verdict(
    samples: list[dict[str, float]], max_rss_slope: float, max_latency_ratio: float
) -> dict[str, Any]:
    """Flat / not flat, with the numbers (see the module docstring)."""
    k = np.array([s['scan'] for s in samples], dtype=float)
    rss = np.array([s['rss_mb'] for s in samples], dtype=float)
    lat = np.array([s['latency_ms'] for s in samples], dtype=float)
    n = len(samples)
    warm = k >= 0.1 * k.max()
    ok_rss = warm & np.isfinite(rss)
    slope = float(np.polyfit(k[ok_rss], rss[ok_rss], 1)[0] * 1000.0) if ok_rss.sum() > 2 else 0.0
    ok_lat = np.isfinite(lat)
    early = lat[(k >= 0.1 * k.max()) & (k < 0.55 * k.max()) & ok_lat]
    late = lat[(k >= 0.55 * k.max()) & ok_lat]
    early_med = float(np.median(early)) if len(early) else float('nan')
    late_med = float(np.median(late)) if len(late) else float('nan')
    ratio = late_med / early_med if early_med > 0 else float('nan')
    return {
        'scans': n,
        'rss_start_mb': float(rss[ok_rss][0]) if ok_rss.any() else float('nan'),
        'rss_end_mb': float(rss[np.isfinite(rss)][-1]) if np.isfinite(rss).any() else float('nan'),
        'rss_max_mb': float(np.nanmax(rss)),
        'rss_slope_mb_per_1000_scans': slope,
        'rss_flat': bool(abs(slope) < max_rss_slope),
        'latency_median_ms': float(np.nanmedian(lat)),
        'latency_p95_ms': float(np.nanpercentile(lat, 95)),
        'latency_max_ms': float(np.nanmax(lat)),
        'latency_early_median_ms': early_med,
        'latency_late_median_ms': late_med,
        'latency_ratio': ratio,
        'latency_flat': bool(ratio < max_latency_ratio),
    }


def plot(samples: list[dict[str, float]], summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    k = np.array([s['scan'] for s in samples], dtype=float)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axes[0].plot(k, [s['rss_mb'] for s in samples], lw=1)
    axes[0].set_ylabel('node RSS (MB)')
    axes[0].set_title(
        f'soak: {summary["scans"]} scans; RSS slope {summary["rss_slope_mb_per_1000_scans"]:+.1f} '
        f'MB/1000 scans ({"flat" if summary["rss_flat"] else "NOT flat"}); latency late/early '
        f'{summary["latency_ratio"]:.2f} ({"flat" if summary["latency_flat"] else "NOT flat"})',
        fontsize=9,
    )
    lat = np.array([s['latency_ms'] for s in samples], dtype=float)
    axes[1].plot(k, lat, '.', ms=2, alpha=0.4, label='per scan')
    w = 50
    if len(lat) > w:
        med = [np.nanmedian(lat[max(0, i - w) : i + 1]) for i in range(len(lat))]
        axes[1].plot(k, med, lw=1.5, label=f'rolling median ({w})')
    axes[1].set_ylabel('publish -> odom (ms)')
    axes[1].legend(fontsize=8, loc='upper left')
    if samples and 'load1' in samples[0]:
        twin = axes[1].twinx()
        twin.plot(k, [s['load1'] for s in samples], color='grey', lw=0.8, alpha=0.7)
        twin.set_ylabel('machine load average (1 min)', color='grey', fontsize=8)
    axes[2].plot(k, [s['error_m'] for s in samples], lw=1)
    axes[2].set_ylabel('pose error (m)')
    axes[2].set_xlabel('scan')
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- main -----------------------------------------------------------------------------------


def run_soak(args: argparse.Namespace) -> dict[str, Any]:
    import rclpy

    from relato_ros.pointcloud import numpy_to_cloud

    dds_defaults()
    scans, poses = simulated_scans(args.unique, args.seed, args.trajectory, args.cache, args.hz)
    order = ping_pong(len(scans), args.scans)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    params = ['node.reliable_qos:=true', 'node.diagnostics_period:=0.2', *args.param]
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    probe = Probe(ctx)
    node = NodeProcess(params, out / 'node.log')
    samples: list[dict[str, float]] = []
    summary: dict[str, Any] = {}
    try:
        t_up = time.monotonic()
        probe.wait_up(node)
        print(f'node up in {time.monotonic() - t_up:.1f} s (pid {node.pid})', flush=True)
        stamp0 = 1_800_000_000 * NS
        step = int(round(NS / args.hz))
        timeouts = 0
        start = time.monotonic()
        T_w0_inv = np.linalg.inv(poses[order[0]])
        with probe.cond:
            done_start = probe.done()
        for i, idx in enumerate(order):
            stamp = stamp0 + i * step
            msg = numpy_to_cloud(scans[idx], frame_id='velodyne', stamp_ns=stamp)
            sent = time.monotonic()
            probe.points.publish(msg)
            deadline = sent + args.timeout
            with probe.cond:  # answered: its odometry, or the node's counters account for it
                while stamp not in probe.odom and probe.done() - done_start <= i:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        timeouts += 1
                        break
                    probe.cond.wait(min(left, 0.5))
                got = probe.odom.get(stamp)
            if not node.alive():
                raise RuntimeError(f'registration_node died at scan {i}:\n{node.tail()}')
            error = float('nan')
            latency = float('nan')
            if got is not None:
                latency = 1e3 * (got[0] - sent)
                truth = T_w0_inv @ poses[idx]
                error = float(np.linalg.norm(pose_of(got[1])[:3, 3] - truth[:3, 3]))
            samples.append({'scan': i, 't_s': sent - start, 'latency_ms': latency,
                            'rss_mb': rss_tree_mb(node.pid), 'error_m': error,
                            'odometry': got is not None, 'load1': os.getloadavg()[0]})  # fmt: skip
            if i % 100 == 0 or i == len(order) - 1:
                s = samples[-1]
                print(f'scan {i:5d}/{len(order)}  t {s["t_s"]:7.1f} s  RSS {s["rss_mb"]:7.1f} MB  '
                      f'latency {s["latency_ms"]:7.1f} ms  error {s["error_m"]:.2f} m',
                      flush=True)  # fmt: skip
        time.sleep(1.0)
        summary = verdict(samples, args.max_rss_slope, args.max_latency_ratio)
        summary.update(
            wall_s=time.monotonic() - start,
            timeouts=timeouts,
            odometry=sum(1 for s in samples if s['odometry']),
            node_counters=dict(probe.counters),
            final_error_m=samples[-1]['error_m'],
            max_error_m=float(np.nanmax([s['error_m'] for s in samples])),
            unique_scans=len(scans),
            params=params,
            node_command=' '.join(node.cmd),
        )
    finally:
        node.stop()
        probe.close()
        rclpy.try_shutdown(context=ctx)
    (out / 'soak.json').write_text(json.dumps({'summary': summary, 'samples': samples}, indent=1))
    plot(samples, summary, args.png or out / 'soak.png')
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--scans', type=int, default=2000, help='scans to replay')
    parser.add_argument('--unique', type=int, default=40, help='simulated scans (recycled)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--trajectory', default='drive', help='relato synth trajectory')
    parser.add_argument('--hz', type=float, default=10.0, help='scan rate of the stamps')
    parser.add_argument('--timeout', type=float, default=30.0, help='per-scan wait (s)')
    parser.add_argument('-p', '--param', action='append', default=[], help='node param k:=v')
    parser.add_argument('--cache', type=Path, default=Path('/tmp/relato_soak_cache'))
    parser.add_argument('--out', type=Path, default=Path('/tmp/relato_soak'))
    parser.add_argument('--png', type=Path, default=None, help='plot (default OUT/soak.png)')
    parser.add_argument('--max-rss-slope', type=float, default=20.0, help='MB per 1000 scans')
    parser.add_argument('--max-latency-ratio', type=float, default=1.25)
    args = parser.parse_args(argv)
    summary = run_soak(args)
    print(json.dumps({k: v for k, v in summary.items() if k != 'node_command'}, indent=1))
    flat = summary['rss_flat'] and summary['latency_flat']
    print(
        f'VERDICT: RSS {"flat" if summary["rss_flat"] else "NOT flat"} '
        f'({summary["rss_slope_mb_per_1000_scans"]:+.1f} MB per 1000 scans, '
        f'{summary["rss_start_mb"]:.0f} -> {summary["rss_end_mb"]:.0f} MB); latency '
        f'{"flat" if summary["latency_flat"] else "NOT flat"} (median '
        f'{summary["latency_early_median_ms"]:.0f} -> {summary["latency_late_median_ms"]:.0f} ms, '
        f'p95 {summary["latency_p95_ms"]:.0f} ms)'
    )
    return 0 if flat else 1


if __name__ == '__main__':
    sys.exit(main())

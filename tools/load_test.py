#!/usr/bin/env python3
"""Load benchmark (not a test): scans faster than the node registers them, plus clients.

Starts the installed ``registration_node`` (its default QoS: SensorDataQoS, as with a driver)
and, for ``--duration`` seconds,

* publishes simulated HDL-64E scans free-running at ``--hz`` (ping-pong over ``--unique``
  simulated scans, stamps at the same rate, so the truth of every scan is known);
* runs ``--clients`` threads, each calling ``register_clouds`` back to back on simulated pairs
  (a random yaw added to the source, an initial guess 3 degrees and 0.3 m off the truth);

and samples the node's RSS. It reports what the node did with the scans (its ``/diagnostics``
counters: processed, dropped busy/stale; lost in transport = published - received), the latency
publish -> ``odom`` received (median, p95, max, and its trend in ms per second of stream: a
queue would grow it by ~1 s/s), the pose error of every published pose, the RSS trend, and the
service calls (answered, success, correct, latency). ``OUT/load.json`` and ``OUT/load.png``.

Verdict: *bounded* when the latency trend is under ``--max-latency-slope`` ms/s and its max
under ``node.max_scan_age`` + 3 x the median; memory *flat* when the RSS trend after the first
10 s is under ``--max-rss-slope`` MB/min; *correct* when every published pose and every
successful service answer is within 2 degrees / 0.5 m of the truth.

Usage (inside tools/env.sh)::

    OMP_NUM_THREADS=1 python tools/load_test.py --duration 60 --hz 20 --clients 3 --out /tmp/load
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from soak import (
    NS,
    NodeProcess,
    Probe,
    dds_defaults,
    ping_pong,
    pose_of,
    rss_tree_mb,
    simulated_scans,
)

__all__ = ['main', 'run_load']

MAX_RE_DEG, MAX_TE_M = 2.0, 0.5


def _errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    from relato_core.geometry.metrics import transform_errors

    re, te = transform_errors(T, T_true)
    return float(re), float(te)


def _client_loop(
    ctx: Any,
    idx: int,
    scans: list[np.ndarray],
    poses: np.ndarray,
    stop: threading.Event,
    results: list[dict[str, Any]],
    lock: threading.Lock,
) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from relato_core.geometry.transforms import rot_z
    from relato_interfaces.srv import RegisterClouds
    from relato_ros.pointcloud import numpy_to_cloud
    from relato_ros.transforms_msg import matrix_to_transform_msg, transform_msg_to_matrix

    node = Node(f'relato_load_client_{idx}', context=ctx)
    client = node.create_client(RegisterClouds, 'register_clouds')
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    rng = np.random.default_rng(100 + idx)
    try:
        if not client.wait_for_service(timeout_sec=60.0):
            with lock:
                results.append({'client': idx, 'answered': False, 'error': 'no service'})
            return
        while not stop.is_set():
            i = int(rng.integers(0, len(scans) - 2))
            j = i + int(rng.integers(1, 3))
            yaw = float(rng.uniform(-np.pi, np.pi))
            T_true = np.linalg.inv(poses[i]) @ poses[j] @ np.linalg.inv(rot_z(yaw))
            guess = T_true @ rot_z(np.deg2rad(3.0))
            guess[:3, 3] += [0.3, 0.0, 0.0]
            req = RegisterClouds.Request()
            src = scans[j].astype(np.float64) @ rot_z(yaw)[:3, :3].T
            req.source = numpy_to_cloud(src, frame_id=f'src{idx}', stamp_ns=j)
            req.target = numpy_to_cloud(scans[i], frame_id='tgt', stamp_ns=i)
            req.initial_guess = matrix_to_transform_msg(guess)
            req.use_initial_guess = True
            t0 = time.monotonic()
            future = client.call_async(req)
            while not future.done() and time.monotonic() - t0 < 120.0:
                time.sleep(0.01)
            row: dict[str, Any] = {'client': idx, 't_s': t0, 'answered': future.done()}
            if future.done():
                res = future.result()
                re, te = _errors(transform_msg_to_matrix(res.transform.transform), T_true)
                row.update(
                    latency_ms=1e3 * (time.monotonic() - t0),
                    success=bool(res.success),
                    message=res.message,
                    re_deg=re,
                    te_m=te,
                    correct=bool(re < MAX_RE_DEG and te < MAX_TE_M),
                )
            with lock:
                results.append(row)
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()


def run_load(args: argparse.Namespace) -> dict[str, Any]:
    import rclpy

    from relato_ros.pointcloud import numpy_to_cloud

    dds_defaults()
    scans, poses = simulated_scans(args.unique, args.seed, args.trajectory, args.cache, 10.0)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    params = ['node.diagnostics_period:=0.5', *args.param]
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    probe = Probe(ctx)
    node = NodeProcess(params, out / 'node.log')
    calls: list[dict[str, Any]] = []
    rss: list[tuple[float, float]] = []
    sent: dict[int, tuple[int, float]] = {}
    lock = threading.Lock()
    stop = threading.Event()
    workers: list[threading.Thread] = []
    try:
        probe.wait_up(node)
        # a warm-up scan: the first registration builds caches
        order = ping_pong(len(scans), int(args.duration * args.hz) + 1)
        stamp0 = 1_900_000_000 * NS
        step = int(round(NS / args.hz))
        # the scans' stamps follow the publishing rate: scan k is ping-pong index order[k]
        msgs = []
        for k, idx in enumerate(order):
            msgs.append(
                numpy_to_cloud(scans[idx], frame_id='velodyne', stamp_ns=stamp0 + k * step)
            )
        with probe.cond:
            before = dict(probe.counters)
        for c in range(args.clients):
            t = threading.Thread(
                target=_client_loop, args=(ctx, c, scans, poses, stop, calls, lock), daemon=True
            )
            t.start()
            workers.append(t)
        start = time.monotonic()
        for k, msg in enumerate(msgs):
            due = start + k / args.hz
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            sent[stamp0 + k * step] = (k, now)
            probe.points.publish(msg)
            if k % max(int(args.hz / 2), 1) == 0:
                rss.append((now - start, rss_tree_mb(node.pid)))
            if not node.alive():
                raise RuntimeError(f'registration_node died:\n{node.tail()}')
        stream_s = time.monotonic() - start
        stop.set()
        for t in workers:
            t.join(timeout=150.0)
        time.sleep(2.0)
        with probe.cond:
            counters = dict(probe.counters)
            odom = dict(probe.odom)
    finally:
        stop.set()
        node.stop()
        probe.close()
        rclpy.try_shutdown(context=ctx)

    new = {k: counters.get(k, 0) - before.get(k, 0) for k in counters}
    T_w0_inv = np.linalg.inv(poses[order[0]])
    rows = []
    for stamp, (arrival, msg) in sorted(odom.items()):
        if stamp not in sent:
            continue
        k, t_pub = sent[stamp]
        re, te = _errors(pose_of(msg), T_w0_inv @ poses[order[k]])
        rows.append({'k': k, 't_s': t_pub - start, 'latency_ms': 1e3 * (arrival - t_pub),
                     're_deg': re, 'te_m': te})  # fmt: skip
    lat = np.array([r['latency_ms'] for r in rows])
    when = np.array([r['t_s'] for r in rows])
    slope = float(np.polyfit(when, lat, 1)[0]) if len(rows) > 2 else float('nan')
    rss_arr = np.array(rss)
    warm = rss_arr[rss_arr[:, 0] >= min(10.0, 0.2 * stream_s)]
    rss_slope = float(np.polyfit(warm[:, 0], warm[:, 1], 1)[0] * 60.0) if len(warm) > 2 else 0.0
    answered = [c for c in calls if c.get('answered')]
    succeeded = [c for c in answered if c['success']]
    wrong_ok = [c for c in succeeded if not c['correct']]
    wrong_odom = [r for r in rows if r['re_deg'] >= MAX_RE_DEG or r['te_m'] >= MAX_TE_M]
    max_age_ms = 500.0
    for p in args.param:
        if p.startswith('node.max_scan_age:='):
            max_age_ms = 1e3 * float(p.split(':=')[1])
    summary = {
        'duration_s': round(stream_s, 1),
        'hz': args.hz,
        'published': len(sent),
        'node_received': new.get('received', 0),
        'lost_in_transport': len(sent) - new.get('received', 0),
        'processed': new.get('processed', 0),
        'dropped_busy': new.get('dropped_busy', 0),
        'dropped_stale': new.get('dropped_stale', 0),
        'skipped': new.get('skipped', 0),
        'failed': new.get('failed', 0),
        'odometry': len(rows),
        'latency_median_ms': float(np.median(lat)) if len(lat) else float('nan'),
        'latency_p95_ms': float(np.percentile(lat, 95)) if len(lat) else float('nan'),
        'latency_max_ms': float(lat.max()) if len(lat) else float('nan'),
        'latency_slope_ms_per_s': slope,
        'odometry_wrong': len(wrong_odom),
        'odometry_max_te_m': float(max((r['te_m'] for r in rows), default=float('nan'))),
        'rss_start_mb': float(rss_arr[0, 1]),
        'rss_end_mb': float(rss_arr[-1, 1]),
        'rss_slope_mb_per_min': rss_slope,
        'service_calls': len(calls),
        'service_answered': len(answered),
        'service_success': len(succeeded),
        'service_success_wrong': len(wrong_ok),
        'service_latency_median_ms': float(np.median([c['latency_ms'] for c in answered]))
        if answered
        else float('nan'),  # fmt: skip
        'service_latency_max_ms': float(max((c['latency_ms'] for c in answered), default=0.0)),
        'params': params,
    }
    summary['bounded'] = bool(
        slope < args.max_latency_slope
        and summary['latency_max_ms'] < max_age_ms + 3.0 * summary['latency_median_ms']
    )
    summary['memory_flat'] = bool(abs(rss_slope) < args.max_rss_slope)
    summary['correct'] = bool(not wrong_odom and not wrong_ok and len(answered) == len(calls))
    (out / 'load.json').write_text(
        json.dumps({'summary': summary, 'odometry': rows, 'calls': calls, 'rss': rss}, indent=1)
    )
    _plot(rows, rss, calls, summary, args.png or out / 'load.png', start)
    return summary


def _plot(rows, rss, calls, summary, path: Path, start: float) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axes[0].plot([r['t_s'] for r in rows], [r['latency_ms'] for r in rows], '.-', ms=3, lw=0.5)
    axes[0].set_ylabel('scan publish -> odom (ms)')
    axes[0].set_title(
        f'load: {summary["published"]} scans at {summary["hz"]:g} Hz; processed '
        f'{summary["processed"]}, dropped {summary["dropped_busy"] + summary["dropped_stale"]}; '
        f'latency trend {summary["latency_slope_ms_per_s"]:+.1f} ms/s; '
        f'{summary["service_answered"]}/{summary["service_calls"]} service calls answered',
        fontsize=9,
    )
    axes[1].plot([t for t, _ in rss], [m for _, m in rss])
    axes[1].set_ylabel('node RSS (MB)')
    answered = [c for c in calls if c.get('answered')]
    axes[2].plot([c['t_s'] - start for c in answered], [c['latency_ms'] for c in answered], 'o',
                 ms=3)  # fmt: skip
    axes[2].set_ylabel('register_clouds (ms)')
    axes[2].set_xlabel('time in stream (s)')
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--duration', type=float, default=60.0, help='seconds of stream')
    parser.add_argument('--hz', type=float, default=20.0, help='scan rate')
    parser.add_argument('--clients', type=int, default=3, help='register_clouds callers')
    parser.add_argument('--unique', type=int, default=40, help='simulated scans (recycled)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--trajectory', default='drive')
    parser.add_argument('-p', '--param', action='append', default=[], help='node param k:=v')
    parser.add_argument('--cache', type=Path, default=Path('/tmp/relato_soak_cache'))
    parser.add_argument('--out', type=Path, default=Path('/tmp/relato_load'))
    parser.add_argument('--png', type=Path, default=None)
    parser.add_argument('--max-latency-slope', type=float, default=50.0, help='ms per s')
    parser.add_argument('--max-rss-slope', type=float, default=20.0, help='MB per minute')
    args = parser.parse_args(argv)
    summary = run_load(args)
    print(json.dumps(summary, indent=1))
    print(
        f'VERDICT: latency {"bounded" if summary["bounded"] else "NOT bounded"} (median '
        f'{summary["latency_median_ms"]:.0f} ms, p95 {summary["latency_p95_ms"]:.0f} ms, max '
        f'{summary["latency_max_ms"]:.0f} ms, trend {summary["latency_slope_ms_per_s"]:+.1f} '
        f'ms/s); memory {"flat" if summary["memory_flat"] else "NOT flat"} '
        f'({summary["rss_slope_mb_per_min"]:+.1f} MB/min); '
        f'{"correct" if summary["correct"] else "NOT correct"} ({summary["odometry_wrong"]} '
        f'wrong poses, {summary["service_success_wrong"]} wrong service answers)'
    )
    return 0 if summary['bounded'] and summary['memory_flat'] and summary['correct'] else 1


if __name__ == '__main__':
    sys.exit(main())

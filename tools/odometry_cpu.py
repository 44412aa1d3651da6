#!/usr/bin/env python3
"""Per-scan cost of the node's odometry in this process (no ROS), on a KITTI-format sequence.

The odometry the node builds (tracking, the global path, the cross-check in its child) runs on
every N-th scan with the stamps of ``times.txt`` (``--yaw`` adds a turn per scan, as
``benchmark-odometry``'s ``+yaw`` cases do). Per scan: the wall time and the process's CPU time
(all its threads; the cross-check's child is not counted) of ``process``, and the path that posed
the scan. A loaded host inflates the wall time but not the CPU time: a slow scan with a small CPU
time waited for the CPU; one with a large CPU time did the work itself, and its path says which.

    OMP_NUM_THREADS=1 python tools/odometry_cpu.py --data raw0005 --every 1
    OMP_NUM_THREADS=1 python tools/odometry_cpu.py --data raw0005 --every 5 --yaw 90
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from relato_core.config import RelatoConfig
    from relato_core.geometry import rot_z
    from relato_core.odometry.crosscheck import get_crosscheck
    from relato_core.odometry.tracking import get_odometry, global_config
    from relato_core.registrar import Registrar
    from relato_lab.data.kitti import KittiSequence
    from relato_lab.data.real import REAL_SETS

    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--data', default='raw0005', help='a real set name or a sequence folder')
    ap.add_argument('--every', type=int, default=1)
    ap.add_argument('--yaw', type=float, default=0.0, help='deg added per written scan')
    ap.add_argument('--slowest', type=int, default=8, help='list this many slowest scans')
    args = ap.parse_args(argv)
    folder = REAL_SETS[args.data].sequence() if args.data in REAL_SETS else args.data
    seq = KittiSequence(folder)
    cfg = RelatoConfig()
    registrar = Registrar(global_config(cfg))
    registrar.network()
    odometry = get_odometry(cfg, registrar, get_crosscheck(cfg, registrar.network))
    registrar.warm_up(helper=False)
    frames = seq.frames[:: args.every]
    rows = []
    for k, frame in enumerate(frames):
        pts = seq.scan(frame)
        if args.yaw:
            R = rot_z(math.radians(-k * args.yaw))[:3, :3].T.astype(pts.dtype)
            pts = pts.copy()
            pts[:, :3] = pts[:, :3] @ R
        stamp = int(round(1e9 * (seq.times[frame] if seq.times is not None else 0.1 * frame)))
        t0, c0 = time.perf_counter(), time.process_time()
        update = odometry.process(pts, stamp, 'velodyne')
        rows.append((frame, 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0),
                     update.path.name, update.status.name, update.global_reason))  # fmt: skip
    close = getattr(odometry, 'close', None)
    if callable(close):
        close()
    wall = np.array([r[1] for r in rows])
    cpu = np.array([r[2] for r in rows])
    paths = {p: sum(r[3] == p for r in rows) for p in dict.fromkeys(r[3] for r in rows)}
    print(f'{args.data} every {args.every} yaw {args.yaw:g}: {len(rows)} scans, paths {paths}')
    for name, v in (('wall', wall), ('CPU', cpu)):
        print(f'  {name:5s} ms: median {np.median(v):.0f}  p95 {np.percentile(v, 95):.0f}  '
              f'max {v.max():.0f}')  # fmt: skip
    print('  slowest scans (frame, wall ms, CPU ms, path, status, global reason):')
    for r in sorted(rows, key=lambda r: -r[1])[: args.slowest]:
        print(f'    {r[0]:4d} {r[1]:7.0f} {r[2]:7.0f}  {r[3]:9s} {r[4]:8s} {r[5]}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

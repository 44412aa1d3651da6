"""Benchmark the HDL-64E simulator (scans/s, points/scan) and draw the realism figure.

Usage:
    OMP_NUM_THREADS=1 python tools/bench_synth.py --scans 30 --threads 2
    python tools/bench_synth.py --scans 0 --figure docs/synth_vs_kitti.png

Prints the scene build time, the ray-casting rate with and without writing the KITTI ``.bin``
files, and points per scan. ``--figure`` draws a top view of a simulated scan next to a real
KITTI scan (from ``../shared/data``, never copied) at the same scale, coloured by height.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from relato_lab.data.synth import HDL64E, SceneSimulator

ROOT = Path(__file__).resolve().parents[1]
REAL_SCAN = ROOT.parent / 'shared/data/kitti_odometry_00/sequences/00/velodyne/000000.bin'


def bench(args: argparse.Namespace) -> None:
    import open3d  # noqa: F401  (its import takes seconds; not part of the scene build)

    sensor = HDL64E(azimuth_steps=args.azimuth_steps, threads=args.threads)
    start = time.perf_counter()
    sim = SceneSimulator(args.seed, args.trajectory, max(args.scans, 2), sensor=sensor)
    build = time.perf_counter() - start
    print(
        f'scene: {sim.scene.num_triangles} triangles, built in {build:.2f} s; '
        f'cores visible: {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}'
    )
    sim.scan(0)  # the first cast builds Embree's BVH
    counts = []
    start, cpu = time.perf_counter(), time.process_time()
    for k in range(args.scans):
        counts.append(len(sim.scan(k)))
    cast, cpu = time.perf_counter() - start, time.process_time() - cpu
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        for k in range(args.scans):
            sim.scan(k).tofile(Path(tmp) / f'{k:06d}.bin')
        written = time.perf_counter() - start
    rays = sensor.num_rays
    print(
        f'{args.scans} scans, {len(sensor.elevations_deg)}x{sensor.azimuth_steps} rays '
        f'({rays} per scan), threads={args.threads}:\n'
        f'  simulate: {args.scans / cast:.2f} scans/s ({1000 * cast / args.scans:.0f} ms/scan, '
        f'{1000 * cpu / args.scans:.0f} ms CPU/scan)\n'
        f'  simulate + write .bin: {args.scans / written:.2f} scans/s\n'
        f'  points/scan: mean {np.mean(counts):.0f}, min {min(counts)}, max {max(counts)}'
    )


def figure(path: Path, seed: int, trajectory: str) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    sim = SceneSimulator(seed, trajectory, 40)
    simulated = sim.scan(20)
    panels = [(f'simulated (seed {seed}, {trajectory}, frame 20)', simulated)]
    if REAL_SCAN.is_file():
        real = np.fromfile(REAL_SCAN, dtype=np.float32).reshape(-1, 4)
        panels.insert(0, ('real KITTI odometry 00, 000000.bin', real))
    fig, axes = plt.subplots(1, len(panels), figsize=(8 * len(panels), 8.6), squeeze=False)
    for ax, (title, points) in zip(axes[0], panels, strict=True):
        order = np.argsort(points[:, 2])
        sc = ax.scatter(
            points[order, 0],
            points[order, 1],
            c=points[order, 2],
            s=0.15,
            cmap='turbo',
            vmin=-2.2,
            vmax=2.5,
            linewidths=0,
        )
        ax.set_xlim(-45, 45)
        ax.set_ylim(-45, 45)
        ax.set_aspect('equal')
        ax.set_xlabel('x (m, forward)')
        ax.set_ylabel('y (m, left)')
        ax.set_title(f'{title}\n{len(points)} points')
    fig.colorbar(sc, ax=axes[0].tolist(), label='z (m, sensor frame)', shrink=0.8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    print(f'wrote {path}')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scans', type=int, default=30)
    parser.add_argument('--seed', type=int, default=3)
    parser.add_argument('--trajectory', default='drive')
    parser.add_argument('--azimuth-steps', type=int, default=HDL64E().azimuth_steps)
    parser.add_argument('--threads', type=int, default=0, help='Embree threads (0: all)')
    parser.add_argument('--figure', type=Path, default=None)
    args = parser.parse_args()
    if args.scans > 0:
        bench(args)
    if args.figure is not None:
        figure(args.figure, args.seed, args.trajectory)


if __name__ == '__main__':
    main()

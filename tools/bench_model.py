"""Benchmark (not a test): network inference ms per pair and peak memory on this CPU.

Usage:
    python tools/bench_model.py [--variant yaw] [--threads 2] [--pairs 10] [--weights none]

Prints the pre-processing, network and total ms per pair (median over the pairs) on real KITTI
scans when ``../shared/data`` is there (random clouds otherwise), and the process's peak
resident memory.
"""

from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.model.inference import NetworkEstimator  # noqa: E402

DATA = ROOT.parent / 'shared' / 'data' / 'kitti_odometry_00' / 'sequences' / '00' / 'velodyne'


def _clouds(n: int) -> list[np.ndarray]:
    files = sorted(DATA.glob('*.bin'))
    if files:
        return [np.fromfile(f, np.float32).reshape(-1, 4) for f in files[: n + 1]]
    rng = np.random.default_rng(0)
    return [rng.uniform(-40, 40, (120000, 4)).astype(np.float32) for _ in range(n + 1)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--variant', default='yaw', choices=('yaw', 'paper'))
    parser.add_argument('--weights', default='default')
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--pairs', type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = RelatoConfig.from_dict(
        {'model': {'variant': args.variant, 'weights': args.weights, 'threads': args.threads}}
    )
    est = NetworkEstimator(cfg)
    clouds = _clouds(args.pairs)
    est.estimate(clouds[1], clouds[0])  # warm-up
    times: dict[str, list[float]] = {'preprocess': [], 'network': [], 'total': []}
    for k in range(min(args.pairs, len(clouds) - 1)):
        out = est.estimate(clouds[k + 1], clouds[k])
        for key in times:
            times[key].append(out.timings[key])
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    params = sum(p.numel() for p in est.net.parameters())
    print(
        f'variant {args.variant}, {params} parameters, {args.threads} threads, '
        f'{len(times["total"])} pairs'
    )
    for key, vals in times.items():
        print(f'  {key:10s} median {np.median(vals):7.1f} ms  (min {np.min(vals):.1f})')
    print(f'  peak RSS   {peak_mb:.0f} MB')
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Benchmark (not a test): network inference ms per pair and peak memory on this CPU.

Usage:
    python tools/bench_model.py [--variant yaw] [--threads 2] [--pairs 10] [--weights none]
    python tools/bench_model.py --fast-paths [--threads 1]

Prints the pre-processing, network and total ms per pair (median over the pairs) on real KITTI
scans when ``../shared/data`` is there (random clouds otherwise), and the process's peak
resident memory. ``--fast-paths``: the inference fast paths against their plain twins, paired
in one process (alternating rounds): packed Ge-Latto neighbourhoods vs all slots (one encode),
the consistency matrix by blocks of rows vs whole (one match); medians and the largest
difference of the outputs, per dataset.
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
RAW = ROOT.parent / 'shared' / 'data' / 'kitti_raw_drive_22frames' / 'velodyne'


def _clouds(n: int) -> list[np.ndarray]:
    files = sorted(DATA.glob('*.bin'))
    if files:
        return [np.fromfile(f, np.float32).reshape(-1, 4) for f in files[: n + 1]]
    rng = np.random.default_rng(0)
    return [rng.uniform(-40, 40, (120000, 4)).astype(np.float32) for _ in range(n + 1)]


def fast_paths(est: NetworkEstimator, rounds: int = 5) -> None:
    """Prints the packed / blocked inference paths against their plain twins (see --help)."""
    import time

    import relato_core.model.attention as attention
    import relato_core.model.pooling as pooling
    from relato_core.preprocess import preprocess

    def ms(f) -> float:
        t0 = time.perf_counter()
        f()
        return (time.perf_counter() - t0) * 1e3

    net, pre = est.net, est.cfg.preprocess
    for name, folder in (('kitti 00', DATA), ('raw drive', RAW)):
        files = sorted(folder.glob('*.bin'))[:10]
        if len(files) < 2:
            print(f'{name}: no scans at {folder}')
            continue
        scans = [np.fromfile(f, np.float32).reshape(-1, 4) for f in files]
        pts = [torch.from_numpy(preprocess(x, pre).net_points)[None] for x in scans]
        fast = {'encode': [], 'match': []}
        plain = {'encode': [], 'match': []}
        diff = {'encode': 0.0, 'match': 0.0}
        with torch.inference_mode():
            structs = [net.structure(p) for p in pts]
            encs = [net.encode(p, st) for p, st in zip(pts, structs, strict=True)]
            for r in range(rounds):
                for is_fast in (True, False) if r % 2 else (False, True):
                    attention.PACK_BELOW = 0.8 if is_fast else 0.0
                    pooling._BLOCK_ROWS = 256 if is_fast else 1 << 30
                    out = fast if is_fast else plain
                    for p, st in zip(pts, structs, strict=True):
                        out['encode'].append(ms(lambda p=p, st=st: net.encode(p, st)))
                    for i in range(len(encs) - 1):
                        out['match'].append(ms(lambda s=encs[i + 1], t=encs[i]: net.match(s, t)))
            attention.PACK_BELOW, pooling._BLOCK_ROWS = 0.8, 256
            for p, st in zip(pts, structs, strict=True):
                a = net.encode(p, st)
                attention.PACK_BELOW = 0.0
                b = net.encode(p, st)
                attention.PACK_BELOW = 0.8
                diff['encode'] = max(diff['encode'], float((a.dec - b.dec).abs().max()))
            for i in range(len(encs) - 1):
                a = net.match(encs[i + 1], encs[i])['refined']
                pooling._BLOCK_ROWS = 1 << 30
                b = net.match(encs[i + 1], encs[i])['refined']
                pooling._BLOCK_ROWS = 256
                diff['match'] = max(diff['match'], float((a - b).abs().max()))
        print(f'{name} ({len(pts)} scans x {rounds} rounds):')
        print(f'  encode  packed {np.median(fast["encode"]):5.1f} ms   all slots '
              f'{np.median(plain["encode"]):5.1f} ms   max |decoder feature diff| '
              f'{diff["encode"]:.1e}')  # fmt: skip
        print(
            f'  match   blocked {np.median(fast["match"]):5.1f} ms   whole '
            f'{np.median(plain["match"]):5.1f} ms   max |refined diff| {diff["match"]:.1e}'
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--variant', default='yaw', choices=('yaw', 'paper'))
    parser.add_argument('--weights', default='default')
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--pairs', type=int, default=10)
    parser.add_argument('--fast-paths', action='store_true', help='packed / blocked vs plain')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = RelatoConfig.from_dict(
        {'model': {'variant': args.variant, 'weights': args.weights, 'threads': args.threads}}
    )
    est = NetworkEstimator(cfg)
    if args.fast_paths:
        est.warm_up()
        fast_paths(est)
        return 0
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

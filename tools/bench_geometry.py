"""Micro-benchmark of the geometry hot spots (prints figures; not a test).

Usage: ``OMP_NUM_THREADS=1 python tools/bench_geometry.py [--repeat 3]``. Times farthest point
sampling of 1024 points from 20k and 120k uniform points with each backend (fpsample's native
exact FPS, the default; the vectorised numpy loop in float32/float64; open3d's C++
``farthest_point_down_sample`` including the index mapping; fpsample's bucket kd-line variant,
which does not honour ``start``; torch on CPU and, when available, CUDA), plus knn and voxel
downsampling for reference. The two default candidates (native, numpy loop) are also timed
while a second Python thread of the same process runs a pure-Python loop: the GIL convoy of an
in-process publisher (docs/reliability.md).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable

import numpy as np
import torch

from relato_core.geometry import farthest_point_sampling, knn, voxel_downsample


def _best(fn: Callable[[], object], repeat: int, sync: bool = False) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        if sync:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return min(times) * 1e3


def _with_busy_thread(measure: Callable[[], float]) -> float:
    """``measure()`` while another thread of this process spins in pure Python."""
    stop = threading.Event()

    def spin() -> None:
        x = 0
        while not stop.is_set():
            x += 1

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        return measure()
    finally:
        stop.set()
        thread.join()


def _bench_fps(num: int, n: int, repeat: int, rng: np.random.Generator) -> None:
    p = rng.uniform(-50, 50, (num, 3))
    p32 = p.astype(np.float32)
    pt = torch.from_numpy(p32)[None]
    import fpsample

    rows = {
        'native (default)': lambda: farthest_point_sampling(p32, n),
        'numpy float32 (old default)': lambda: farthest_point_sampling(p32, n, backend='numpy'),
        'fpsample kdline h=7 (no start)': lambda: fpsample.bucket_fps_kdline_sampling(
            p32, n, h=7, start_idx=0
        ),
        'numpy float64': lambda: farthest_point_sampling(p, n, dtype=np.float64),
        'open3d C++ (+ index map)': lambda: farthest_point_sampling(p, n, backend='open3d'),
        'torch cpu B=1 (auto: native)': lambda: farthest_point_sampling(pt, n),
        'torch cpu B=1 backend=torch': lambda: farthest_point_sampling(pt, n, backend='torch'),
    }
    if num <= 20_000:
        pb = pt.repeat(4, 1, 1)
        rows['torch cpu B=4 (auto: native)'] = lambda: farthest_point_sampling(pb, n)
        rows['torch cpu B=4 backend=torch'] = lambda: farthest_point_sampling(
            pb, n, backend='torch'
        )
    for name, fn in rows.items():
        print(f'FPS {n} from {num:>6}: {name:<30} {_best(fn, repeat):8.1f} ms', flush=True)
    for name in ('native (default)', 'numpy float32 (old default)'):
        ms = _with_busy_thread(lambda fn=rows[name]: _best(fn, repeat))
        print(f'FPS {n} from {num:>6}: {name:<30} {ms:8.1f} ms  (+ a busy Python thread)')
    if torch.cuda.is_available():
        pc = pt.cuda()
        farthest_point_sampling(pc, 8)
        ms = _best(lambda: farthest_point_sampling(pc, n), repeat, sync=True)
        print(f'FPS {n} from {num:>6}: {"torch cuda B=1 (auto: torch)":<28} {ms:8.1f} ms')


def main(argv: list[str] | None = None) -> None:
    """Print the timings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeat', type=int, default=3)
    parser.add_argument('--samples', type=int, default=1024)
    args = parser.parse_args(argv)
    print(f'torch {torch.__version__}, threads {torch.get_num_threads()}, best of {args.repeat}')
    rng = np.random.default_rng(0)
    for num in (20_000, 120_000):
        _bench_fps(num, args.samples, args.repeat, rng)
    q = torch.rand(1, 1024, 3) * 100
    r = torch.rand(1, 20_000, 3) * 100
    print(f'knn k=16, 1024 x 20000: {_best(lambda: knn(q, r, 16), args.repeat):8.1f} ms')
    cloud = rng.uniform(-80, 80, (120_000, 4)).astype(np.float32)
    ms = _best(lambda: voxel_downsample(cloud, 0.3), args.repeat)
    print(f'voxel_downsample 120000 pts, 0.3 m: {ms:8.1f} ms')


if __name__ == '__main__':
    main()

"""Benchmark (not a test): the network's first pass started at the odometry's prediction
(``hypotheses.seed_network``) against the same registrar without it, paired.

Usage:
    OMP_NUM_THREADS=1 python tools/bench_seed.py [--data ../shared/data] [--steps 5,10] [--helper]

Odometry-like chains of real KITTI scans (the raw drive and seq 00 frames with their ICP
reference pairs): every ``step``-th scan is registered onto the one before it through
``Registrar.register`` with the odometry's global-path config, the target cached and no helper
process, as in the node (``--helper``: with the preparation helper of
``pipeline.parallel_prepare``, as the service and ``relato benchmark`` have it), and the
previous pair's answer as the initial guess (the constant-velocity prediction at a steady
rate). Each chain runs once per setting, the order alternating between chains; the first pair
of a chain has no guess and is not counted. Prints per setting and step: pairs, latency median
/ p95 (ms), RE / TE median against the reference, successes (RE < 5 deg and TE < 0.6 m), and
the median paired difference.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.geometry import transform_errors  # noqa: E402
from relato_core.odometry import global_config  # noqa: E402
from relato_core.registrar import Registrar  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_lab.scoring import RE_THRESHOLD_DEG, TE_THRESHOLD_M  # noqa: E402

SEQUENCES = ('kitti_raw_drive_22frames', 'kitti_odometry_00/sequences/00')
SETTINGS = (('unseeded', False), ('seeded', True))


def _chains(refs: dict, step: int) -> list[list[int]]:
    out = []
    for first in range(step):
        chain = [first]
        while (chain[-1], chain[-1] + step) in refs:
            chain.append(chain[-1] + step)
        if len(chain) >= 3:  # the first pair has no guess: at least two counted pairs
            out.append(chain)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--data', type=Path, default=ROOT.parent / 'shared' / 'data')
    ap.add_argument('--steps', default='5,10')
    ap.add_argument('--helper', action='store_true', help='with the preparation helper process')
    args = ap.parse_args()
    steps = [int(s) for s in args.steps.split(',')]
    seqs = [KittiSequence(args.data / name) for name in SEQUENCES if (args.data / name).is_dir()]
    if not seqs:
        raise SystemExit(f'no KITTI sequences under {args.data} (see ../shared/data/README.md)')
    regs = {}
    for name, on in SETTINGS:
        cfg = global_config(RelatoConfig().replace('hypotheses', seed_network=on))
        regs[name] = Registrar(cfg)
        regs[name].warm_up(helper=args.helper)  # default: as the node's odometry registrar
    rows: dict[str, list[tuple]] = {name: [] for name, _ in SETTINGS}
    turn = 0
    try:
        for seq in seqs:
            refs = {(i, j): T for i, j, T, _f, _r in seq.reference_pairs()}
            scans: dict[int, np.ndarray] = {}
            for step in steps:
                for chain in _chains(refs, step):
                    order = [n for n, _ in SETTINGS][:: 1 if turn % 2 == 0 else -1]
                    turn += 1
                    for name in order:
                        reg = regs[name]
                        reg.clear_cache()
                        guess = None
                        for a, b in zip(chain, chain[1:], strict=False):
                            tgt = scans.setdefault(a, seq.scan(a))
                            src = scans.setdefault(b, seq.scan(b))
                            t0 = time.perf_counter()
                            res = reg.register(src, tgt, initial_guess=guess)
                            ms = (time.perf_counter() - t0) * 1e3
                            re, te = transform_errors(res.transform, refs[(a, b)])
                            if guess is not None:
                                right = re < RE_THRESHOLD_DEG and te < TE_THRESHOLD_M
                                ok = bool(res.success and right)
                                rows[name].append((step, ms, re, te, ok))
                            guess = res.transform if res.success else None
                    print(f'{seq.name} step {step} chain {chain[0]}..{chain[-1]}', flush=True)
    finally:
        for reg in regs.values():
            reg.close()
    print('| setting | step | pairs | ms median / p95 | RE / TE median (deg / m) | success |')
    print('|---|---:|---:|---|---|---:|')
    for name, _ in SETTINGS:
        a = np.array(rows[name], float)
        for step in steps:
            m = a[a[:, 0] == step] if len(a) else a
            if not len(m):
                continue
            print(
                f'| {name} | {step} | {len(m)} | {np.median(m[:, 1]):.0f} / '
                f'{np.percentile(m[:, 1], 95):.0f} | {np.median(m[:, 2]):.3f} / '
                f'{np.median(m[:, 3]):.3f} | {int(m[:, 4].sum())}/{len(m)} |'
            )
    a, b = (np.array(rows[name], float) for name, _ in SETTINGS)
    if len(a) and len(a) == len(b):
        print(f'paired unseeded - seeded: {np.median(a[:, 1] - b[:, 1]):.0f} ms median')


if __name__ == '__main__':
    main()

#!/usr/bin/env python3
"""Where the pipeline's refiner puts a pair when it starts from the reference itself.

Each pair's refiner cloud is prepared as the pipeline prepares it. The refiner (GICP, or
open3d point-to-plane for ``p2p*`` variants) starts at the reference ``T_i_j``. What it
returns is how far its objective's minimum lies from that reference. The network plays no
part here: this is the floor of the pipeline's answer, whatever start the network gives it.
``--chained FILE`` starts from that file's transforms instead (e.g. the drive's step-20 pairs
chained from step 1) and reports the distance to both.

    OMP_NUM_THREADS=1 python tools/refine_drift.py --data kitti00 --steps 3,4,8-11
    OMP_NUM_THREADS=1 python tools/refine_drift.py --data raw0005 --steps 20 --every 5 \\
        --chained ../shared/data/kitti_raw_0005/reference_pairs_chained_step20.txt
"""

from __future__ import annotations

import argparse

import numpy as np

VARIANTS = {
    'default': {},
    'before': {'refine': {'schedule': [2.0], 'max_correspondence': 1.0}},  # ended at 1.0 m
    'fine': {'preprocess': {'refine_voxel_size': 0.3}},
    'p2p': {},
}
BANDS = ((0.0, 1.5), (1.5, 4.6), (4.6, 6.5), (6.5, 9.5))


def main(argv: list[str] | None = None) -> int:
    from relato_core.config import RelatoConfig
    from relato_core.geometry import transform_errors
    from relato_core.stages.prepare import get_preparer
    from relato_core.stages.refine import Gicp, PointToPlane
    from relato_lab.data.kitti import KittiSequence, read_reference_pairs
    from relato_lab.data.pairs import parse_steps, reference_chain
    from relato_lab.data.real import REAL_SETS

    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--data', default='kitti00', help='a real set name or a sequence folder')
    ap.add_argument('--steps', default='5,10', help='frame gaps (chained where not direct)')
    ap.add_argument('--every', type=int, default=1, help='every N-th pair')
    ap.add_argument('--chained', help='start from these reference pairs instead')
    ap.add_argument('--variants', default='before,default,fine', help=', '.join(VARIANTS))
    args = ap.parse_args(argv)
    folder = REAL_SETS[args.data].sequence() if args.data in REAL_SETS else args.data
    seq = KittiSequence(folder)
    pairs = reference_chain(seq, parse_steps(args.steps))[:: args.every]
    starts = (
        {(i, j): T for i, j, T, *_ in read_reference_pairs(args.chained)} if args.chained else {}
    )
    for name in args.variants.split(','):
        cfg = RelatoConfig.from_dict({**VARIANTS[name], 'pipeline': {'cache_clouds': False}})
        prepare = get_preparer(cfg)
        refine = PointToPlane(cfg.refine) if name.startswith('p2p') else Gicp(cfg.refine, 1)
        rows = []
        for i, j, T in pairs:
            start = starts.get((i, j), T)
            R = refine(start, prepare(seq.scan(j)), prepare(seq.scan(i)))
            rows.append([np.linalg.norm(T[:3, 3]), *transform_errors(R, start),
                         *transform_errors(R, T)])  # fmt: skip
        out = np.array(rows)
        for lo, hi in BANDS:
            sel = (out[:, 0] >= lo) & (out[:, 0] < hi)
            if not sel.any():
                continue
            med = np.median(out[sel, 1:], axis=0)
            line = f'{args.data} {name:8s} {lo:g}-{hi:g} m, {sel.sum():3d} pairs: from its start '
            line += f'{med[0]:.3f} deg / {med[1]:.3f} m'
            if starts:
                line += f'; from the direct reference {med[2]:.3f} deg / {med[3]:.3f} m'
            print(line + ' (medians)', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

"""``relato evaluate``: network-only RE/TE on real KITTI pairs at every rotation level.

For each reference pair ``(i, j, T_i_j)`` of ``reference_pairs_icp.txt`` (steps 1, 5, 10) the
source (scan ``j``) is rotated about the sensor's z axis by ``theta`` before pre-processing and
registered onto the target (scan ``i``); the ground truth is ``T_i_j @ inv(Rz(theta))``. The
network's coarse and refined estimates are scored (no classical refinement).

Example:
    relato evaluate --variant yaw --out runs/eval_yaw
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
import torch

from relato_core.config import RelatoConfig
from relato_core.errors import RelatoError
from relato_core.geometry import rot_z, transform_errors
from relato_core.model.inference import NetworkEstimator
from relato_lab.data.kitti import KittiSequence

__all__ = ['LEVELS', 'configure', 'run', 'evaluate', 'summarise', 'format_table']

LEVELS = [-180, -135, -90, -45, 0, 45, 90, 135, 180]


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato evaluate`` arguments."""
    parser.add_argument(
        '--data',
        required=True,
        help='KITTI odometry root (or a sequence folder) with reference pairs, '
        'e.g. ../shared/data/kitti_odometry_00',
    )
    parser.add_argument('--sequence', default='00')
    parser.add_argument('--variant', choices=('yaw', 'paper'), default='yaw')
    parser.add_argument('--weights', default='default', help="'default' or a .pt path")
    parser.add_argument('--top-k', type=int, help='softmax pooling K (ablation)')
    parser.add_argument(
        '--robust',
        action=argparse.BooleanOptionalAction,
        default=None,
        help='spatial-consistency weights + re-solves (default: on for yaw, off for paper)',
    )
    parser.add_argument('--levels', default=','.join(str(v) for v in LEVELS), help='degrees')
    parser.add_argument('--steps', default='1,5,10')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--out', help='folder for results.json and results.csv')


def _sequence(path: Path, sequence: str) -> KittiSequence:
    candidate = path / 'sequences' / sequence
    return KittiSequence(candidate if candidate.is_dir() else path)


def evaluate(
    est: NetworkEstimator,
    seq: KittiSequence,
    levels: list[float],
    steps: list[int],
) -> list[dict]:
    """One row per (pair, level): ``i, j, step, level, re/te coarse/refined, ms``."""
    rows = []
    pairs = [p for p in seq.reference_pairs() if p[1] - p[0] in steps]
    if not pairs:
        raise RelatoError(f'{seq.path}: no reference pairs at steps {steps}')
    for i, j, T_ij, *_ in pairs:
        target = est.prepare(seq.scan(i))
        raw = seq.scan(j)
        for level in levels:
            Rz = rot_z(math.radians(level))
            src = raw.copy()
            src[:, :3] = raw[:, :3] @ Rz[:3, :3].T.astype(np.float32)
            gt = T_ij @ np.linalg.inv(Rz)
            out = est.estimate(src, target)
            row = {'i': i, 'j': j, 'step': j - i, 'level': level}
            for key in ('coarse', 'refined'):
                re, te = transform_errors(getattr(out, key), gt)
                row[f're_{key}'] = float(re)
                row[f'te_{key}'] = float(te)
            row['ms'] = out.timings['network']
            rows.append(row)
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    """Per level: median RE/TE coarse and refined, success (RE < 5 deg and TE < 2 m)."""
    out = []
    for level in sorted({r['level'] for r in rows}):
        sel = [r for r in rows if r['level'] == level]
        entry = {'level': level, 'pairs': len(sel)}
        for key in ('coarse', 'refined'):
            re = np.array([r[f're_{key}'] for r in sel])
            te = np.array([r[f'te_{key}'] for r in sel])
            entry[f're_{key}'] = float(np.median(re))
            entry[f'te_{key}'] = float(np.median(te))
            entry[f'success_{key}'] = float(np.mean((re < 5.0) & (te < 2.0)))
        out.append(entry)
    return out


def format_table(summary: list[dict], title: str) -> str:
    """A Markdown table of the per-level summary."""
    lines = [
        f'{title}',
        '',
        '| level | pairs | coarse RE (deg) | coarse TE (m) | refined RE (deg) | refined TE (m) '
        '| refined success |',
        '|---:|---:|---:|---:|---:|---:|---:|',
    ]
    for e in summary:
        lines.append(
            f'| {e["level"]:g} | {e["pairs"]} | {e["re_coarse"]:.2f} | {e["te_coarse"]:.2f} | '
            f'{e["re_refined"]:.2f} | {e["te_refined"]:.2f} | {100 * e["success_refined"]:.0f} % |'
        )
    mean = {
        k: float(np.mean([e[k] for e in summary]))
        for k in ('re_coarse', 'te_coarse', 're_refined', 'te_refined', 'success_refined')
    }
    lines.append(
        f'| mean | | {mean["re_coarse"]:.2f} | {mean["te_coarse"]:.2f} | '
        f'{mean["re_refined"]:.2f} | {mean["te_refined"]:.2f} | '
        f'{100 * mean["success_refined"]:.0f} % |'
    )
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``relato evaluate``."""
    torch.set_num_threads(max(1, args.threads))
    model = {'variant': args.variant, 'weights': args.weights}
    if args.top_k:
        model['top_k'] = args.top_k
    robust = args.variant == 'yaw' if args.robust is None else args.robust
    if not robust:
        model.update(consistency_sigma=0.0, robust_iterations=0)
    try:
        cfg = RelatoConfig.from_dict({'model': model})
        est = NetworkEstimator(cfg)
        seq = _sequence(Path(args.data), args.sequence)
        levels = [float(v) for v in args.levels.split(',') if v]
        steps = [int(v) for v in args.steps.split(',') if v]
        rows = evaluate(est, seq, levels, steps)
    except RelatoError as err:
        print(f'relato evaluate: {err}')
        return 1
    summary = summarise(rows)
    title = (
        f'variant {args.variant}, weights {args.weights}, K {est.model_cfg.top_k}, '
        f'robust solve {"on" if robust else "off"}'
    )
    print(format_table(summary, title))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / 'results.json').write_text(
            json.dumps({'title': title, 'summary': summary, 'rows': rows}, indent=1)
        )
        with (out / 'results.csv').open('w', newline='') as f:
            writer = csv.DictWriter(f, list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return 0

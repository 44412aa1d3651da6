"""``relato evaluate``: network-only RE/TE on real KITTI pairs at every rotation level.

For each reference pair ``(i, j, T_i_j)`` of ``reference_pairs_icp.txt`` (steps 1, 5, 10) the
source (scan ``j``) is rotated about the sensor's z axis by ``theta`` before pre-processing and
registered onto the target (scan ``i``); the ground truth is ``T_i_j @ inv(Rz(theta))``. The
network's coarse and refined estimates are scored (no classical refinement).

``--chain`` adds, for the gaps in ``--steps`` without a reference, pairs whose ground truth is
the product of the references along the way (KITTI 00 in ../shared has frames 0-10 and 15, so
gaps 3/4 give 2-3 m pairs and 8-11 give 6-9 m ones). Every row records the pair's distance;
the summary is per level and per distance band (``--bands``), with two success rates: the
paper-style RE < 5 deg and TE < 2 m, and the strict RE < 5 deg and TE < 0.6 m of the scoring.

Example:
    relato evaluate --variant yaw --out runs/eval_yaw
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from relato_core.config import PRESETS, RelatoConfig
from relato_core.errors import RelatoError
from relato_core.geometry import rot_z, transform_errors
from relato_core.model.inference import NetworkEstimator
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.pairs import parse_steps, reference_chain
from relato_lab.data.real import REAL_SETS
from relato_lab.scoring import RE_THRESHOLD_DEG, TE_THRESHOLD_M

__all__ = [
    'LEVELS',
    'configure',
    'run',
    'evaluate',
    'summarise',
    'summarise_bands',
    'format_table',
    'format_bands',
]

LEVELS = [-180, -135, -90, -45, 0, 45, 90, 135, 180]


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato evaluate`` arguments."""
    parser.add_argument(
        '--data',
        required=True,
        help='KITTI odometry root (or a sequence folder) with reference pairs, '
        'e.g. ../shared/data/kitti_odometry_00, or a real set by name: kitti00, raw22, raw0005 '
        '(under RELATO_DATA; raw0005 also RELATO_RAW0005)',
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
    parser.add_argument(
        '--iterations',
        type=int,
        help='network passes, each on the source re-centred by the estimate '
        "(default: the config's for yaw, 1 for paper)",
    )
    parser.add_argument(
        '--iterate-min-translation', type=float, help='m; another pass only above this'
    )
    parser.add_argument('--levels', default=','.join(str(v) for v in LEVELS), help='degrees')
    parser.add_argument('--steps', default='1,5,10', help='frame gaps: 1,5,10 or 8-11')
    parser.add_argument(
        '--chain',
        action='store_true',
        help='gaps without a reference: chain the references (ground truth = their product)',
    )
    parser.add_argument(
        '--bands', default='0,1.5,4.5,9.5,20', help='distance band edges (m) of the summary'
    )
    parser.add_argument(
        '--ground',
        choices=('remove', 'keep'),
        help="the network's input without or with its ground points "
        '(preprocess.ground; default: remove for yaw, keep for paper)',
    )
    parser.add_argument(
        '--per-step',
        type=int,
        default=0,
        help='at most N pairs per step, evenly spread over the sequence (0: every pair)',
    )
    parser.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='SECTION.FIELD=VALUE',
        help='any run-time config value (YAML value; repeatable), e.g. preprocess.fps=exact',
    )
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--out', help='folder for results.json and results.csv')


def _sequence(path: Path, sequence: str) -> KittiSequence:
    if str(path) in REAL_SETS:
        return KittiSequence(REAL_SETS[str(path)].sequence())
    candidate = path / 'sequences' / sequence
    return KittiSequence(candidate if candidate.is_dir() else path)


def evaluate(
    est: NetworkEstimator,
    seq: KittiSequence,
    levels: list[float],
    steps: list[int],
    chain: bool = False,
    per_step: int = 0,
) -> list[dict]:
    """One row per (pair, level): ``i, j, step, dist, level, re/te coarse/refined, ms``.

    ``per_step``: at most that many pairs of each step, evenly spread (0: all).
    """
    rows = []
    if chain:
        pairs = reference_chain(seq, steps)
    else:
        pairs = [p[:3] for p in seq.reference_pairs() if p[1] - p[0] in steps]
    if per_step > 0:
        pairs = _spread(pairs, per_step)
    if not pairs:
        raise RelatoError(f'{seq.path}: no reference pairs at steps {steps}')
    for i, j, T_ij in pairs:
        target = est.prepare(seq.scan(i))
        raw = seq.scan(j)
        for level in levels:
            Rz = rot_z(math.radians(level))
            src = raw.copy()
            src[:, :3] = raw[:, :3] @ Rz[:3, :3].T.astype(np.float32)
            gt = T_ij @ np.linalg.inv(Rz)
            out = est.estimate(src, target)
            dist = float(np.linalg.norm(T_ij[:3, 3]))
            row = {'i': i, 'j': j, 'step': j - i, 'dist': dist, 'level': level}
            for key in ('coarse', 'refined'):
                re, te = transform_errors(getattr(out, key), gt)
                row[f're_{key}'] = float(re)
                row[f'te_{key}'] = float(te)
            row['ms'] = out.timings['network']
            row['passes'] = out.passes
            rows.append(row)
    return rows


def _spread(pairs: list, per_step: int) -> list:
    """At most ``per_step`` of the ``(i, j, T)`` pairs of each step, evenly spaced."""
    out = []
    for step in sorted({j - i for i, j, _ in pairs}):
        mine = [p for p in pairs if p[1] - p[0] == step]
        keep = np.unique(np.linspace(0, len(mine) - 1, min(per_step, len(mine))).round())
        out += [mine[int(k)] for k in keep]
    return out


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
            entry[f'strict_{key}'] = float(
                np.mean((re < RE_THRESHOLD_DEG) & (te < TE_THRESHOLD_M))
            )
        out.append(entry)
    return out


def summarise_bands(rows: list[dict], edges: list[float]) -> list[dict]:
    """Per distance band ``[lo, hi)``: the per-level summaries and their mean / worst.

    Returns:
        One dict per non-empty band: ``band``, ``pairs`` (per level), ``dist`` (range, m),
        ``levels`` (the :func:`summarise` entries) and, for coarse and refined, the mean and
        the worst of the level medians and the lowest strict success over the levels.
    """
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = [r for r in rows if lo <= r['dist'] < hi]
        if not sel:
            continue
        levels = summarise(sel)
        dists = [r['dist'] for r in sel]
        entry = {
            'band': f'{lo:g}-{hi:g} m',
            'pairs': levels[0]['pairs'],
            'dist': [float(min(dists)), float(max(dists))],
            'levels': levels,
        }
        for key in ('coarse', 'refined'):
            for m in ('re', 'te'):
                vals = [e[f'{m}_{key}'] for e in levels]
                entry[f'{m}_{key}_mean'] = float(np.mean(vals))
                entry[f'{m}_{key}_worst'] = float(np.max(vals))
            strict = [e[f'strict_{key}'] for e in levels]
            entry[f'strict_{key}_min'] = float(np.min(strict))
            entry[f'strict_{key}_mean'] = float(np.mean(strict))
        out.append(entry)
    return out


def format_bands(bands: list[dict], title: str) -> str:
    """A Markdown table per distance band (mean / worst of the level medians, strict success)."""
    lines = [
        title,
        '',
        '| band | pairs/level | dist (m) | stage | RE mean / worst (deg) | TE mean / worst (m) '
        f'| success RE<{RE_THRESHOLD_DEG:g}°, TE<{TE_THRESHOLD_M:g} m: min / mean |',
        '|---|---:|---|---|---:|---:|---:|',
    ]
    for b in bands:
        for key in ('coarse', 'refined'):
            lines.append(
                f'| {b["band"]} | {b["pairs"]} | {b["dist"][0]:.1f}-{b["dist"][1]:.1f} | {key} | '
                f'{b[f"re_{key}_mean"]:.2f} / {b[f"re_{key}_worst"]:.2f} | '
                f'{b[f"te_{key}_mean"]:.2f} / {b[f"te_{key}_worst"]:.2f} | '
                f'{100 * b[f"strict_{key}_min"]:.0f} / {100 * b[f"strict_{key}_mean"]:.0f} % |'
            )
    return '\n'.join(lines)


def format_table(summary: list[dict], title: str) -> str:
    """A Markdown table of the per-level summary."""
    lines = [
        f'{title}',
        '',
        '| level | pairs | coarse RE (deg) | coarse TE (m) | refined RE (deg) | refined TE (m) '
        '| refined success (TE < 2 m) | refined success (TE < 0.6 m) |',
        '|---:|---:|---:|---:|---:|---:|---:|---:|',
    ]
    for e in summary:
        lines.append(
            f'| {e["level"]:g} | {e["pairs"]} | {e["re_coarse"]:.2f} | {e["te_coarse"]:.2f} | '
            f'{e["re_refined"]:.2f} | {e["te_refined"]:.2f} | {100 * e["success_refined"]:.0f} % '
            f'| {100 * e["strict_refined"]:.0f} % |'
        )
    keys = ('re_coarse', 'te_coarse', 're_refined', 'te_refined', 'success_refined')
    mean = {k: float(np.mean([e[k] for e in summary])) for k in (*keys, 'strict_refined')}
    lines.append(
        f'| mean | | {mean["re_coarse"]:.2f} | {mean["te_coarse"]:.2f} | '
        f'{mean["re_refined"]:.2f} | {mean["te_refined"]:.2f} | '
        f'{100 * mean["success_refined"]:.0f} % | {100 * mean["strict_refined"]:.0f} % |'
    )
    return '\n'.join(lines)


def _params(items: list[str]) -> dict[str, dict]:
    """``['preprocess.fps=exact', ...]`` -> ``{'preprocess': {'fps': 'exact'}}``.

    Raises:
        RelatoError: an entry not of the form SECTION.FIELD=VALUE.
    """
    import yaml

    out: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition('=')
        section, dot, name = key.partition('.')
        if not (sep and dot and section and name):
            raise RelatoError(f'--param {item!r}: write SECTION.FIELD=VALUE')
        out.setdefault(section, {})[name] = yaml.safe_load(value)
    return out


def run(args: argparse.Namespace) -> int:
    """Entry point of ``relato evaluate``."""
    torch.set_num_threads(max(1, args.threads))
    model = {'variant': args.variant, 'weights': args.weights}
    if args.top_k:
        model['top_k'] = args.top_k
    robust = args.variant == 'yaw' if args.robust is None else args.robust
    if not robust:
        model.update(consistency_sigma=0.0, robust_iterations=0)
    if args.iterations is not None:
        model['iterations'] = args.iterations
    elif args.variant == 'paper':
        model['iterations'] = 1
    if args.iterate_min_translation is not None:
        model['iterate_min_translation'] = args.iterate_min_translation
    # the paper's input is the preset's; --ground overrides either variant's
    pre = dict(PRESETS['paper'].get('preprocess', {})) if args.variant == 'paper' else {}
    if args.ground:
        pre['ground'] = args.ground
    try:
        data = {'model': model, 'preprocess': pre}
        for section, values in _params(args.param).items():
            data.setdefault(section, {}).update(values)
        cfg = RelatoConfig.from_dict(data)
        est = NetworkEstimator(cfg)
        seq = _sequence(Path(args.data), args.sequence)
        levels = [float(v) for v in args.levels.split(',') if v]
        steps = parse_steps(args.steps)
        edges = [float(v) for v in args.bands.split(',') if v]
        rows = evaluate(est, seq, levels, steps, args.chain, args.per_step)
    except RelatoError as err:
        print(f'relato evaluate: error: {err}', file=sys.stderr)
        return 2
    summary = summarise(rows)
    title = (
        f'variant {args.variant}, weights {args.weights}, K {est.model_cfg.top_k}, '
        f'robust solve {"on" if robust else "off"}, passes <= {est.model_cfg.iterations}, '
        f'refinement {est.architecture.refinement}'
        + (
            f' ({est.architecture.refine_source})'
            if est.architecture.refinement == 'local'
            else ''
        )
        + f', ground {est.cfg.preprocess.ground}'
    )
    bands = summarise_bands(rows, edges)
    print(format_table(summary, title))
    print()
    print(
        format_bands(bands, 'per distance band (levels pooled as mean / worst of their medians)')
    )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / 'results.json').write_text(
            json.dumps(
                {'title': title, 'summary': summary, 'bands': bands, 'rows': rows}, indent=1
            )
        )
        with (out / 'results.csv').open('w', newline='') as f:
            writer = csv.DictWriter(f, list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return 0

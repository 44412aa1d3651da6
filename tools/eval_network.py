"""Benchmark (not a test): the network alone, per yaw level, on buildings, streets and real data,
for several weights side by side on the same pairs.

Usage:
    OMP_NUM_THREADS=1 nice -n 10 python tools/eval_network.py \
        --weights old=default new=runs/ft/last.pt --out runs/evalnet \
        [--sets sim-building-os0-64,sim-street-os1-64,kitti00,raw22,raw0005,ouster]
        [--per-band 8] [--per-group 4] [--levels -180,-135,...,180] [--png docs/x.png]

"Network alone" is what ``relato benchmark`` reports as ``relato:network``:
``Registrar.network_estimate`` (every pass of the network, its refined answer, no classical
refinement or verification), cold pairs (both scans prepared in the call). The source (scan
``j``) is turned about the sensor's z axis by each level; the truth is ``T_i_j @ inv(Rz)``.
Right: RE < 5 deg and TE < 0.6 m (relato_lab/scoring.py).

Pairs:
- ``sim-KIND-SENSOR``: the benchmark's simulated datasets (``relato_lab.data.sim_datasets``,
  simulated once under ``OUT/sim``), ``--per-band`` pairs in each of the bands 2-4 m and ~8 m.
- ``kitti00``, ``raw22`` (steps 5, 10) and ``raw0005`` (steps 5, 10, 20): their ICP reference
  pairs, ``--per-group`` per step drawn with seed 0 as ``relato benchmark --per-group`` does,
  banded by distance as its per-set table (1.5-4.6 m as "2-4 m", 6.5-9.5 m as "~8 m"). Set
  ``RELATO_DATA`` / ``RELATO_RAW0005``; a set that is not there is skipped with a line.
- ``ouster``: each real frame against itself (two different 90 % subsets), the source moved 3 m
  ("2-4 m") and 8 m ("~8 m") forward: a sanity check of the real sensor's point pattern, not a
  pair of two scans.

Writes ``OUT/rows_LABEL.json`` per weights (with ``--reuse`` a later run keeps the rows of
the same weights and pairs and measures only what is new), ``OUT/summary.md`` and a PNG
(``--png``, default ``OUT/figure.png``): per set and band, the success of the worst level and
the mean of the level medians.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.errors import DataError  # noqa: E402
from relato_core.geometry import rot_z, transform_errors  # noqa: E402
from relato_lab.scoring import RE_THRESHOLD_DEG, TE_THRESHOLD_M  # noqa: E402

LEVELS = (-180, -135, -90, -45, 0, 45, 90, 135, 180)
REAL_STEPS = {'kitti00': [5, 10], 'raw22': [5, 10], 'raw0005': [5, 10, 20]}
REAL_BANDS = {'2-4 m': (1.5, 4.6), '~8 m': (6.5, 9.5)}
DEFAULT_SETS = (
    'sim-building-os0-64,sim-building-os1-64,sim-street-os1-64,sim-street-hdl64,'
    'kitti00,raw22,raw0005,ouster'
)


@dataclass
class EvalPair:
    """Scan ``source`` onto scan ``target``; ``T`` maps the source into the target."""

    dataset: str
    band: str
    key: str
    target: np.ndarray
    source: np.ndarray
    T: np.ndarray
    up_t: np.ndarray | None = None  # the world's up in the target's sensor frame, where known
    up_s: np.ndarray | None = None


def sim_set(name: str, cache: Path, per_band: int) -> list[EvalPair]:
    from relato_lab.data.building import read_building
    from relato_lab.data.sim_datasets import sim_pairs

    out = []
    for _, seq, i, j, T, band, _alias in sim_pairs([name], cache, per_band * 2, 0):
        building = read_building(seq.path)
        ups = [None, None]
        if building is not None:  # the walk's world pose of frame 0: the scans' true tilt
            first = building[1]
            ups = [(first @ seq.pose_velo(f))[2, :3] for f in (i, j)]
        out.append(EvalPair(name, band, f'{i}-{j}', seq.scan(i), seq.scan(j), T, *ups))
    return out


def levelling(up: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking the unit vector ``up`` onto z."""
    up = up / np.linalg.norm(up)
    axis = np.cross(up, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), float(up[2])
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def real_sets(names: list[str], per_group: int) -> list[EvalPair]:
    """The ICP reference pairs of real sets drawn in one call (sets that share their steps, as
    one ``relato benchmark`` run over them draws them: the same pairs as its tables)."""
    from relato_lab.benchmark import Source, collect_pairs
    from relato_lab.data.real import REAL_SETS

    sources = []
    for name in names:
        real = REAL_SETS[name]
        try:
            sources.append(Source(real.sequence(), name, real.references()))
        except DataError as err:
            print(f'{name}: {err} -- skipped', flush=True)
    if not sources:
        return []
    out = []
    for p in collect_pairs(sources, REAL_STEPS[names[0]], 0, 0, per_group):
        dist = float(np.linalg.norm(p.T_ij[:3, 3]))
        band = next((b for b, (lo, hi) in REAL_BANDS.items() if lo <= dist < hi), None)
        if band is not None:
            scans = p.seq.scan(p.i), p.seq.scan(p.j)
            out.append(EvalPair(p.name, band, f'{p.i}-{p.j}', *scans, p.T_ij))
    return out


def ouster_set() -> list[EvalPair]:
    from relato_lab.data.real import REAL_SETS

    folder = REAL_SETS['ouster'].sequence()
    out = []
    for path in sorted(folder.glob('*.npy')):
        if path.stem.endswith('_col'):
            continue
        pts = np.load(path).astype(np.float32)
        rng = np.random.default_rng(1)
        for band, shift in (('2-4 m', 3.0), ('~8 m', 8.0)):
            T = np.eye(4)
            T[0, 3] = shift  # the source sensor `shift` m ahead of the target's
            tgt = pts[rng.random(len(pts)) < 0.9]
            src = pts[rng.random(len(pts)) < 0.9].copy()
            inv = np.linalg.inv(T)
            src[:, :3] = src[:, :3] @ inv[:3, :3].T.astype(np.float32) + inv[:3, 3]
            out.append(EvalPair('ouster', band, path.stem, tgt, src, T))
    return out


def collect(sets: list[str], cache: Path, per_band: int, per_group: int) -> list[EvalPair]:
    pairs = []
    for name in sets:
        try:
            if name.startswith('sim-'):
                pairs += sim_set(name, cache, per_band)
            elif name == 'ouster':
                pairs += ouster_set()
        except DataError as err:
            print(f'{name}: {err} -- skipped', flush=True)
    real = [name for name in sets if name in REAL_STEPS]
    for steps in dict.fromkeys(str(REAL_STEPS[name]) for name in real):
        pairs += real_sets([n for n in real if str(REAL_STEPS[n]) == steps], per_group)
    unknown = [n for n in sets if not n.startswith('sim-') and n not in (*REAL_STEPS, 'ouster')]
    if unknown:
        raise SystemExit(f'unknown sets {unknown}')
    return pairs


def _key(dataset: str, band: str, pair: str, level: float) -> str:
    return f'{dataset}|{band}|{pair}|{level:g}'


def evaluate(
    weights: str,
    pairs: list[EvalPair],
    levels: list[float],
    known: dict[str, dict],
    oracle_level: bool = False,
    scale: float = 1.0,
) -> list[dict]:
    """One row per (pair, level) for the network of ``weights`` ('default' or a .pt); rows in
    ``known`` (by :func:`_key`) are kept, not measured again. ``oracle_level``: where a pair
    knows the true up of its scans, both are levelled before the network (the answer mapped
    back): what a gravity estimate would give the network (an experiment, not a method).
    ``scale``: both scans scaled by it before the network, its translation scaled back (an
    experiment: a room seen at a street's scale)."""
    from relato_core.registrar import Registrar

    cfg = RelatoConfig.from_dict(
        {'model': {'weights': weights}, 'pipeline': {'cache_clouds': False}}
    )
    reg = Registrar(cfg)
    rows, started = [], time.monotonic()
    for n, p in enumerate(pairs):
        for level in levels:
            if _key(p.dataset, p.band, p.key, level) in known:
                rows.append(known[_key(p.dataset, p.band, p.key, level)])
                continue
            Rz = rot_z(math.radians(level))
            src = p.source.copy()
            src[:, :3] = p.source[:, :3] @ Rz[:3, :3].T.astype(np.float32)
            tgt, Ls, Lt = p.target, np.eye(4), np.eye(4)
            if oracle_level and p.up_t is not None:
                Lt[:3, :3], Ls[:3, :3] = levelling(p.up_t), levelling(Rz[:3, :3] @ p.up_s)
                tgt = p.target.copy()
                tgt[:, :3] = p.target[:, :3] @ Lt[:3, :3].T.astype(np.float32)
                src[:, :3] = src[:, :3] @ Ls[:3, :3].T.astype(np.float32)
            if scale != 1.0:
                src, tgt = src.copy(), tgt.copy()
                src[:, :3] *= scale
                tgt[:, :3] *= scale
            est = reg.network_estimate(src, tgt)
            net = est.refined.copy()
            net[:3, 3] /= scale
            answer = Lt.T @ net @ Ls
            re, te = transform_errors(answer, p.T @ np.linalg.inv(Rz))
            rows.append(
                {'dataset': p.dataset, 'band': p.band, 'pair': p.key, 'level': level,
                 're': float(re), 'te': float(te)}
            )  # fmt: skip
        if (n + 1) % 10 == 0:
            print(f'  {weights}: {n + 1}/{len(pairs)} pairs, {time.monotonic() - started:.0f} s',
                  flush=True)  # fmt: skip
    return rows


def summarise(rows: list[dict]) -> dict[tuple[str, str], dict]:
    """Per (dataset, band): per level right / pairs and medians; mean of the level medians."""
    out = {}
    for key in dict.fromkeys((r['dataset'], r['band']) for r in rows):
        sel = [r for r in rows if (r['dataset'], r['band']) == key]
        per = {}
        for lv in sorted({r['level'] for r in sel}):
            mine = [r for r in sel if r['level'] == lv]
            re = np.array([r['re'] for r in mine])
            te = np.array([r['te'] for r in mine])
            right = int(np.sum((re < RE_THRESHOLD_DEG) & (te < TE_THRESHOLD_M)))
            per[lv] = {'right': right, 'pairs': len(mine), 're': float(np.median(re)),
                       'te': float(np.median(te))}  # fmt: skip
        out[key] = {
            'levels': per,
            'worst': min(v['right'] / v['pairs'] for v in per.values()),
            'all': sum(v['right'] for v in per.values()) / sum(v['pairs'] for v in per.values()),
            're': float(np.mean([v['re'] for v in per.values()])),
            'te': float(np.mean([v['te'] for v in per.values()])),
            'pairs': next(iter(per.values()))['pairs'],
        }
    return out


def table(results: dict[str, dict]) -> str:
    """Markdown: per set and band, each weights' worst-level / overall success and medians."""
    labels = list(results)
    keys = list(dict.fromkeys(k for s in results.values() for k in s))
    head = ' | '.join(f'{lb}: worst / all right, RE / TE' for lb in labels)
    lines = [f'| set | band | pairs | {head} |', '|---|---|---:|' + '---|' * len(labels)]
    for key in keys:
        cells = []
        for lb in labels:
            s = results[lb].get(key)
            cells.append('-' if s is None else
                         f'{100 * s["worst"]:.0f} / {100 * s["all"]:.1f} %, '
                         f'{s["re"]:.2f}° / {s["te"]:.3f} m')  # fmt: skip
        pairs = next(results[lb][key]['pairs'] for lb in labels if key in results[lb])
        lines.append(f'| {key[0]} | {key[1]} | {pairs} | ' + ' | '.join(cells) + ' |')
    lines += ['', 'Per level (right / pairs):', '']
    for key in keys:
        for lb in labels:
            s = results[lb].get(key)
            if s is not None:
                per = ' '.join(
                    f'{lv:+.0f}:{v["right"]}/{v["pairs"]}' for lv, v in s['levels'].items()
                )
                lines.append(f'- {key[0]} {key[1]} {lb}: {per}')
    return '\n'.join(lines)


def plot(results: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    labels = list(results)
    keys = list(dict.fromkeys(k for s in results.values() for k in s))
    names = [f'{d}\n{b}' for d, b in keys]
    x = np.arange(len(keys))
    width = 0.8 / len(labels)
    fig, axes = plt.subplots(3, 1, figsize=(max(10, 0.9 * len(keys)), 10), sharex=True)
    for n, lb in enumerate(labels):
        s = results[lb]
        worst = [100 * s[k]['worst'] if k in s else np.nan for k in keys]
        re = [s[k]['re'] if k in s else np.nan for k in keys]
        te = [s[k]['te'] if k in s else np.nan for k in keys]
        for ax, vals in zip(axes, (worst, re, te), strict=True):
            ax.bar(x + (n - (len(labels) - 1) / 2) * width, vals, width, label=lb)
    axes[0].axhline(95, color='k', lw=0.8, ls='--')
    axes[0].set_ylabel('right at the worst level (%)')
    axes[1].set_ylabel('RE, mean of level medians (deg)')
    axes[2].set_ylabel('TE, mean of level medians (m)')
    axes[1].set_yscale('log')
    axes[2].set_yscale('log')
    axes[0].legend()
    axes[0].set_title(
        'the network alone (no classical refinement), 9 yaw levels, per set and band'
    )
    axes[2].set_xticks(x, names, rotation=60, ha='right', fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--weights', nargs='+', required=True, help='LABEL=default|PATH.pt')
    parser.add_argument('--sets', default=DEFAULT_SETS)
    parser.add_argument('--per-band', type=int, default=8, help='simulated pairs per band')
    parser.add_argument('--per-group', type=int, default=4, help='real pairs per step')
    parser.add_argument('--levels', default=','.join(str(v) for v in LEVELS))
    parser.add_argument('--out', type=Path, default=Path('runs/eval_network'))
    parser.add_argument('--reuse', action='store_true', help='keep rows already in OUT')
    parser.add_argument('--png', type=Path)
    parser.add_argument(
        '--oracle-level',
        action='store_true',
        help='experiment: level building scans by their true up before the network',
    )
    parser.add_argument(
        '--scale', type=float, default=1.0, help='experiment: scans scaled by this for the network'
    )
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    levels = [float(v) for v in args.levels.split(',') if v]
    pairs = collect([s for s in args.sets.split(',') if s], args.out / 'sim', args.per_band,
                    args.per_group)  # fmt: skip
    results = {}
    for item in args.weights:
        label, _, weights = item.partition('=')
        path = args.out / f'rows_{label}.json'
        known = {}
        if args.reuse and path.is_file():
            stored = json.loads(path.read_text())
            if stored['weights'] == weights:
                known = {_key(r['dataset'], r['band'], r['pair'], r['level']): r
                         for r in stored['rows']}  # fmt: skip
        rows = evaluate(weights or label, pairs, levels, known, args.oracle_level, args.scale)
        path.write_text(json.dumps({'weights': weights, 'levels': levels, 'rows': rows}))
        results[label] = summarise(rows)
    text = table(results)
    (args.out / 'summary.md').write_text(text + '\n')
    print(text)
    plot(results, args.png or args.out / 'figure.png')
    return 0


if __name__ == '__main__':
    sys.exit(main())

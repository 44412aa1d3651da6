"""Benchmark (not a test): false refusals next to wrong answers of pair registration on
simulated sensors, sparse (8, 16 beams) to dense (128 beams), and the real Ouster samples.

Usage:
    OMP_NUM_THREADS=1 python tools/bench_sparse.py [--pairs 10] [--fixed]
        [--png /tmp/sparse_pairs.png]
        [--sensors vlp16,8beam,os0-32,os1-128,hdl64] [--ouster ../shared/data/ouster_samples]

Per sensor model (``8beam``: every 8th ring of the OS1-64), one simulated street (no rolling
acquisition) and ``--pairs`` pairs 2, 3 and 4 m apart (the first frame that far), the source sensor
turned by 0, 90 and 180 degrees, registered by ``Registrar().register`` with the
default config (``--fixed``: the preprocessing and degeneracy gate of before, fixed for a
car-mounted HDL-64E: ``preprocess.adaptive: false``, ``verify.adaptive: false``).
Right: RE < 5 deg and TE < 0.6 m (relato_lab/scoring.py). Printed per sensor: pairs, right
answers, accepted, false refusals (refused but right, share of the right ones), wrong answers
(accepted but wrong) and the refusal reasons. ``--ouster``: each real scan's points before and
after preprocessing, and a self-pair (the scan against itself turned by 30 deg and shifted
0.5 m, each side a different random 90 % of the points). ``--png``: the table as a bar chart.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.geometry import transform_errors  # noqa: E402
from relato_core.preprocess import preprocess  # noqa: E402
from relato_core.registrar import Registrar  # noqa: E402
from relato_lab.data.sensors import sensor_model  # noqa: E402
from relato_lab.data.synth import SceneSimulator  # noqa: E402
from relato_lab.scoring import RE_THRESHOLD_DEG, TE_THRESHOLD_M  # noqa: E402

SENSORS = ('8beam', 'vlp16', 'os0-32', 'os1-128', 'hdl64')
YAWS = (0.0, 90.0, 180.0)
DISTANCES = (2.0, 3.0, 4.0)  # m; the first frame at least this far from the target's


def fixed_config() -> RelatoConfig:
    """The preprocessing and degeneracy gate of before (fixed for a car-mounted HDL-64E)."""
    return RelatoConfig.from_dict(
        {'preprocess': {'adaptive': False}, 'verify': {'adaptive': False}}
    )


def model(name: str):
    """The sensor model ``name`` (``8beam``: every 8th ring of the OS1-64)."""
    if name == '8beam':
        base = sensor_model('os1-64')
        return dataclasses.replace(base, elevations_deg=base.elevations_deg[::8], name='8beam')
    return sensor_model(name)


def bench_sensor(reg: Registrar, name: str, pairs: int, seed: int) -> dict:
    sim = SceneSimulator(seed=seed, trajectory='drive', frames=20 + 8 * pairs, sensor=model(name))
    pos = sim.poses[:, :3, 3]
    rows = []
    for k in range(pairs):
        i = 4 + 8 * k
        want, yaw = DISTANCES[k % len(DISTANCES)], YAWS[(k // len(DISTANCES)) % len(YAWS)]
        j = i + 1 + int(np.argmax(np.linalg.norm(pos[i + 1 :] - pos[i], axis=1) >= want))
        scan_i, scan_j, T_i_j = sim.pair(i, j, yaw)
        res = reg.register(scan_j, scan_i)
        rot, te = transform_errors(res.transform, T_i_j)
        right = rot < RE_THRESHOLD_DEG and te < TE_THRESHOLD_M
        dist = float(np.linalg.norm(T_i_j[:3, 3]))
        rows.append((right, bool(res.success), res.message, rot, te, dist, yaw))
    return summarise(name, rows)


def summarise(name: str, rows: list) -> dict:
    right = sum(r[0] for r in rows)
    accepted = sum(r[1] for r in rows)
    false_refusals = sum(r[0] and not r[1] for r in rows)
    wrong = sum(r[1] and not r[0] for r in rows)
    reasons = collections.Counter(
        re.split(r'[ :(][0-9~]', m)[0] for ok, m in ((r[1], r[2]) for r in rows) if not ok
    )
    return {
        'sensor': name,
        'pairs': len(rows),
        'right': right,
        'accepted': accepted,
        'false_refusals': false_refusals,
        'wrong': wrong,
        'reasons': dict(reasons),
        'rows': rows,
        'dist': (min(r[5] for r in rows), max(r[5] for r in rows)),
    }


def ouster(reg: Registrar, cfg: RelatoConfig, folder: Path) -> None:
    from relato_core.geometry import rot_z

    for path in sorted(folder.glob('*.npy')):
        if path.stem.endswith('_col'):
            continue
        pts = np.load(path)
        prep = preprocess(pts, cfg.preprocess)
        rng = np.random.default_rng(1)
        T = rot_z(np.radians(30.0))
        T[:3, 3] = (0.5, 0.0, 0.0)
        a = pts[rng.random(len(pts)) < 0.9]
        b = pts[rng.random(len(pts)) < 0.9].copy()
        b[:, :3] = b[:, :3] @ np.linalg.inv(T)[:3, :3].T + np.linalg.inv(T)[:3, 3]
        res = reg.register(b, a)  # T_a_b = T
        rot, te = transform_errors(res.transform, T)
        print(
            f'{path.stem:30s} points {len(pts):6d} valid {prep.num_valid:6d} '
            f'({100 * prep.num_valid / len(pts):5.1f} %) refine {len(prep.refine_points):6d} | '
            f'self-pair 30 deg 0.5 m: success {res.success} RE {rot:.2f} deg TE {te:.3f} m '
            f'({res.message})'
        )


def plot(results: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = [r['sensor'] for r in results]
    x = np.arange(len(names))
    fr = [100 * r['false_refusals'] / max(r['right'], 1) for r in results]
    wr = [100 * r['wrong'] / max(r['accepted'], 1) for r in results]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.bar(x - 0.2, fr, 0.4, label='false refusals (% of right answers)')
    ax.bar(x + 0.2, wr, 0.4, label='wrong answers (% of accepted)')
    ax.axhline(5, color='k', lw=0.5, ls='--')
    ax.set_xticks(x, names)
    ax.set_ylabel('%')
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--pairs', type=int, default=10)
    ap.add_argument('--sensors', default=','.join(SENSORS))
    ap.add_argument('--seed', type=int, default=5)
    ap.add_argument('--fixed', action='store_true', help='the fixed settings of before')
    ap.add_argument('--ouster', type=Path, default=None)
    ap.add_argument('--png', type=Path, default=None)
    ap.add_argument('--verbose', action='store_true')
    args = ap.parse_args(argv)
    cfg = fixed_config() if args.fixed else RelatoConfig()
    reg = Registrar(cfg)
    if args.ouster:
        ouster(reg, cfg, args.ouster)
    results = []
    print('sensor   pairs  dist m     right accepted false-refusals wrong  reasons (refused)')
    for name in args.sensors.split(','):
        if not name:
            continue
        t0 = time.perf_counter()
        r = bench_sensor(reg, name, args.pairs, args.seed)
        results.append(r)
        share = 100 * r['false_refusals'] / max(r['right'], 1)
        print(
            f'{name:8s} {r["pairs"]:5d}  {r["dist"][0]:.1f}-{r["dist"][1]:.1f}  {r["right"]:5d} '
            f'{r["accepted"]:8d} {r["false_refusals"]:8d} ({share:3.0f} %)'
            f' {r["wrong"]:5d}  {r["reasons"]}  [{time.perf_counter() - t0:.0f} s]',
            flush=True,
        )
        if args.verbose:
            for ok, acc, msg, rot, te, dist, yaw in r['rows']:
                print(
                    f'    right {ok!s:5} accepted {acc!s:5} RE {rot:7.2f} TE {te:6.2f} '
                    f'dist {dist:.1f} yaw {yaw:.0f}: {msg}'
                )
    if args.png and results:
        label = 'fixed (before)' if args.fixed else 'derived from the cloud'
        plot(results, args.png, f'pair registration, 2.4-4 m, yaw 0/90/180: {label}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

"""Benchmark (not a test): refusal against wrongness over the threshold of the alias check.

Usage:
    OMP_NUM_THREADS=1 python tools/bench_aliasing.py [--pairs 100] [--real]
        [--kitti ../shared/data/kitti_odometry_00/sequences/00]
        [--drive22 ../shared/data/kitti_raw_drive_22frames]
        [--drive0005 /work/data/kitti_raw_0005] [--png docs/verification_curve.png]
        [--json out.json] [--scenes corridor,hall,corridor_jittered,hall_asymmetric]
        [--street 0] [--street-sensors hdl64,vlp16] [--building 0] [--building-sensor os0-32]
        [--load a.json,b.json]

Every pair is registered once by ``Registrar().register`` with the default config and the
alias check reporting but never refusing (``verify.ambiguity_ratio`` set out of reach); the
alias ratio of the answer (:func:`relato_core.ambiguity.ambiguity`, the same search the verify
stage runs, rivals included) is recorded beside whether the answer was accepted by the other
checks and whether it is right (RE < 5 deg and TE < 0.6 m, relato_lab/scoring.py). An aliased
answer is not retried by the pipeline, so the answer at any threshold ``t`` is the same one:
at ``t`` it is refused when its ratio >= ``t``. Printed per data set and threshold: right
answers refused by the check, wrong answers accepted (confident-wrong).

The ratio is recorded twice: as the pipeline computes it and with every plan-view peak
compared (``plan_keep`` 0), which says whether the pre-filter ever changed a verdict.

Data sets: the deliberately aliased scenes of relato_lab/data/aliased.py (``--pairs`` each,
half 2-4 m apart and half 7-9 m, the source at any yaw; the exactly repeating ``corridor`` and
``hall`` and their unaliased twins) and, with ``--real``, the reference pairs of the real KITTI
data (each at yaw 0 and at a random yaw in +/-180 deg); with ``--street N``, N pairs of simulated
streets per sensor model (2-4 m and ~8 m apart, any yaw); with ``--building N``, N pairs of
the simulator's building (``relato synth --scene building``, where the simulator has it).
``--png``: the curve.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relato_core.ambiguity import AmbiguityTarget, ambiguity  # noqa: E402
from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.geometry import rot_z, transform_errors  # noqa: E402
from relato_core.registrar import Registrar  # noqa: E402
from relato_core.stages.verify import Verify  # noqa: E402
from relato_lab.scoring import RE_THRESHOLD_DEG, TE_THRESHOLD_M  # noqa: E402

THRESHOLDS = np.round(np.arange(0.3, 1.51, 0.05), 2)
SCENES = ('corridor', 'hall', 'corridor_jittered', 'hall_asymmetric')


def scene_pairs(kind: str, n: int):
    """``n`` pairs of one aliased scene: ``(name, source, target, T_true)``."""
    from relato_lab.data.aliased import AliasedScene

    scene = AliasedScene(kind)
    for k in range(n):
        rng = np.random.default_rng([k, 38])
        far = k % 2 == 1
        src, tgt, T, _ = scene.pair(rng, (7.0, 9.0) if far else (2.0, 4.0))
        yield f'{kind} {"7-9" if far else "2-4"} m', src, tgt, T


def street_pairs(n: int, sensor: str):
    """``n`` pairs of simulated streets (``relato synth``'s scenes, one per 10 pairs), 2-4 m
    and ~8 m apart (3-5 and 10 frames at 0.8 m a frame), the source at any yaw."""
    from relato_lab.data.sensors import sensor_model
    from relato_lab.data.synth import SceneSimulator

    sim = None
    for k in range(n):
        if k % 10 == 0:
            sim = SceneSimulator(seed=k // 10, frames=60, sensor=sensor_model(sensor))
        rng = np.random.default_rng([k, 38])
        gap = int(rng.choice([3, 4, 5, 10]))
        i = int(rng.integers(0, len(sim) - gap))
        scan_i, scan_j, T = sim.pair(i, i + gap, float(rng.uniform(-180.0, 180.0)))
        band = '~8' if gap == 10 else '2-4'
        yield f'street {sensor} {band} m', scan_j[:, :3], scan_i[:, :3], T


def building_pairs(n: int, sensor: str, cache: Path):
    """``n`` pairs of the simulator's building (``relato synth --scene building``, a 2 Hz
    hand-held walk; relato_lab/data/sim_datasets.py), 2-4 m and ~8 m apart, the source turned
    by a random yaw."""
    from relato_lab.data.sim_datasets import sim_pairs

    rng = np.random.default_rng(38)
    for _, seq, i, j, T, band, _alias in sim_pairs([f'sim-building-{sensor}'], cache, n, 0):
        R = rot_z(np.deg2rad(rng.uniform(-180.0, 180.0)))
        src = seq.scan(j)[:, :3].astype(np.float64) @ R[:3, :3].T
        yield f'building {sensor} {band}', src, seq.scan(i)[:, :3], T @ R.T


def real_pairs(name: str, pairs_file: Path, scan, every: int = 1) -> object:
    """Every ``every``-th reference pair of a real drive, at yaw 0 and a random yaw."""
    rng = np.random.default_rng(38)
    for line in pairs_file.read_text().splitlines()[::every]:
        parts = line.split('#')[0].split()
        if len(parts) < 14:
            continue
        i, j = int(parts[0]), int(parts[1])
        T = np.eye(4)
        T[:3, :4] = np.array(parts[2:14], float).reshape(3, 4)
        for yaw in (0.0, rng.uniform(-180.0, 180.0)):
            R = rot_z(np.deg2rad(yaw))
            src = scan(j)[:, :3].astype(np.float64) @ R[:3, :3].T
            yield f'{name} {"yaw 0" if yaw == 0.0 else "any yaw"}', src, scan(i), T @ R.T


def kitti_scan(folder: Path):
    files = sorted((folder / 'velodyne').glob('*.bin'))
    by_index = {int(f.stem): f for f in files}

    def scan(k: int) -> np.ndarray:
        return np.fromfile(by_index[k], np.float32).reshape(-1, 4)

    return scan


def measure(reg: Registrar, name: str, src, tgt, T) -> dict:
    t0 = time.perf_counter()
    res = reg.register(src, tgt)
    total = (time.perf_counter() - t0) * 1e3
    re, te = transform_errors(res.transform, T)
    s, t = reg.prepare(src), reg.prepare(tgt)
    verify: Verify = reg.verify
    t0 = time.perf_counter()
    rivals = [(f'h{k}', H) for k, (H, _f, _r) in enumerate(res.hypotheses[1:])]
    target = AmbiguityTarget(t.points, t.gicp.normals()[:, :3], t.gicp, t.tree)
    found = ambiguity(s.points, target, res.transform, verify.aliases, rivals)
    check = (time.perf_counter() - t0) * 1e3
    every = dataclasses.replace(verify.aliases, plan_keep=0.0)  # no peak left out
    full = ambiguity(s.points, target, res.transform, every, rivals)
    return {
        'set': name,
        'right': bool(re < RE_THRESHOLD_DEG and te < TE_THRESHOLD_M),
        'passed': bool(res.success),  # by every other check
        'ratio': found.ratio,
        'ratio_full': full.ratio,
        'alias': found.message(),
        're': float(re),
        'te': float(te),
        'message': res.message,
        'ms_total': total,
        'ms_check': check,
    }


def curve(rows: list[dict]) -> dict[str, list[tuple[float, int, int, int, int]]]:
    """Per data set: ``(threshold, right refused by the check, wrong accepted, right
    accepted, pairs)`` for each threshold."""
    out: dict[str, list] = {}
    for name in sorted({r['set'] for r in rows}) + ['all']:
        sub = [r for r in rows if name == 'all' or r['set'] == name]
        line = []
        for t in THRESHOLDS:
            acc = [r for r in sub if r['passed'] and r['ratio'] < t]
            refused_right = sum(r['passed'] and r['right'] and r['ratio'] >= t for r in sub)
            wrong = sum(not r['right'] for r in acc)
            line.append((float(t), refused_right, wrong, len(acc) - wrong, len(sub)))
        out[name] = line
    return out


def report(rows: list[dict], default: float) -> None:
    table = curve(rows)
    print(f'\n{"data set":28s} pairs right passed | at {default}: refused-right wrong-ok right-ok')
    for name, line in table.items():
        sub = [r for r in rows if name == 'all' or r['set'] == name]
        at = next(x for x in line if abs(x[0] - default) < 1e-9)
        print(
            f'{name:28s} {len(sub):5d} {sum(r["right"] for r in sub):5d} '
            f'{sum(r["passed"] for r in sub):6d} | {at[1]:13d} {at[2]:8d} {at[3]:8d}'
        )
    print('\nthreshold: right refused by the check / wrong accepted, all pairs')
    for t, refused, wrong, right_ok, n in table['all']:
        print(f'  {t:4.2f}: {refused:4d} / {wrong:4d}   (right accepted {right_ok} of {n})')
    changed = sum(
        (r['ratio'] >= default) != (r.get('ratio_full', r['ratio']) >= default) for r in rows
    )
    print(f'verdicts at {default} that the plan-view pre-filter changed: {changed}')
    ms = np.array([r['ms_check'] for r in rows])
    tot = np.array([r['ms_total'] for r in rows])
    print(
        f'\nthe check: median {np.median(ms):.1f} ms, p95 {np.percentile(ms, 95):.1f} ms; '
        f'{np.median(ms / tot) * 100:.1f} % of its registration (median)'
    )


def _group(name: str) -> str:
    head = name.split()[0]
    if head in SCENES:
        return 'aliased scenes (relato_lab/data/aliased.py)'
    if head == 'building':
        return "the simulator's building (hand-held, 2 Hz)"
    return 'streets: simulated and real KITTI'


def plot(rows: list[dict], path: Path, default: float) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    groups = sorted({_group(r['set']) for r in rows})
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 4.2), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        sub = [dict(r, set=group) for r in rows if _group(r['set']) == group]
        line = np.array(curve(sub)[group], float)
        right = sum(r['right'] for r in sub)
        ax.plot(line[:, 0], line[:, 2], 'r-', label='wrong accepted (confident-wrong)')
        ax.plot(line[:, 0], line[:, 1], 'b--', label=f'right refused by the check (of {right})')
        ax.plot(line[:, 0], line[:, 3], 'g:', label='right accepted')
        ax.axvline(default, color='k', lw=0.8, ls=':')
        ax.set_xlabel('verify.ambiguity_ratio')
        ax.set_ylabel('registrations')
        ax.set_title(f'{group}: {len(sub)} pairs', fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f'wrote {path}')


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--pairs', type=int, default=100, help='pairs per aliased scene')
    p.add_argument('--scenes', default=','.join(SCENES))
    p.add_argument('--real', action='store_true', help='also the real KITTI reference pairs')
    p.add_argument('--street', type=int, default=0, help='pairs of simulated streets per sensor')
    p.add_argument('--street-sensors', default='hdl64,vlp16')
    p.add_argument('--building', type=int, default=0, help="pairs of the simulator's building")
    p.add_argument('--building-sensor', default='os0-32')
    p.add_argument('--cache', default='/tmp/relato_sim_cache', help='simulated datasets')
    p.add_argument('--kitti', default=str(ROOT / '../shared/data/kitti_odometry_00/sequences/00'))
    p.add_argument('--drive22', default=str(ROOT / '../shared/data/kitti_raw_drive_22frames'))
    p.add_argument('--drive0005', default='/work/data/kitti_raw_0005')
    p.add_argument('--every', type=int, default=1, help="every N-th of drive 0005's pairs")
    p.add_argument('--no-kitti', action='store_true', help='only drive 0005 of the real data')
    p.add_argument('--png', default='')
    p.add_argument('--json', default='', help='write every registration here')
    p.add_argument('--load', default='', help='report --json files (a,b,...), register nothing')
    args = p.parse_args()
    default = RelatoConfig().verify.ambiguity_ratio
    if args.load:
        rows = [r for f in args.load.split(',') for r in json.loads(Path(f).read_text())]
    else:
        rows = run(args)
    report(rows, default)
    if args.png:
        plot(rows, Path(args.png), default)


def run(args) -> list[dict]:
    cfg = RelatoConfig().replace('verify', ambiguity_ratio=1e9)  # report, never refuse
    reg = Registrar(cfg)
    reg.warm_up(helper=False)
    sources = [scene_pairs(k, args.pairs) for k in args.scenes.split(',') if k]
    if args.building:
        sources.append(building_pairs(args.building, args.building_sensor, Path(args.cache)))
    if args.street:
        sources += [street_pairs(args.street, m) for m in args.street_sensors.split(',')]
    if args.real:
        kitti, d22 = Path(args.kitti), Path(args.drive22)
        if not args.no_kitti:
            sources.append(real_pairs('KITTI 00', kitti.parents[1] / 'reference_pairs_icp.txt',
                                      kitti_scan(kitti)))  # fmt: skip
            sources.append(real_pairs('drive 22 frames', d22 / 'reference_pairs_icp.txt',
                                      kitti_scan(d22)))  # fmt: skip
        d5 = Path(args.drive0005)
        if d5.is_dir():
            sources.append(real_pairs('drive 0005', d5 / 'reference_pairs_icp.txt',
                                      kitti_scan(d5 / 'sequences/00'), args.every))  # fmt: skip
    rows = []
    for source in sources:
        for name, src, tgt, T in source:
            reg.clear_cache()
            row = measure(reg, name, src, tgt, T)
            rows.append(row)
            flag = 'right' if row['right'] else 'WRONG'
            print(f'{name:24s} {flag} {row["re"]:6.1f} deg {row["te"]:5.2f} m passed='
                  f'{int(row["passed"])} ratio {row["ratio"]:.2f}  {row["message"][:60]}',
                  flush=True)  # fmt: skip
            if args.json:
                Path(args.json).write_text(json.dumps(rows))
    return rows


if __name__ == '__main__':
    main()

"""Calibrates the published 6x6 covariance against ground truth: NEES per data set and rate.

Usage (prints the tables and the factor; ``--json`` also writes them)::

    OMP_NUM_THREADS=1 python tools/calibrate_covariance.py [--data ../shared/data]
        [--synth-frames 41] [--synth-seeds 0 1] [--coarse network] [--json out.json]

For every pair it registers the source onto the target with the node's pipeline (the config
defaults, ``verify.covariance_scale`` set to 1: the raw ``s^2 H^-1``), and for the trusted
answers (``success``) computes the normalised estimation error squared
``NEES = e^T C^-1 e`` with ``e = log(T_true^-1 T_est)`` (``x, y, z, roll, pitch, yaw``, the
source-frame perturbation the covariance is for). A consistent 6-DOF estimate has mean NEES 6
and 95 % of its NEES inside the chi-square(6) band [1.24, 14.45].

Pairs: the dense-ICP reference pairs of real KITTI (``kitti_odometry_00``, steps 1/5/10 =
10/2/1 Hz; ``kitti_raw_drive_22frames``; good to a few cm, so their NEES also holds the
references' own error) and a simulated drive (``relato synth``'s ``SceneSimulator``, exact
ground truth) at steps 1/2/5/10 = 10/5/2/1 Hz.

The factor: for each rate of the simulated drives (exact truth) ``median(NEES_raw) /
median(chi2(6))`` (the median, so that a few answers far in the tail do not set it); the
largest of them is ``covariance_scale``, so that no measured rate stays over-confident (the
danger for a filter that fuses it); the others become somewhat under-confident. That is what
``verify.covariance_scale`` ships with. The tables then show the NEES of the calibrated
covariance (raw NEES / factor) per data set and rate. The KITTI reference pairs are not
consistent with each other at this level (chains of five step-1 pairs against the step-5 pair:
5-25 mm, ~0.1 deg): their NEES bounds the error from above, it does not calibrate.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.geometry.se3 import se3_log
from relato_lab.consistency import CHI2_6_BAND, CHI2_6_MEDIAN, nees

RATES = {1: '10 Hz', 2: '5 Hz', 5: '2 Hz', 10: '1 Hz'}


def kitti_pairs(data: Path) -> Iterator[tuple[str, int, np.ndarray, np.ndarray, np.ndarray]]:
    """``(set, step, source, target, T_target_source)`` of the real reference pairs."""
    from relato_lab.data.kitti import KittiSequence

    for name, folder in (
        ('kitti 00', data / 'kitti_odometry_00' / 'sequences' / '00'),
        ('kitti raw', data / 'kitti_raw_drive_22frames'),
    ):
        if not folder.is_dir():
            print(f'(no {folder}: {name} skipped)')
            continue
        seq = KittiSequence(folder)
        for i, j, T_i_j, _, _ in seq.reference_pairs():
            yield name, j - i, seq.scan(j), seq.scan(i), T_i_j


def synth_pairs(
    frames: int, seeds: list[int]
) -> Iterator[tuple[str, int, np.ndarray, np.ndarray, np.ndarray]]:
    """``(set, step, source, target, T_target_source)`` along simulated drives."""
    from relato_lab.data.synth import SceneSimulator

    for seed in seeds:
        sim = SceneSimulator(seed=seed, trajectory='drive', frames=frames, hz=10.0)
        for step in RATES:
            for i in range(0, frames - step, max(step, 2)):
                yield 'synth', step, sim.scan(i + step), sim.scan(i), sim.relative(i, i + step)


def measure(pairs, cfg: RelatoConfig) -> list[dict]:
    """Registers every pair; one row per pair (``nees_raw`` is None for untrusted answers)."""
    from relato_core.geometry.metrics import transform_errors
    from relato_core.registrar import Registrar

    registrar = Registrar(cfg)
    rows = []
    for name, step, source, target, T_true in pairs:
        t0 = time.perf_counter()
        result = registrar.register(source[:, :3], target[:, :3])
        re, te = transform_errors(result.transform, T_true)
        rows.append({
            'set': name,
            'step': int(step),
            'success': bool(result.success),
            're_deg': float(re),
            'te_m': float(te),
            'nees_raw': nees(result.transform, T_true, result.covariance) if result.success
            else None,
            'sigma_t_m': float(np.sqrt(np.trace(result.covariance[:3, :3]))),
            'error': se3_log(np.linalg.inv(T_true) @ result.transform).tolist(),
            'covariance': np.asarray(result.covariance).tolist(),
            'seconds': time.perf_counter() - t0,
        })  # fmt: skip
        print(f'  {name:9s} step {step:2d}: success {result.success!s:5s} RE {re:.3f} deg '
              f'TE {te:.3f} m NEES(raw) {rows[-1]["nees_raw"]}', flush=True)  # fmt: skip
    return rows


def factors(rows: list[dict]) -> dict[int, float]:
    """Per step: ``median(NEES_raw) / median(chi2(6))`` over the trusted simulated pairs."""
    out = {}
    for step in RATES:
        raw = [r['nees_raw'] for r in rows if r['set'] == 'synth' and r['step'] == step
               and r['nees_raw'] is not None]  # fmt: skip
        if raw:
            out[step] = float(np.median(raw) / CHI2_6_MEDIAN)
    if not out:
        raise SystemExit('no trusted simulated pair: nothing to calibrate on')
    return out


def table(rows: list[dict], scale: float) -> list[dict]:
    """Per set and rate: pairs, trusted, mean / median NEES and the share inside the band."""
    out = []
    for name in dict.fromkeys(r['set'] for r in rows):
        for step in sorted({r['step'] for r in rows if r['set'] == name}):
            group = [r for r in rows if r['set'] == name and r['step'] == step]
            vals = np.array([r['nees_raw'] / scale for r in group if r['nees_raw'] is not None])
            inside = (vals >= CHI2_6_BAND[0]) & (vals <= CHI2_6_BAND[1])
            out.append({
                'set': name,
                'rate': RATES.get(step, f'step {step}'),
                'step': step,
                'pairs': len(group),
                'trusted': int(len(vals)),
                'mean_nees': float(vals.mean()) if len(vals) else None,
                'median_nees': float(np.median(vals)) if len(vals) else None,
                'share_in_band': float(inside.mean()) if len(vals) else None,
            })  # fmt: skip
    return out


def _fmt(x: float | None, spec: str) -> str:
    return '-' if x is None else format(x, spec)


def print_table(title: str, rows: list[dict]) -> None:
    print(f'\n{title}')
    print('| set | rate (step) | pairs | trusted | mean NEES | median NEES | in 95 % band |')
    print('|---|---|---|---|---|---|---|')
    for r in rows:
        print(f'| {r["set"]} | {r["rate"]} ({r["step"]}) | {r["pairs"]} | {r["trusted"]} | '
              f'{_fmt(r["mean_nees"], ".1f")} | {_fmt(r["median_nees"], ".1f")} | '
              f'{_fmt(r["share_in_band"], ".0%")} |')  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parents[1]
    parser.add_argument('--data', type=Path, default=root.parent / 'shared' / 'data')
    parser.add_argument('--synth-frames', type=int, default=41)
    parser.add_argument('--synth-seeds', type=int, nargs='+', default=[0, 1])
    parser.add_argument('--coarse', default=None, help='pipeline.coarse (default: the config)')
    parser.add_argument('--json', type=Path, default=None)
    args = parser.parse_args(argv)
    cfg = RelatoConfig().replace('verify', covariance_scale=1.0)
    if args.coarse:
        cfg = cfg.replace('pipeline', coarse=args.coarse)
    shipped = RelatoConfig().verify.covariance_scale
    print(f'pipeline.coarse={cfg.pipeline.coarse}; raw covariance (covariance_scale=1)')
    rows = measure(synth_pairs(args.synth_frames, args.synth_seeds), cfg)
    rows += measure(kitti_pairs(args.data), cfg)
    per_rate = factors(rows)
    k = max(per_rate.values())
    print_table('raw s^2 H^-1 (covariance_scale = 1)', table(rows, 1.0))
    print_table(f'calibrated (covariance_scale = {k:.1f}, derived here)', table(rows, k))
    if abs(shipped - k) > 1e-9:
        print_table(f'as shipped (verify.covariance_scale = {shipped:g})', table(rows, shipped))
    print('\nper rate, median NEES_raw / median chi2(6) on the simulated drives: ' + ', '.join(
        f'{RATES[s]} {f:.2f}' for s, f in per_rate.items()))  # fmt: skip
    print(f'covariance_scale = {k:.2f} (the largest); shipped: {shipped:g}')
    if args.json:
        args.json.write_text(json.dumps({'factor': k, 'per_rate': per_rate, 'rows': rows}))


if __name__ == '__main__':
    main()

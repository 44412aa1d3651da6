"""Benchmark (not a test): the shipped network and the pipeline per simulated sensor model, at
any yaw, 2-4 m and ~8 m apart (a table per sensor model).

Usage:
    OMP_NUM_THREADS=1 python tools/bench_sensors.py [--pairs 4] [--seed 24]
        [--sensors hdl64,hdl32,vlp16,os0-32,os1-64,os1-128,os2-128] [--yaws 0,90,180,-90]
        [--png docs/sensors_eval.png] [--json out.json] [--verbose]
        [--param verify.sparse_ring_spacing=0 ...]

Per sensor model (``relato_lab/data/sensors.py``), one simulated street (``drive``, 8 m/s,
scans every 0.4 m, no rolling acquisition: exact relative poses, the same scene seed for every
sensor) and ``--pairs`` pairs per distance band at different places along it: ``near`` (the
frame whose distance is closest to 2 .. 4 m, spread over the band) and ``far`` (closest to
8 m). Each pair's source is turned about z by every ``--yaws`` level (the points rotated, the
truth ``T_gt @ inv(Rz)``, as ``relato_lab/benchmark.py`` does) and registered by
``Registrar().register(source, target)`` (default config). Right: RE < 5 deg and TE < 0.6 m
(``relato_lab/scoring.py``).

Printed per sensor x band: the pipeline's success (right *and* accepted, %), its right answers
whatever the verdict (%), refusals and accepted wrong answers; the network alone
(``Registrar.network_estimate``: all its passes, before classical refinement): success per
yaw level and the minimum over levels; median RE/TE of both. ``--png``: pipeline success and
network-only minimum per sensor and band as a bar chart.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.geometry import rot_z, transform_errors  # noqa: E402
from relato_core.registrar import Registrar  # noqa: E402
from relato_lab.data.sensors import SENSORS  # noqa: E402
from relato_lab.data.synth import SceneSimulator  # noqa: E402
from relato_lab.scoring import RE_THRESHOLD_DEG, TE_THRESHOLD_M  # noqa: E402

__all__ = ['bench_sensor', 'format_table', 'main', 'pick_pairs', 'plot', 'summarise']

DEFAULT_SENSORS = ('hdl64', 'hdl32', 'vlp16', 'os0-32', 'os1-64', 'os1-128', 'os2-128')
DEFAULT_YAWS = (0.0, 90.0, 180.0, -90.0)
BANDS = {'near': (2.0, 4.0), 'far': (8.0, 8.0)}  # m; targets spread over [lo, hi]
HZ, SPEED = 20.0, 8.0  # a frame every 0.4 m
SPACING = 30  # frames between the targets of consecutive pairs (12 m)


def _right(re: float, te: float) -> bool:
    return bool(re < RE_THRESHOLD_DEG and te < TE_THRESHOLD_M)


def pick_pairs(positions: np.ndarray, pairs: int, start: int = 4) -> list[tuple[str, int, int]]:
    """``(band, i, j)`` frame pairs: per band ``pairs`` targets ``i`` ``SPACING`` frames apart
    (the bands interleaved along the street), ``j > i`` the frame at least the band's lower
    edge from ``i`` whose distance is closest to the wanted one (spread over the band).

    Args:
        positions: ``(F, 3)`` sensor positions of the trajectory's frames.
        pairs: pairs per band.
        start: the first target frame.
    """
    out = []
    k = 0
    for n in range(pairs):
        for band, (lo, hi) in BANDS.items():
            want = lo if pairs == 1 else lo + (hi - lo) * n / (pairs - 1)
            i = start + SPACING * k
            k += 1
            dist = np.linalg.norm(positions[i + 1 :] - positions[i], axis=1)
            gap = np.where(dist >= lo, np.abs(dist - want), np.inf)  # never below the band
            j = i + 1 + int(np.argmin(gap))
            out.append((band, i, j))
    return out


def frames_needed(pairs: int, start: int = 4) -> int:
    """Trajectory frames that ``pick_pairs`` needs (the last target plus ~16 m)."""
    return start + SPACING * 2 * pairs + 40


def bench_sensor(
    reg: Registrar, name: str, pairs: int, seed: int, yaws: tuple[float, ...]
) -> list[dict[str, Any]]:
    """One row per (pair, yaw): ``sensor, band, i, j, dist, yaw, re, te, right, accepted,
    message, net_re, net_te, net_right, ms``."""
    sim = SceneSimulator(
        seed=seed,
        trajectory='drive',
        frames=frames_needed(pairs),
        hz=HZ,
        speed=SPEED,
        sensor=SENSORS[name],
        rolling=False,
    )
    rows = []
    for band, i, j in pick_pairs(sim.poses[:, :3, 3], pairs):
        target, raw, T_ij = sim.scan(i), sim.scan(j), sim.relative(i, j)
        for yaw in yaws:
            Rz = rot_z(math.radians(yaw))
            source = raw.copy()
            source[:, :3] = raw[:, :3] @ Rz[:3, :3].T.astype(raw.dtype)
            gt = T_ij @ np.linalg.inv(Rz)
            t0 = time.perf_counter()
            res = reg.register(source, target)
            ms = (time.perf_counter() - t0) * 1e3
            re, te = (float(v) for v in transform_errors(res.transform, gt))
            net = reg.network_estimate(source, target)  # all its passes, outside the timing
            if net is not None:
                net_re, net_te = (float(v) for v in transform_errors(net.refined, gt))
            else:
                net_re, net_te = math.inf, math.inf
            rows.append(
                {
                    'sensor': name,
                    'band': band,
                    'i': i,
                    'j': j,
                    'dist': float(np.linalg.norm(T_ij[:3, 3])),
                    'yaw': float(yaw),
                    're': re,
                    'te': te,
                    'right': _right(re, te),
                    'accepted': bool(res.success),
                    'message': res.message,
                    'net_re': net_re,
                    'net_te': net_te,
                    'net_right': _right(net_re, net_te),
                    'ms': ms,
                    'points': (len(raw), len(target)),
                }
            )
    return rows


def summarise(rows: list[dict[str, Any]], yaws: tuple[float, ...]) -> list[dict[str, Any]]:
    """Per (sensor, band): pairs, distances, pipeline and network-only rates and medians."""
    out = []
    keys = list(dict.fromkeys((r['sensor'], r['band']) for r in rows))
    for sensor, band in keys:
        sel = [r for r in rows if r['sensor'] == sensor and r['band'] == band]
        net_by_yaw = {
            y: 100 * float(np.mean([r['net_right'] for r in sel if r['yaw'] == y])) for y in yaws
        }
        pipe_by_yaw = {
            y: 100 * float(np.mean([r['right'] and r['accepted'] for r in sel if r['yaw'] == y]))
            for y in yaws
        }
        out.append(
            {
                'sensor': sensor,
                'band': band,
                'regs': len(sel),
                'dist': (min(r['dist'] for r in sel), max(r['dist'] for r in sel)),
                'pipe_ok': 100 * float(np.mean([r['right'] and r['accepted'] for r in sel])),
                'pipe_min': min(pipe_by_yaw.values()),
                'pipe_right': 100 * float(np.mean([r['right'] for r in sel])),
                'refused': sum(not r['accepted'] for r in sel),
                'false_refusals': sum(r['right'] and not r['accepted'] for r in sel),
                'wrong': sum(r['accepted'] and not r['right'] for r in sel),
                'pipe_re': float(np.median([r['re'] for r in sel])),
                'pipe_te': float(np.median([r['te'] for r in sel])),
                'net_by_yaw': net_by_yaw,
                'net_min': min(net_by_yaw.values()),
                'net_re': float(np.median([r['net_re'] for r in sel])),
                'net_te': float(np.median([r['net_te'] for r in sel])),
                'ms': float(np.median([r['ms'] for r in sel])),
            }
        )
    return out


def format_table(summary: list[dict[str, Any]], yaws: tuple[float, ...]) -> str:
    """The summary as a markdown table."""
    yaw_cols = ' | '.join(f'net {y:+.0f}°' for y in yaws)
    head = (
        '| sensor | band | regs | dist (m) | pipeline ok % (min/yaw) | right % | refused '
        f'(right) | wrong | pipe med RE°/TE m | {yaw_cols} | net min % | net med RE°/TE m '
        '| ms |'
    )
    sep = '|' + '---|' * (head.count('|') - 1)
    lines = [head, sep]
    for s in summary:
        yaw_vals = ' | '.join(f'{s["net_by_yaw"][y]:.0f}' for y in yaws)
        lines.append(
            f'| {s["sensor"]} | {s["band"]} | {s["regs"]} | {s["dist"][0]:.1f}–{s["dist"][1]:.1f}'
            f' | {s["pipe_ok"]:.0f} ({s["pipe_min"]:.0f}) | {s["pipe_right"]:.0f}'
            f' | {s["refused"]} ({s["false_refusals"]}) | {s["wrong"]}'
            f' | {s["pipe_re"]:.2f} / {s["pipe_te"]:.3f} | {yaw_vals} | {s["net_min"]:.0f}'
            f' | {s["net_re"]:.2f} / {s["net_te"]:.3f} | {s["ms"]:.0f} |'
        )
    return '\n'.join(lines)


def plot(summary: list[dict[str, Any]], path: Path, title: str) -> None:
    """Bars per sensor: pipeline success and network-only minimum over yaws, per band."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    sensors = list(dict.fromkeys(s['sensor'] for s in summary))
    x = np.arange(len(sensors))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    series = [
        ('near', 'pipe_ok', 'pipeline, 2–4 m', '#1f77b4'),
        ('far', 'pipe_ok', 'pipeline, ~8 m', '#aec7e8'),
        ('near', 'net_min', 'network only (min over yaws), 2–4 m', '#d62728'),
        ('far', 'net_min', 'network only (min over yaws), ~8 m', '#ff9896'),
    ]
    width = 0.2
    for k, (band, key, label, color) in enumerate(series):
        vals = []
        for name in sensors:
            hit = [s[key] for s in summary if s['sensor'] == name and s['band'] == band]
            vals.append(hit[0] if hit else np.nan)
        ax.bar(x + (k - 1.5) * width, vals, width, label=label, color=color)
    ax.axhline(95, color='k', lw=0.6, ls='--')
    ax.set_xticks(x, sensors)
    ax.set_ylim(0, 105)
    ax.set_ylabel('success % (RE < 5°, TE < 0.6 m)')
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc='lower left', ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or '').split('\n')[0])
    ap.add_argument('--pairs', type=int, default=4, help='pairs per band and sensor')
    ap.add_argument('--sensors', default=','.join(DEFAULT_SENSORS))
    ap.add_argument('--yaws', default=','.join(f'{y:g}' for y in DEFAULT_YAWS))
    ap.add_argument('--seed', type=int, default=24, help='scene seed (the same for every sensor)')
    ap.add_argument('--png', type=Path, default=None)
    ap.add_argument('--json', type=Path, default=None, help='every registration, as JSON')
    ap.add_argument('--verbose', action='store_true')
    ap.add_argument('--weights', default='default', help="network weights: 'default' or a .pt")
    ap.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='SECTION.FIELD=VALUE',
        help='a config override, e.g. verify.sparse_ring_spacing=0 (repeatable; YAML values)',
    )
    args = ap.parse_args(argv)
    yaws = tuple(float(y) for y in args.yaws.split(',') if y)
    names = [n for n in args.sensors.split(',') if n]
    unknown = [n for n in names if n not in SENSORS]
    if unknown:
        ap.error(f'unknown sensors {unknown}; choose from {sorted(SENSORS)}')
    cfg = RelatoConfig().replace('model', weights=args.weights)
    for item in args.param:
        key, sep, value = item.partition('=')
        section, dot, name = key.partition('.')
        if not (sep and dot and section and name):
            ap.error(f'--param {item!r}: write SECTION.FIELD=VALUE')
        cfg = cfg.replace(section, **{name: yaml.safe_load(value)})
    reg = Registrar(cfg)
    reg.warm_up(helper=False)
    rows: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        got = bench_sensor(reg, name, args.pairs, args.seed, yaws)
        rows += got
        ok = sum(r['right'] and r['accepted'] for r in got)
        net = sum(r['net_right'] for r in got)
        print(
            f'{name:8s} {len(got)} registrations: pipeline {ok}, network-only {net} '
            f'[{time.perf_counter() - t0:.0f} s]',
            flush=True,
        )
        if args.verbose:
            for r in got:
                print(
                    f'    {r["band"]:4s} {r["i"]:3d}-{r["j"]:3d} {r["dist"]:4.1f} m '
                    f'yaw {r["yaw"]:+4.0f} pipe RE {r["re"]:6.2f} TE {r["te"]:6.3f} '
                    f'acc {r["accepted"]!s:5} | net RE {r["net_re"]:6.2f} TE {r["net_te"]:6.3f}'
                    f' | {r["message"]}'
                )
    summary = summarise(rows, yaws)
    print(f'\n{len(rows)} registrations in {time.perf_counter() - t_all:.0f} s\n')
    print(format_table(summary, yaws))
    if args.json:
        args.json.write_text(json.dumps({'rows': rows, 'summary': summary}, indent=1))
    if args.png and summary:
        yaw_txt = '/'.join(f'{y:g}' for y in yaws)
        plot(
            summary,
            args.png,
            f'shipped network, simulated sensors (no rolling), {args.pairs} pairs/band x yaw '
            f'{yaw_txt} deg; dashed: 95 %',
        )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

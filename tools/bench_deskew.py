"""Deskew benchmark: relato and KISS-ICP, deskew on and off, on simulated rolling drives.

Simulated sequences (``SceneSimulator(..., rolling=True)``: every column at its own time, exact
truth at any time): VLP-16 and HDL-64E, 10 Hz, 15 m/s, ``drive`` (30 scans) and ``turns``
(80 scans: its first turn comes after 40-90 m), seeds 0 and 1.
Per run: ATE (RMS position error, no alignment, origin at the first pose), per-scan TE
mean/median against the exact increments, and how many scans got odometry.

Time conventions (each scored against the truth at the time its poses are of):

* relato: the scan's stamp (its first column); times ``0 .. period`` s after it; poses at the
  stamps (REP 105).
* KISS-ICP 1.3 (``Preprocessor``, C++): the timestamps are normalised to ``[0, 1]`` by their
  own min/max and every point is moved by ``exp((s - 1) log(last_delta))``: the scan is
  deskewed to its **last** point's time, and ``last_pose`` is the sensor's pose there. It is
  given the per-point times as they are (seconds after the stamp: the normalisation makes the
  unit irrelevant) and scored against the truth at ``stamp + max(times)``. Without deskewing
  its poses are scored at the stamps.

Usage:
    python tools/bench_deskew.py [--frames 30] [--only vlp16-drive-1] [--no-kiss]
        [--cache /tmp/bench_deskew] [--plot /tmp/deskew_odometry.png]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from relato_core.config import DeskewConfig, RelatoConfig
from relato_core.geometry import transform_errors
from relato_core.odometry import TrackingOdometry, global_config
from relato_core.registrar import Registrar
from relato_lab.data.sensors import SENSORS
from relato_lab.data.synth import SceneSimulator

SENSOR_NAMES = ('vlp16', 'hdl64')
TRAJECTORIES = ('drive', 'turns')
SEEDS = (0, 1)
HZ = 10.0
SPEED = 15.0


def sequence(sensor: str, trajectory: str, seed: int, frames: int, cache: Path | None):
    """Scans, times, truth at the stamps and truth at each scan's last point, (cached)."""
    path = None if cache is None else cache / f'{sensor}-{trajectory}-{seed}-{frames}.npz'
    if path is not None and path.exists():
        z = np.load(path, allow_pickle=True)
        return list(z['scans']), list(z['times']), z['gt'], z['gt_end']
    sim = SceneSimulator(seed, trajectory, frames, HZ, SPEED, sensor=SENSORS[sensor],
                         rolling=True)  # fmt: skip
    scans, times = zip(*(sim.scan_with_times(k) for k in range(frames)), strict=True)
    ends = np.array([k / HZ + float(t.max()) for k, t in enumerate(times)])
    gt = np.linalg.inv(sim.poses[0]) @ sim.poses
    pe = sim.poses_at(ends)
    gt_end = np.linalg.inv(pe[0]) @ pe
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        obj = np.empty(frames, object)
        obj2 = np.empty(frames, object)
        obj[:], obj2[:] = list(scans), list(times)
        np.savez(path, scans=obj, times=obj2, gt=gt, gt_end=gt_end)
    return list(scans), list(times), gt, gt_end


def ate(est: np.ndarray, gt: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


def per_scan_te(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    a = np.linalg.inv(est[:-1]) @ est[1:]
    b = np.linalg.inv(gt[:-1]) @ gt[1:]
    return np.asarray(transform_errors(a, b)[1])


def run_relato(scans, times, enabled: bool, registrar) -> tuple[np.ndarray, int]:
    cfg = RelatoConfig()
    odo = TrackingOdometry(registrar, cfg.node, config=cfg.tracking,
                           deskew=DeskewConfig(enabled=enabled))  # fmt: skip
    poses, ok = [], 0
    for k, (pts, t) in enumerate(zip(scans, times, strict=True)):
        u = odo.process(pts, int(round(k / HZ * 1e9)), 'velodyne', t)
        ok += u.status.value == 'ok'
        poses.append(u.pose)
    odo.close()
    return np.stack(poses), ok


def run_kiss(scans, times, deskew: bool) -> tuple[np.ndarray, int]:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    kc = KISSConfig()
    kc.data.deskew = deskew
    kc.data.max_range = 100.0
    kc.mapping.voxel_size = kc.data.max_range / 100.0
    kc.registration.max_num_threads = 1
    kiss = KissICP(kc)
    poses = []
    for pts, t in zip(scans, times, strict=True):
        stamps = np.asarray(t, np.float64) if deskew else np.array([], np.float64)
        kiss.register_frame(np.ascontiguousarray(pts[:, :3], np.float64), stamps)
        poses.append(kiss.last_pose.copy())
    return np.stack(poses), len(scans) - 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--frames', type=int, default=30, help='scans of the drive sequences')
    ap.add_argument(
        '--turns-frames',
        type=int,
        default=80,
        help="scans of 'turns' (its first turn comes after 40-90 m)",
    )
    ap.add_argument('--only', nargs='*', default=None, help='e.g. vlp16-drive-1')
    ap.add_argument('--no-kiss', action='store_true')
    ap.add_argument('--cache', type=Path, default=Path('/tmp/bench_deskew'))
    ap.add_argument('--plot', type=Path, default=None)
    ap.add_argument('--per-scan', action='store_true', help='print per-scan TE (mm)')
    args = ap.parse_args()
    registrar = Registrar(global_config(RelatoConfig()))
    rows, curves = [], {}
    for sensor in SENSOR_NAMES:
        for traj in TRAJECTORIES:
            for seed in SEEDS:
                name = f'{sensor}-{traj}-{seed}'
                if args.only and name not in args.only:
                    continue
                frames = args.frames if traj == 'drive' else args.turns_frames
                scans, times, gt, gt_end = sequence(sensor, traj, seed, frames, args.cache)
                yaw = np.degrees(np.arctan2(gt[-1, 1, 0], gt[-1, 0, 0]))
                runs = [('relato', on) for on in (False, True)]
                if not args.no_kiss:
                    runs += [('kiss-icp', on) for on in (False, True)]
                for method, on in runs:
                    t0 = time.process_time()
                    if method == 'relato':
                        est, ok = run_relato(scans, times, on, registrar)
                        truth = gt
                    else:
                        est, ok = run_kiss(scans, times, on)
                        truth = gt_end if on else gt
                    te = per_scan_te(est, truth)
                    row = dict(seq=name, yaw=yaw, method=method, deskew=on, ate=ate(est, truth),
                               te_mean=1e3 * te.mean(), te_median=1e3 * np.median(te), ok=ok,
                               n=len(scans) - 1, cpu=time.process_time() - t0)  # fmt: skip
                    rows.append(row)
                    curves[(name, method, on)] = te
                    state = 'on ' if on else 'off'
                    print(f'{name:16s} ({yaw:+5.0f} deg) {method:8s} deskew {state}'
                          f' ATE {row["ate"]:.4f} m  TE mean/median {row["te_mean"]:6.1f} / '
                          f'{row["te_median"]:5.1f} mm  odometry {ok}/{row["n"]}  '
                          f'cpu {row["cpu"]:.1f} s', flush=True)  # fmt: skip
                    if args.per_scan:
                        print('   per-scan TE mm:', ' '.join(f'{1e3 * v:.0f}' for v in te))
    print('\n| sequence | relato off | relato on | KISS-ICP off | KISS-ICP on | on / KISS on |')
    print('|---|---|---|---|---|---|')
    for name in dict.fromkeys(r['seq'] for r in rows):
        got = {(r['method'], r['deskew']): r for r in rows if r['seq'] == name}

        def cell(key, got=got):
            r = got.get(key)
            if r is None:
                return '-'
            te = f'{r["te_mean"]:.1f}/{r["te_median"]:.1f} mm'
            return f'{r["ate"]:.3f} m ({te}, {r["ok"]}/{r["n"]})'

        ratio = '-'
        if ('relato', True) in got and ('kiss-icp', True) in got:
            ratio = f'{got["relato", True]["ate"] / got["kiss-icp", True]["ate"]:.2f}'
        yaw = got[next(iter(got))]['yaw']
        print(
            f'| {name} ({yaw:+.0f} deg) | {cell(("relato", False))} | {cell(("relato", True))} '
            f'| {cell(("kiss-icp", False))} | {cell(("kiss-icp", True))} | {ratio} |'
        )
    if args.plot is not None:
        plot(curves, args.plot)


def plot(curves: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(k[0] for k in curves))
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.2 * len(names)), sharex=True,
                             squeeze=False)  # fmt: skip
    style = {('relato', True): ('C0', '-'), ('relato', False): ('C0', ':'),
             ('kiss-icp', True): ('C3', '-'), ('kiss-icp', False): ('C3', ':')}  # fmt: skip
    for ax, name in zip(axes[:, 0], names, strict=True):
        for (n, method, on), te in curves.items():
            if n != name:
                continue
            c, ls = style[method, on]
            ax.semilogy(np.arange(1, len(te) + 1), np.maximum(1e3 * te, 0.05), color=c, ls=ls,
                        label=f'{method} deskew {"on" if on else "off"}')  # fmt: skip
        ax.set_ylabel('TE (mm)')
        ax.set_title(name, fontsize=9)
    axes[0, 0].legend(fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel('scan')
    fig.suptitle('per-scan translation error, simulated rolling scans, 10 Hz, 15 m/s')
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    print(f'wrote {out}')


if __name__ == '__main__':
    main()

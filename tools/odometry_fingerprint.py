"""A deterministic fingerprint of the odometry, to show a refactor changed nothing.

``TrackingOdometry`` over simulated rolling VLP-16 drives (``SceneSimulator``, 10 Hz, 15 m/s;
one thread everywhere), in cases that take every deskew path: tracking with the sweep
correction, thinning (``deskew.max_points``), azimuth times, deskew off, bad times (a wrong
unit, a wrong length), the global path on every scan (refinement from the prediction, no
RANSAC), and a drive that spins 8 deg per scan (its global path likewise). Per case it stores
every pose, status, path, ``last_deskew.reason`` and the counters.

The FPFH global stage (RANSAC) is not deterministic run to run (0.02 m between two runs of the
same code), so no case registers with it: the drives never leave tracking, and the cases that
take the global path (``drive_global``, ``spin``) refine from the prediction instead.

Usage:
    python tools/odometry_fingerprint.py write OUT.npz [--frames 16]
    python tools/odometry_fingerprint.py compare A.npz B.npz [--atol 1e-6]

Run ``write`` with the code before (e.g. ``git archive`` of the base commit on PYTHONPATH) and
after, then ``compare``: exit status 0 when every pose agrees to ``atol`` and all else is equal.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

import numpy as np


def _cases(frames: int) -> dict[str, dict[str, Any]]:
    from relato_core.config import DeskewConfig, TrackingConfig

    def bad(k: int, t: np.ndarray) -> np.ndarray:
        return t * 1e9 if k % 4 == 2 else (t[:-1] if k % 4 == 3 else t)

    return {
        'drive': {'deskew': DeskewConfig()},
        'drive_thin': {'deskew': DeskewConfig(max_points=6000)},
        'drive_azimuth': {'deskew': DeskewConfig(source='azimuth'), 'no_times': True},
        'drive_off': {'deskew': DeskewConfig(enabled=False)},
        'drive_bad_times': {'deskew': DeskewConfig(), 'bad': bad},
        'drive_global': {
            'deskew': DeskewConfig(),
            'tracking': TrackingConfig(enabled=False),
            'local': True,
        },  # fmt: skip
        'spin': {'deskew': DeskewConfig(), 'spin': True, 'local': True},
    }


def write(path: str, frames: int) -> None:
    from relato_core.config import RelatoConfig
    from relato_core.odometry import TrackingOdometry, global_config
    from relato_core.registrar import Registrar
    from relato_lab.data.sensors import sensor_model
    from relato_lab.data.synth import SceneSimulator

    def drive(seed: int, kind: str, yaw: float) -> list[tuple[np.ndarray, np.ndarray]]:
        sensor = sensor_model('vlp16', threads=1)
        sim = SceneSimulator(seed, kind, frames, 10.0, 15.0, yaw, sensor, rolling=True)
        return [sim.scan_with_times(k) for k in range(frames)]

    cfg = RelatoConfig().replace('pipeline', coarse='fpfh', threads=1)
    local = RelatoConfig().replace('pipeline', coarse='none', fallback='none', threads=1)
    registrars = {False: Registrar(global_config(cfg)), True: Registrar(global_config(local))}
    scans = {False: drive(1, 'drive', 0.0), True: drive(0, 'turns', 8.0)}
    out: dict[str, np.ndarray] = {}
    for name, case in _cases(frames).items():
        reg = registrars[case.get('local', False)]
        odo = TrackingOdometry(reg, cfg.node, config=case.get('tracking', cfg.tracking),
                               deskew=case['deskew'])  # fmt: skip
        bad: Callable[[int, np.ndarray], np.ndarray] | None = case.get('bad')
        poses, status, reasons = [], [], []
        for k, (points, times) in enumerate(scans[case.get('spin', False)]):
            t = None if case.get('no_times') else (bad(k, times) if bad else times)
            update = odo.process(points, k * 100_000_000, 'velodyne', t)
            poses.append(update.pose)
            status.append(f'{update.status.value}:{getattr(update, "path", "")}')
            reasons.append(odo.last_deskew.reason)
        odo.close()
        out[f'{name}/poses'] = np.array(poses)
        out[f'{name}/status'] = np.array(status)
        out[f'{name}/reasons'] = np.array(reasons)
        out[f'{name}/counts'] = np.array([f'{k}={v}' for k, v in sorted(odo.counts.items())])
        print(name, dict(odo.counts), flush=True)
    np.savez(path, **out)


def compare(a_path: str, b_path: str, atol: float) -> int:
    a, b = np.load(a_path), np.load(b_path)
    if sorted(a.files) != sorted(b.files):
        print(f'different cases: {sorted(set(a.files) ^ set(b.files))}')
        return 1
    ok = True
    for key in sorted(a.files):
        if key.endswith('/poses'):
            diff = float(np.abs(a[key] - b[key]).max()) if a[key].shape == b[key].shape else np.inf
            good = diff <= atol
            print(f'{key:28s} max |dpose| {diff:.3g}')
        else:
            good = a[key].shape == b[key].shape and bool((a[key] == b[key]).all())
            print(f'{key:28s} {"same" if good else "DIFFERENT"}')
        ok &= good
    print('identical' if ok else 'DIFFERENT')
    return 0 if ok else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', required=True)
    w = sub.add_parser('write')
    w.add_argument('out')
    w.add_argument('--frames', type=int, default=16)
    c = sub.add_parser('compare')
    c.add_argument('a')
    c.add_argument('b')
    c.add_argument('--atol', type=float, default=1e-6)
    args = parser.parse_args()
    if args.command == 'write':
        write(args.out, args.frames)
        return 0
    return compare(args.a, args.b, args.atol)


if __name__ == '__main__':
    sys.exit(main())

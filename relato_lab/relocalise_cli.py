"""``relato relocalise MAP CLOUD``: where is this scan in a saved map (any yaw, no guess)?

Reads ``.bin`` (KITTI), ``.pcd``, ``.ply`` and ``.npy``. Prints the pose (map <- sensor) or why
it was refused; ``--json`` prints one JSON object (``success``, ``transform`` 4x4, ``message``,
``candidates``, ``ms``, ``fitness``, ``keyframe``, ``covariance``, ``timings``). Exit status 0:
placed, 1: refused, 2: bad input (a missing, corrupt or foreign map; an unreadable cloud).

Example:
    relato relocalise drive.npz 000042.bin --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from relato_core.config import load_config
from relato_core.errors import RelatoError
from relato_core.geometry import rot_z

__all__ = ['configure', 'run']


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the command's arguments."""
    parser.add_argument('map', type=Path, help='the map file (relato map build)')
    parser.add_argument('cloud', type=Path, help='the scan (.bin .pcd .ply .npy)')
    parser.add_argument('--config', type=Path, help="YAML config (default: the map's)")
    parser.add_argument('--yaw', type=float, default=0.0, help='turn the scan about z first (deg)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')


def run(args: argparse.Namespace) -> int:
    """Runs the command (see the module docstring for the exit status)."""
    from relato_core.localisation import Relocaliser, load_map
    from relato_lab.data.kitti import load_cloud

    try:
        data = load_map(args.map)
        cloud = load_cloud(args.cloud)
        config = load_config(args.config) if args.config else None
        if args.yaw:
            cloud = cloud.copy()
            R = rot_z(np.radians(args.yaw))[:3, :3].astype(cloud.dtype)
            cloud[:, :3] = cloud[:, :3] @ R.T
        result = Relocaliser(data, config).relocalise(cloud)
    except (RelatoError, OSError) as err:
        print(f'relato relocalise: error: {err}', file=sys.stderr)
        return 2
    out = result.to_json()
    if args.json:
        print(json.dumps(out))
    else:
        T = result.transform
        yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
        if result.success:
            print(f'placed at ({T[0, 3]:.2f}, {T[1, 3]:.2f}, {T[2, 3]:.2f}) m, yaw {yaw:.1f} deg '
                  f'(keyframe {result.keyframe}, fitness {result.fitness:.2f})')  # fmt: skip
        else:
            print(f'refused: {result.message}')
        print(f'{result.candidates} candidates registered in {out["ms"]:.0f} ms')
    return 0 if result.success else 1

"""``relato synth OUT --frames N --seed S``: write a simulated KITTI odometry sequence.

``--sensor`` picks the lidar (``relato_lab.data.sensors.SENSORS``: hdl64, the default, hdl32,
vlp16, os0-32, os0-64, os0-128, os1-64, os1-64-gen1, os1-128, os2-128). Rolling acquisition is
on (each column at its own time within the revolution, the sensor moving meanwhile; per-point
times in ``point_times/``); ``--no-rolling`` takes every scan at one instant, the simulator's
output before rolling acquisition existed (byte for byte, for the same options).

``--scene building`` walks a hand-held sensor through a two-storey building instead of driving
a street (``relato_lab.data.building``: corridors whose doors repeat exactly, a hall symmetric
under a half turn, stairs, glass, rooms, clutter and people; 1-1.5 m/s, yaw swings up to 90
deg/s, pitch and roll up to 15 deg) and writes ``building.json`` (the plan and its aliases).

Example:
    relato synth /tmp/sim --frames 100 --seed 3 --trajectory drive --hz 10
    relato synth /tmp/vlp --sensor vlp16 --frames 20 --trajectory turns --speed 15
    relato synth /tmp/sim --frames 50 --trajectory ../shared/data/kitti_odometry_00/poses/00.txt
    relato synth /tmp/indoor --scene building --sensor os0-32 --frames 200 --hz 2
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from relato_core.errors import DataError

__all__ = ['configure', 'run']


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``relato synth`` arguments to ``parser``."""
    parser.add_argument('out', type=Path, help='dataset root; writes OUT/sequences/NN/...')
    parser.add_argument('--frames', type=int, default=100, help='number of scans')
    parser.add_argument('--seed', type=int, default=0, help='scene, trajectory and noise seed')
    parser.add_argument(
        '--scene',
        default='street',
        choices=['street', 'building'],
        help='a street driven along (default) or a building walked through with a hand-held '
        'sensor',
    )
    parser.add_argument(
        '--trajectory',
        default=None,
        help="street: 'drive' (default), 'straight', 'turns', 'spin', 'drive-step', "
        "'turns-step' (steering steps: a stress case) or a KITTI pose file (poses/NN.txt); "
        "building: 'walk' (default)",
    )
    parser.add_argument('--hz', type=float, default=10.0, help='scan rate (scans per second)')
    parser.add_argument(
        '--yaw-per-scan', type=float, default=0.0, help='extra sensor yaw per scan (deg)'
    )
    parser.add_argument(
        '--speed', type=float, default=8.0, help='m/s of generated street trajectories'
    )
    parser.add_argument('--sequence', default='00', help='sequence folder name')
    parser.add_argument(
        '--sensor',
        default='hdl64',
        choices=sorted(_sensor_names()),
        help='lidar model (datasheet beams, columns, ranges, noise); default hdl64 (KITTI)',
    )
    parser.add_argument(
        '--azimuth-steps',
        type=int,
        default=None,
        help="columns per revolution (default: the sensor's, e.g. 2083 for hdl64, 1024 Ouster)",
    )
    parser.add_argument(
        '--no-rolling',
        dest='rolling',
        action='store_false',
        help='every scan at one instant (no motion within a scan, no per-point times)',
    )
    parser.add_argument('--quiet', action='store_true', help='no progress bar')


def _sensor_names() -> list[str]:
    from relato_lab.data.sensors import SENSORS

    return list(SENSORS)


def run(args: argparse.Namespace) -> int:
    """Simulate and write the sequence; prints where it went and the scan rate."""
    from relato_lab.data.synth import TRAJECTORIES, sensor_model, simulate_sequence

    trajectory = args.trajectory
    if args.scene == 'building':
        if trajectory not in (None, 'walk'):
            raise DataError(
                f"--trajectory: a building is walked through ('walk'), not {trajectory!r}"
            )
    elif (
        trajectory is not None
        and trajectory not in TRAJECTORIES
        and not Path(trajectory).is_file()
    ):
        raise DataError(f'--trajectory: {trajectory!r} is neither {TRAJECTORIES} nor a file')
    overrides = {} if args.azimuth_steps is None else {'azimuth_steps': args.azimuth_steps}
    sensor = sensor_model(args.sensor, **overrides)
    start = time.perf_counter()
    seq_dir = simulate_sequence(
        args.out,
        frames=args.frames,
        seed=args.seed,
        trajectory=trajectory,
        hz=args.hz,
        yaw_per_scan=args.yaw_per_scan,
        sequence=args.sequence,
        speed=args.speed,
        progress=not args.quiet,
        sensor=sensor,
        rolling=args.rolling,
        scene=args.scene,
    )
    elapsed = time.perf_counter() - start
    mode = 'rolling' if args.rolling else 'instantaneous'
    where = 'a building, hand-held' if args.scene == 'building' else 'a street'
    print(
        f'wrote {args.frames} scans ({sensor.name}, {mode}, {where}) to {seq_dir} in '
        f'{elapsed:.1f} s (scene build included)'
    )
    return 0

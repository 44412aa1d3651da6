"""``relato replay BAG``: the command (arguments, the run, the table, where the files are)."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from relato_core.errors import DataError, RelatoError
from relato_lab.replay.bag import STORAGES
from relato_lab.replay.map import DEFAULT_VOXEL_M

if TYPE_CHECKING:
    from relato_lab.replay.run import ReplayResult

__all__ = ['configure', 'run']


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato replay`` arguments."""
    parser.add_argument('bag', type=Path, help='input bag (relato kitti2bag)')
    parser.add_argument(
        '--out', type=Path, default=None, help='output folder (default BAG_replay)'
    )
    parser.add_argument('--overwrite', action='store_true', help='replace an existing output')
    parser.add_argument(
        '--rate',
        choices=('fast', 'recorded'),
        default='fast',
        help="fast: next scan once the node answered; recorded: the stamps' pace",
    )
    parser.add_argument('--speed', type=float, default=1.0, help='pace factor (recorded)')
    parser.add_argument('--timeout', type=float, default=30.0, help='per-scan wait (s, fast)')
    parser.add_argument('--startup-timeout', type=float, default=120.0, help='node start (s)')
    parser.add_argument('--topic', default=None, help="the bag's cloud topic (default: its only)")
    parser.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='SECTION.FIELD:=VALUE',
        help='node parameter, e.g. pipeline.coarse:=fpfh (repeatable)',
    )
    parser.add_argument('--params-file', type=Path, default=None, help='ROS params YAML')
    parser.add_argument('--compare-kiss', action='store_true', help='also score KISS-ICP')
    parser.add_argument(
        '--storage',
        choices=STORAGES,
        default='sqlite3',
        help='output bag format; mcap also records the clouds (Foxglove opens it as is)',
    )
    parser.add_argument(
        '--map-voxel', type=float, default=DEFAULT_VOXEL_M, help='voxel of map.ply/png (m)'
    )
    parser.add_argument('--no-progress', action='store_true')


def print_outputs(result: ReplayResult) -> None:
    if result.map is not None:
        m = result.map
        print(f'replay: map of {m.num_scans} scans, {m.num_points} points ({m.voxel_m:g} m '
              f'voxels): {m.ply}, {m.png}')  # fmt: skip
    else:
        print(f'replay: {result.map_error}')
    for mcap in sorted(result.out_bag.glob('*.mcap')):
        print(f'replay: MCAP for Foxglove (clouds, /tf, /odom, ground truth): {mcap}')


def check_bag(bag: Path) -> None:
    """What is missing for ``bag`` to be a ROS 2 bag, said before the node starts.

    Raises:
        DataError: no such path, or a folder without ``metadata.yaml``.
    """
    if not bag.exists():
        raise DataError(f'cannot open bag {bag}: no such file or folder')
    if bag.is_dir() and not (bag / 'metadata.yaml').is_file():
        raise DataError(
            f'cannot open bag {bag}: the folder has no metadata.yaml (a ROS 2 bag is a folder '
            'with metadata.yaml beside its .db3 or .mcap files: relato kitti2bag, ros2 bag record)'
        )


def run(args: argparse.Namespace) -> int:
    """Replays, scores, prints the table and where the files are."""
    try:
        check_bag(args.bag)
    except DataError as err:
        print(f'relato replay: error: {err}', file=sys.stderr)
        return 2
    # the node, rclpy and the scoring load only for a bag (seconds)
    from relato_lab.replay.baseline import append_kiss, run_kiss_icp
    from relato_lab.replay.run import OUTPUT_FILES, replay
    from relato_lab.scoring import format_table, read_odometry, score_bags, write_report

    out = args.out or args.bag.with_name(args.bag.name + '_replay')
    if args.overwrite:
        for name in OUTPUT_FILES:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    try:
        print(f'replay: starting registration_node and replaying {args.bag} ({args.rate})')
        result = replay(
            args.bag,
            out,
            rate=args.rate,
            speed=args.speed,
            timeout_s=args.timeout,
            startup_timeout_s=args.startup_timeout,
            params=args.param,
            params_file=args.params_file,
            topic=args.topic,
            progress=not args.no_progress,
            storage=args.storage,
            map_voxel=args.map_voxel,
        )
        s = result.summary()
        print(
            f'replay: published {s["published"]} scans, odometry for {s["odometry_received"]}, '
            f'node consumed {s["node_no_output"]} without odometry, {s["timeouts"]} timeouts, '
            f'{s["wall_s"]} s'
        )
        if result.not_received:
            print(
                f'replay: {result.not_received} scan(s) never reached the node (its DDS reader '
                'kept only the newest node.queue_depth of them)'
            )
        if args.compare_kiss:
            print('replay: running KISS-ICP on the same scans (in-process)')
            traj, times = run_kiss_icp(args.bag)
            append_kiss(result.out_bag, traj, times)
        print_outputs(result)  # after the rewrite: the MCAP's final name
        if len(read_odometry(result.out_bag, '/ground_truth')) < 2:
            print(f'replay: {args.bag} has no /ground_truth: recorded, not scored')
            print(f'replay: recorded bag {result.out_bag}, node log {out / "node.log"}')
            return 0
        scores, gt, trajs = score_bags(result.out_bag, result.out_bag)
    except (RelatoError, DataError) as err:
        print(f'relato replay: error: {err}', file=sys.stderr)
        return 2
    print(format_table(scores))
    print(f'node parameters: {" ".join(args.param) or "(the defaults)"}')
    json_path, png_path = out / 'score.json', out / 'trajectory.png'
    title = f'{args.bag.name}, top view; node: {" ".join(args.param) or "defaults"}'
    write_report(scores, gt, trajs, json_path, png_path, title)
    print(f'replay: recorded bag {result.out_bag}')
    print(f'replay: scores {json_path}')
    print(f'replay: top view {png_path}')
    print(f'replay: node log {out / "node.log"}')
    return 0

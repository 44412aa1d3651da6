"""How far a reader walks to follow one scan through ``TrackingOdometry.process``.

One steady-state scan of a simulated rolling VLP-16 drive (15 m/s, a turn; FPFH global stage, one
thread) is traced with ``sys.setprofile``; only functions of ``relato_core`` count. With
``--from-node`` the scan is traced from the node's callback instead: a ``RegistrationNode``
(the same FPFH stage and thread, the other parameters at their defaults) gets each scan as a
PointCloud2 with its per-point times, and the walk runs from ``_on_points`` (the subscription's
callback) through the worker's step (``_process``: the odometry, then the published messages)
to the end of ``_publish`` (``--whole-step``: on to the end of the step, through the
localisation hand-off, the statistics and the log); functions of ``relato_core`` and
``relato_ros`` count. The node's worker thread is stopped and its step run in this thread right
after the callback, so that one profile sees the scan's whole way (no executor spins: nothing
else runs). Printed:

* the reader's walk: the files in the order a reader follows the calls, each function read once
  (a second call of a function already read is not followed again): *stays* (runs of the walk
  in one file), the files, and *returns* (stays in a file already visited);
* the distinct functions entered, and every call.

Usage:
    python tools/walk_odometry.py [--scan 6] [--verbose] [--from-node [--whole-step]]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
from pathlib import Path
from types import FrameType
from typing import Any

from relato_core.config import DeskewConfig, RelatoConfig
from relato_core.odometry import TrackingOdometry, global_config
from relato_core.registrar import Registrar
from relato_lab.data.sensors import sensor_model
from relato_lab.data.synth import SceneSimulator


class Walk:
    """The reader's walk through the files under ``core`` (one folder, or several), each
    function read once."""

    def __init__(self, core: str | tuple[str, ...], root: str, until: str = '') -> None:
        self.core, self.root = core, root
        self.until = until  # the walk ends when this function (qualname) returns
        self.ended = False
        self.read: set[tuple[str, str]] = set()
        self.functions: collections.Counter[str] = collections.Counter()
        self.files: list[str] = []
        self._skip: FrameType | None = None

    def _note(self, path: str) -> None:
        here = os.path.relpath(path, self.root)
        if not self.files or self.files[-1] != here:
            self.files.append(here)

    def __call__(self, frame: FrameType, event: str, arg: Any) -> None:
        code = frame.f_code
        if self.ended or event not in ('call', 'return'):
            return
        if not code.co_filename.startswith(self.core):
            return
        if event == 'return' and self.until and code.co_qualname == self.until:
            self.ended = True
            return
        if event == 'call':
            name = f'{os.path.relpath(code.co_filename, self.root)}:{code.co_qualname}'
            self.functions[name] += 1
        if self._skip is not None:
            if event == 'return' and frame is self._skip:
                self._skip = None
            return
        if event == 'call':
            key = (code.co_filename, code.co_qualname)
            if key in self.read:
                self._skip = frame  # read already: not followed again
                return
            self.read.add(key)
            self._note(code.co_filename)
        elif frame.f_back is not None and frame.f_back.f_code.co_filename.startswith(self.core):
            self._note(frame.f_back.f_code.co_filename)


def _odometry_walk(scans: list[tuple[Any, Any]], core: str, root: str) -> tuple[Walk, Any]:
    """The walk through ``TrackingOdometry.process`` of the last scan, and its update."""
    cfg = RelatoConfig().replace('pipeline', coarse='fpfh', threads=1)
    odo = TrackingOdometry(Registrar(global_config(cfg)), cfg.node, config=cfg.tracking,
                           deskew=DeskewConfig())  # fmt: skip
    for k, (points, times) in enumerate(scans[:-1]):
        odo.process(points, k * 100_000_000, 'velodyne', times)
    walk = Walk(core, root)
    sys.setprofile(walk)
    update = odo.process(scans[-1][0], (len(scans) - 1) * 100_000_000, 'velodyne', scans[-1][1])
    sys.setprofile(None)
    odo.close()
    return walk, update


def _node_walk(
    scans: list[tuple[Any, Any]], core: str, root: str, until: str = ''
) -> tuple[Walk, str]:
    """The walk from the node's callback of the last scan to its published odometry (the end
    of ``until``, e.g. ``RegistrationNode._publish``; ``''``: the worker's whole step), and the
    scan's status and path (read back from the node's statistics and counts)."""
    import numpy as np
    import rclpy
    from rclpy.parameter import Parameter

    import relato_ros
    from relato_lab.data.kitti2bag import cloud_with_times
    from relato_ros.node import RegistrationNode
    from relato_ros.pointcloud import ros_types

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    params = {'pipeline.coarse': 'fpfh', 'pipeline.threads': 1}
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = RegistrationNode(context=ctx, parameter_overrides=overrides)
    node._stop.set()  # the worker's step is run here, after each callback
    node._worker.join()
    types = ros_types()
    msgs = [cloud_with_times(types, np.asarray(p)[:, :3], np.zeros(len(p), np.float32), t,
                             'time', k * 100_000_000)
            for k, (p, t) in enumerate(scans)]  # fmt: skip

    def one(msg: Any) -> None:
        node._on_points(msg)
        node._process(node._slot.popleft())

    for msg in msgs[:-1]:
        one(msg)
    ros = str(Path(relato_ros.__file__).parent)
    walk = Walk((core, ros), root, until)
    before = dict(node._odometry.counts)
    sys.setprofile(walk)
    one(msgs[-1])
    sys.setprofile(None)
    paths = [k for k in ('tracking', 'global', 'fallback') if node._odometry.counts[k] > before[k]]
    update = f'{node.stats.last_status} ({", ".join(paths) or "no path"})'
    node._odometry.close()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    return walk, update


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scan', type=int, default=6, help='the scan traced (after the others)')
    parser.add_argument('--verbose', action='store_true', help='the walk and every function')
    parser.add_argument('--from-node', action='store_true',
                        help="from the node's callback (relato_ros counts too)")  # fmt: skip
    parser.add_argument('--whole-step', action='store_true',
                        help="--from-node: on past the publication to the end of the worker's "
                             'step (the localisation hand-off, statistics, log)')  # fmt: skip
    args = parser.parse_args()
    import relato_core

    core = str(Path(relato_core.__file__).parent)
    sim = SceneSimulator(1, 'drive', args.scan + 1, 10.0, 15.0, 0.0,
                         sensor_model('vlp16', threads=1), rolling=True)  # fmt: skip
    scans = [sim.scan_with_times(k) for k in range(args.scan + 1)]
    root = str(Path(core).parent)
    if args.from_node:
        until = '' if args.whole_step else 'RegistrationNode._publish'
        walk, update = _node_walk(scans, core, root, until)
    else:
        walk, update = _odometry_walk(scans, core, root)
    stays, files = len(walk.files), len(set(walk.files))
    if not isinstance(update, str):
        update = f'{update.status.value} ({update.path.value})'
    print(f'scan {args.scan}: {update}')
    print(f"reader's walk: {stays} stays in {files} files, {stays - files} returns")
    print(f'functions: {len(walk.functions)} distinct, {sum(walk.functions.values())} calls')
    if args.verbose:
        print(' -> '.join(f.removeprefix('relato_core/') for f in walk.files))
        for name, n in walk.functions.items():
            print(f'  {n:4d} {name}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

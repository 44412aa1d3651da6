"""How far a reader walks to follow one scan through ``TrackingOdometry.process``.

One steady-state scan of a simulated rolling VLP-16 drive (15 m/s, a turn; FPFH global stage, one
thread) is traced with ``sys.setprofile``; only functions of ``relato_core`` count. Printed:

* the reader's walk: the files in the order a reader follows the calls, each function read once
  (a second call of a function already read is not followed again): *stays* (runs of the walk
  in one file), the files, and *returns* (stays in a file already visited);
* the distinct functions entered, and every call.

Usage:
    python tools/walk_odometry.py [--scan 6] [--verbose]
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
    """The reader's walk through ``relato_core`` files, each function read once."""

    def __init__(self, core: str, root: str) -> None:
        self.core, self.root = core, root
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
        if event not in ('call', 'return') or not code.co_filename.startswith(self.core):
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scan', type=int, default=6, help='the scan traced (after the others)')
    parser.add_argument('--verbose', action='store_true', help='the walk and every function')
    args = parser.parse_args()
    import relato_core

    core = str(Path(relato_core.__file__).parent)
    sim = SceneSimulator(1, 'drive', args.scan + 1, 10.0, 15.0, 0.0,
                         sensor_model('vlp16', threads=1), rolling=True)  # fmt: skip
    scans = [sim.scan_with_times(k) for k in range(args.scan + 1)]
    cfg = RelatoConfig().replace('pipeline', coarse='fpfh', threads=1)
    odo = TrackingOdometry(Registrar(global_config(cfg)), cfg.node, config=cfg.tracking,
                           deskew=DeskewConfig())  # fmt: skip
    for k, (points, times) in enumerate(scans[:-1]):
        odo.process(points, k * 100_000_000, 'velodyne', times)
    walk = Walk(core, str(Path(core).parent))
    sys.setprofile(walk)
    update = odo.process(scans[-1][0], args.scan * 100_000_000, 'velodyne', scans[-1][1])
    sys.setprofile(None)
    odo.close()
    stays, files = len(walk.files), len(set(walk.files))
    print(f'scan {args.scan}: {update.status.value} ({update.path.value})')
    print(f"reader's walk: {stays} stays in {files} files, {stays - files} returns")
    print(f'functions: {len(walk.functions)} distinct, {sum(walk.functions.values())} calls')
    if args.verbose:
        print(' -> '.join(f.removeprefix('relato_core/') for f in walk.files))
        for name, n in walk.functions.items():
            print(f'  {n:4d} {name}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

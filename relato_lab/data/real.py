"""The real data sets: where they live, and which ones choices are made on.

One data-root setting: ``RELATO_DATA`` (default ``../shared/data`` beside the repository). The
real sets under it, by name:

* ``kitti00``: KITTI odometry 00 (12 scans, reference pairs, poses) -- *choose*;
* ``raw22``: a 22-scan KITTI raw drive (reference pairs) -- *choose*;
* ``raw0005``: the 154-scan KITTI raw drive 0005 (16 s, 71 m, turns; dense-ICP references,
  the step-20 pairs chained from step 1, the car's GPS/IMU) -- *report*. Its scans are not in
  the data root (only its references are): they are built by ``../shared/tools/kitti_raw_0005.py``
  into a folder given by ``RELATO_RAW0005``, or found at ``RELATO_DATA/kitti_raw_0005`` once built
  there;
* ``ouster``: two real Ouster frames (OS1-64, OS0-32; no motion) -- *report*.

*choose*: the data earlier defaults and thresholds were chosen on; *report*: data no choice is
made on, the figures that say how the system generalises (docs/validation.md).

Example:
    >>> real_set('raw0005').sequence()  # doctest: +SKIP
    PosixPath('/work/data/kitti_raw_0005/sequences/00')
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from relato_core.errors import DataError

__all__ = [
    'DATA_ENV',
    'RAW0005_ENV',
    'REAL_SETS',
    'RealSet',
    'data_root',
    'real_set',
]

DATA_ENV = 'RELATO_DATA'
RAW0005_ENV = 'RELATO_RAW0005'
BUILD_HINT = (
    'build it with ../shared/tools/kitti_raw_0005.py GIT_DIR OUT (see '
    '../shared/data/kitti_raw_0005/README.md) and set RELATO_RAW0005=OUT'
)


def data_root() -> Path:
    """``RELATO_DATA``, else ``../shared/data`` beside the repository."""
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else Path(__file__).resolve().parents[3] / 'shared' / 'data'


@dataclass(frozen=True)
class RealSet:
    """One real data set under the data root.

    Attributes:
        name: the short name the benchmarks take.
        folder: its folder under the data root (the references, for a set built elsewhere).
        sequence_dir: the sequence folder (``velodyne/``) inside the built set ('': its root).
        probe: a path inside the built set that says it is built.
        role: ``'choose'`` (defaults were chosen on it) or ``'report'`` (held out).
        built_env: the environment variable that may point to a set built elsewhere.
    """

    name: str
    folder: str
    sequence_dir: str
    probe: str
    role: str
    built_env: str = ''

    def references(self, base: Path | None = None) -> Path:
        """The folder of the set's reference files in the data root (``base``, default
        :func:`data_root`)."""
        return (data_root() if base is None else Path(base)) / self.folder

    def root(self, base: Path | None = None) -> Path | None:
        """The built set's root (holding ``sequence_dir``), or None where it is not built: the
        folder ``built_env`` names, else the set's folder in the data root ``base``."""
        candidates = []
        if self.built_env and os.environ.get(self.built_env):
            candidates.append(Path(os.environ[self.built_env]))
        candidates.append(self.references(base))
        for root in candidates:
            if (root / self.probe).exists():
                return root
        return None

    def sequence(self, base: Path | None = None) -> Path:
        """The built sequence folder (data root ``base``, default :func:`data_root`).

        Raises:
            DataError: the set is not built (the reason and how to build it).
        """
        root = self.root(base)
        if root is None:
            where = f'{self.built_env} or ' if self.built_env else ''
            hint = f'; {BUILD_HINT}' if self.built_env else ''
            raise DataError(
                f'{self.name}: not built (no {self.probe} under '
                f'{where}{self.references(base)}){hint}'
            )
        return root / self.sequence_dir if self.sequence_dir else root

    def available(self, base: Path | None = None) -> bool:
        return self.root(base) is not None


REAL_SETS: dict[str, RealSet] = {
    s.name: s
    for s in (
        RealSet('kitti00', 'kitti_odometry_00', 'sequences/00', 'sequences/00/velodyne', 'choose'),
        RealSet('raw22', 'kitti_raw_drive_22frames', '', 'velodyne', 'choose'),
        RealSet(
            'raw0005',
            'kitti_raw_0005',
            'sequences/00',
            'sequences/00/velodyne',
            'report',
            RAW0005_ENV,
        ),
        RealSet('ouster', 'ouster_samples', '', 'sensors.json', 'report'),
    )
}


def real_set(name: str) -> RealSet:
    """The registered set ``name``.

    Raises:
        DataError: an unknown name.
    """
    try:
        return REAL_SETS[name]
    except KeyError as err:
        raise DataError(f'unknown data set {name!r}; choose from {sorted(REAL_SETS)}') from err

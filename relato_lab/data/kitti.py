"""KITTI odometry / raw-drive reader and small KITTI file helpers.

A sequence folder looks like KITTI's odometry layout::

    sequences/NN/velodyne/NNNNNN.bin   float32 x, y, z, reflectance per point
    sequences/NN/calib.txt             P0..P3 and Tr (velodyne -> camera 0), 3x4 row-major
    sequences/NN/times.txt             one timestamp (s) per frame
    sequences/NN/poses.txt             optional: camera-0 poses, 3x4 row-major per frame
    sequences/NN/point_times/NNNNNN.npy  optional: float32 (N,) s of each point after the
                                       scan's stamp (simulated rolling scans; KITTI has none)
    sequences/NN/sensor.json           optional: the sensor model of a simulated sequence

A KITTI raw drive with only ``velodyne/0000000000.bin ...`` is read too (identity ``Tr``, no
poses). Frame ids come from the file names, so gaps (``0..10, 15``) are kept.

Velodyne motion from camera poses ``P``: ``T_i_j = inv(Tr) @ inv(P_i) @ P_j @ Tr`` maps points
of scan ``j`` into scan ``i``.

Example:
    >>> seq = KittiSequence('../shared/data/kitti_odometry_00/sequences/00')  # doctest: +SKIP
    >>> seq.relative(10, 15)[:3, 3]  # doctest: +SKIP
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from relato_core.errors import DataError
from relato_core.geometry.se3 import orthonormalize

__all__ = [
    'POINT_TIMES_DIR',
    'SENSOR_FILE',
    'KittiSequence',
    'ReferencePair',
    'load_cloud',
    'read_calib',
    'read_poses',
    'write_poses',
    'read_reference_pairs',
    'read_oxts',
    'OXTS_VF',
]

ReferencePair = tuple[int, int, np.ndarray, float, float]
"""``(i, j, T_i_j (4, 4), fitness, rmse)`` from ``reference_pairs_icp.txt``."""

_CLOUD_SUFFIXES = ('.bin', '.npy', '.pcd', '.ply')
POINT_TIMES_DIR = 'point_times'  # per-point time sidecars, next to velodyne/
SENSOR_FILE = 'sensor.json'  # the simulator's sensor description
OXTS_VF = 8  # oxts.txt column: forward speed parallel to the ground (m/s)
_COMMENT_NUMBERS = re.compile(r'fitness\s+([-+0-9.eE]+).*?rmse\s+([-+0-9.eE]+)')


def _to_4x4(row12: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = np.asarray(row12, dtype=np.float64).reshape(3, 4)
    return T


def _inverse(T: np.ndarray) -> np.ndarray:
    # a general inverse: KITTI's Tr is not exactly orthonormal (its rows are rounded)
    return np.linalg.inv(T)


def read_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file (one 3x4 row-major pose per line).

    Args:
        path: ``poses.txt`` or ``poses/NN.txt``.

    Returns:
        Poses ``(N, 4, 4)`` float64.

    Raises:
        DataError: missing file, or a line without 12 numbers.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f'cannot read pose file {path}: {err}') from err
    poses = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = np.array([float(v) for v in line.split()], dtype=np.float64)
        except ValueError as err:
            raise DataError(f'{path}:{lineno}: not a number in pose line') from err
        if values.size != 12 or not np.all(np.isfinite(values)):
            raise DataError(f'{path}:{lineno}: expected 12 finite numbers, got {values.size}')
        poses.append(_to_4x4(values))
    if not poses:
        return np.zeros((0, 4, 4))
    return np.stack(poses)


def write_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write poses ``(N, 4, 4)`` (or ``(N, 3, 4)``) as a KITTI pose file (3x4 per line).

    Args:
        path: the file to write (parents are created).
        poses: ``(N, 4, 4)`` or ``(N, 3, 4)`` array.

    Raises:
        DataError: wrong shape.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise DataError(f'poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}')
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [' '.join(f'{v:.12e}' for v in P[:3, :4].reshape(-1)) for P in poses]
    path.write_text(''.join(line + '\n' for line in lines))


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI ``calib.txt`` (``KEY: v1 v2 ...`` lines).

    Args:
        path: ``calib.txt``.

    Returns:
        Key -> float64 array. 12-number entries (``P0``..``P3``, ``Tr``) become ``(4, 4)``
        matrices with a ``[0, 0, 0, 1]`` last row; others stay flat.

    Raises:
        DataError: missing file or a malformed line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f'cannot read calibration {path}: {err}') from err
    calib: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(':')
        if not sep:
            raise DataError(f'{path}:{lineno}: expected "KEY: numbers"')
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError as err:
            raise DataError(f'{path}:{lineno}: not a number in {key.strip()!r}') from err
        calib[key.strip()] = _to_4x4(values) if values.size == 12 else values
    return calib


def load_cloud(path: str | Path) -> np.ndarray:
    """Load a point cloud file.

    Args:
        path: ``.bin`` (KITTI float32 x, y, z, reflectance), ``.npy`` (``(N, 3+)``),
            ``.pcd`` / ``.ply`` (read with open3d; intensity appended when the file has it).

    Returns:
        ``(N, 3+)`` float32; ``.bin`` gives ``(N, 4)``.

    Raises:
        DataError: missing file, unknown suffix, or malformed contents.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _CLOUD_SUFFIXES:
        raise DataError(f'unsupported cloud format {suffix!r} ({path}); use {_CLOUD_SUFFIXES}')
    if not path.is_file():
        raise DataError(f'cloud file not found: {path}')
    if suffix == '.bin':
        return _load_bin(path)
    if suffix == '.npy':
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DataError(f'cannot read {path}: {err}') from err
        if array.ndim != 2 or array.shape[1] < 3:
            raise DataError(f'{path}: expected an (N, 3+) array, got {array.shape}')
        return np.ascontiguousarray(array, dtype=np.float32)
    return _load_open3d(path)


def _load_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise DataError(f'{path}: size {size} B is not a multiple of 16 (float32 x, y, z, r)')
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def _load_open3d(path: Path) -> np.ndarray:
    import open3d as o3d

    try:
        pcd = o3d.t.io.read_point_cloud(str(path))
    except RuntimeError as err:
        raise DataError(f'cannot read {path}: {err}') from err
    if 'positions' not in pcd.point or pcd.point.positions.shape[0] == 0:
        raise DataError(f'{path}: no points (missing or unreadable file)')
    xyz = pcd.point.positions.numpy().astype(np.float32)
    for name in ('intensity', 'intensities', 'reflectance'):
        if name in pcd.point:
            extra = pcd.point[name].numpy().astype(np.float32).reshape(len(xyz), -1)[:, :1]
            return np.concatenate([xyz, extra], axis=1)
    return np.ascontiguousarray(xyz)


def read_reference_pairs(path: str | Path) -> list[ReferencePair]:
    """Parse ``reference_pairs_icp.txt``.

    Each line: ``i j`` and 12 numbers (``T_i_j`` 3x4 row-major), then
    ``# fitness F rmse R`` (NaN when the comment is missing). The rotation is projected onto
    SO(3) (the files' 6 decimals leave it off by up to ~7e-6).

    Args:
        path: the file.

    Returns:
        List of ``(i, j, T_i_j (4, 4), fitness, rmse)``.

    Raises:
        DataError: missing file or a malformed line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f'cannot read reference pairs {path}: {err}') from err
    pairs: list[ReferencePair] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        body, _, comment = line.partition('#')
        if not body.strip():
            continue
        fields = body.split()
        if len(fields) != 14:
            raise DataError(f'{path}:{lineno}: expected "i j" and 12 numbers')
        try:
            i, j = int(fields[0]), int(fields[1])
            # the files round the rotation to 6 decimals: its determinant is off by up to ~7e-6,
            # enough to move a rotation error of 0.1 deg by +-30 % (the trace formula), so the
            # nearest rotation is used
            T = orthonormalize(_to_4x4(np.array([float(v) for v in fields[2:]])))
        except ValueError as err:
            raise DataError(f'{path}:{lineno}: not a number') from err
        match = _COMMENT_NUMBERS.search(comment)
        fitness, rmse = (float(match[1]), float(match[2])) if match else (np.nan, np.nan)
        pairs.append((i, j, T, fitness, rmse))
    return pairs


class KittiSequence:
    """One KITTI odometry sequence folder (``sequences/NN``) or raw drive (``velodyne/`` only).

    Args:
        path: the folder holding ``velodyne/``.

    Raises:
        DataError: no ``velodyne/`` folder or no scans in it, malformed calib/times/poses.

    Attributes:
        path: the folder.
        frames: sorted frame ids of the scans present.
        Tr: ``(4, 4)`` velodyne -> camera 0 (identity without ``calib.txt``).
        times: ``(F,)`` timestamps of all frames in ``times.txt``, or ``None``.
        poses_cam: ``(F, 4, 4)`` camera-0 poses indexed by frame id, or ``None``.
        calib: every entry of ``calib.txt`` (empty without it).
        sensor_info: ``sensor.json`` (a simulated sequence's sensor model), or ``None``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        velodyne = self.path / 'velodyne'
        if not velodyne.is_dir():
            raise DataError(f'{self.path}: no velodyne/ folder (not a KITTI sequence or drive)')
        self._files: dict[int, Path] = {}
        for file in velodyne.iterdir():
            if file.suffix == '.bin' and file.stem.isdigit():
                self._files[int(file.stem)] = file
        if not self._files:
            raise DataError(f'{velodyne}: no NNNNNN.bin scans')
        self.frames: list[int] = sorted(self._files)
        calib_path = self.path / 'calib.txt'
        self.calib = read_calib(calib_path) if calib_path.is_file() else {}
        Tr = self.calib.get('Tr', self.calib.get('Tr_velo_to_cam'))
        if Tr is not None and Tr.shape != (4, 4):
            raise DataError(f'{calib_path}: Tr must have 12 numbers')
        self.Tr: np.ndarray = np.eye(4) if Tr is None else Tr
        self._Tr_inv = _inverse(self.Tr)
        self.times: np.ndarray | None = self._read_times(self.path / 'times.txt')
        poses_path = self.path / 'poses.txt'
        self.poses_cam: np.ndarray | None = None
        if poses_path.is_file():
            self.poses_cam = read_poses(poses_path)
            if len(self.poses_cam) == 0:
                self.poses_cam = None
        self.sensor_info: dict | None = None
        sensor_path = self.path / SENSOR_FILE
        if sensor_path.is_file():
            try:
                self.sensor_info = json.loads(sensor_path.read_text())
            except (OSError, ValueError) as err:
                raise DataError(f'{sensor_path}: not readable JSON ({err})') from err

    @staticmethod
    def _read_times(path: Path) -> np.ndarray | None:
        if not path.is_file():
            return None
        try:
            return np.loadtxt(path, dtype=np.float64, ndmin=1)
        except ValueError as err:
            raise DataError(f'{path}: malformed timestamps') from err

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f'KittiSequence({str(self.path)!r}, {len(self.frames)} scans)'

    @property
    def has_poses(self) -> bool:
        """Whether ground-truth poses are available."""
        return self.poses_cam is not None

    @property
    def name(self) -> str:
        """The folder name (``'00'`` for ``sequences/00``)."""
        return self.path.name

    def scan_path(self, frame: int) -> Path:
        """The ``.bin`` file of ``frame``.

        Raises:
            DataError: no scan for that frame.
        """
        try:
            return self._files[int(frame)]
        except KeyError as err:
            raise DataError(f'{self.path}: no scan for frame {frame}') from err

    def scan(self, frame: int) -> np.ndarray:
        """Points of one scan.

        Args:
            frame: a frame id from ``.frames``.

        Returns:
            ``(N, 4)`` float32 x, y, z, reflectance.
        """
        return _load_bin(self.scan_path(frame))

    def point_times(self, frame: int) -> np.ndarray | None:
        """Per-point times of one scan, s after its stamp, or None without a sidecar.

        Returns:
            ``(N,)`` float32, one per point of ``scan(frame)``.

        Raises:
            DataError: unreadable sidecar, or not one time per point.
        """
        path = self.path / POINT_TIMES_DIR / f'{self.scan_path(frame).stem}.npy'
        if not path.is_file():
            return None
        try:
            times = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DataError(f'cannot read {path}: {err}') from err
        points = self.scan_path(frame).stat().st_size // 16
        if times.shape != (points,) or times.dtype.kind != 'f':
            raise DataError(
                f'{path}: expected ({points},) float times, got {times.shape} {times.dtype}'
            )
        return times.astype(np.float32, copy=False)

    def pose_cam(self, frame: int) -> np.ndarray:
        """Camera-0 pose ``(4, 4)`` of ``frame`` as in ``poses.txt``.

        Raises:
            DataError: no poses, or none for that frame.
        """
        if self.poses_cam is None:
            raise DataError(f'{self.path}: no poses.txt (no ground truth)')
        frame = int(frame)
        if not 0 <= frame < len(self.poses_cam):
            raise DataError(f'{self.path}: no pose for frame {frame} ({len(self.poses_cam)})')
        return self.poses_cam[frame]

    def pose_velo(self, frame: int) -> np.ndarray:
        """Velodyne pose of ``frame`` in the velodyne frame of frame 0 (``T_0_frame``).

        ``inv(Tr) @ inv(P_0) @ P_frame @ Tr``.

        Returns:
            ``(4, 4)`` float64.
        """
        P0_inv = _inverse(self.pose_cam(0))
        return self._Tr_inv @ P0_inv @ self.pose_cam(frame) @ self.Tr

    def relative(self, i: int, j: int) -> np.ndarray:
        """``T_i_j`` (4, 4): maps points of scan ``j`` into scan ``i``'s frame."""
        Pi_inv = _inverse(self.pose_cam(i))
        return self._Tr_inv @ Pi_inv @ self.pose_cam(j) @ self.Tr

    def reference_pairs_path(self) -> Path | None:
        """``reference_pairs_icp.txt`` in the folder or up to two parents, or ``None``."""
        for folder in (self.path, self.path.parent, self.path.parent.parent):
            candidate = folder / 'reference_pairs_icp.txt'
            if candidate.is_file():
                return candidate
        return None

    def reference_pairs(self) -> list[ReferencePair]:
        """ICP reference pairs ``(i, j, T_i_j, fitness, rmse)``; empty when there is no file."""
        path = self.reference_pairs_path()
        return [] if path is None else read_reference_pairs(path)


def read_oxts(folder: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI raw drive's GPS/IMU records: ``oxts.txt`` (30 values per record, KITTI's
    ``dataformat.txt`` order) and ``oxts_timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff``).

    Returns:
        ``(records (N, 30) float64, seconds (N,) float64 from the first record)``.

    Raises:
        DataError: a missing file, a malformed line, or a different number of stamps.
    """
    from datetime import datetime

    folder = Path(folder)
    try:
        records = np.loadtxt(folder / 'oxts.txt', dtype=np.float64, ndmin=2)
        lines = (folder / 'oxts_timestamps.txt').read_text().split('\n')
        stamps = [datetime.strptime(t.strip()[:26], '%Y-%m-%d %H:%M:%S.%f')
                  for t in lines if t.strip()]  # fmt: skip
    except (OSError, ValueError) as err:
        raise DataError(f'{folder}: unreadable GPS/IMU records ({err})') from err
    if records.shape[1] < OXTS_VF + 1 or len(stamps) != len(records):
        raise DataError(f'{folder}: {records.shape} OXTS records for {len(stamps)} stamps')
    seconds = np.array([(t - stamps[0]).total_seconds() for t in stamps])
    return records, seconds

"""``relato register SOURCE TARGET``: register two clouds and print ``T_target_source``.

Reads ``.bin`` (KITTI), ``.pcd``, ``.ply`` and ``.npy``. ``--method`` picks the relato pipeline
or one of the peers; ``--yaw`` rotates the source about z first (a large-rotation demo);
``--json`` prints one JSON object for scripts; ``--png`` writes a before/after top view.

The inputs are checked before the registration's modules (torch, Open3D, small_gicp) load: a
missing, empty or truncated file, or one whose numbers are no coordinates in metres (random
bytes), is refused in one line within a second.

Example:
    relato register 000005.bin 000000.bin --yaw 135 --png out.png
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.config import load_config
from relato_core.errors import DataError, RelatoError
from relato_core.stage_registry import COARSE_ABILITIES
from relato_lab.methods import METHODS, make_method

__all__ = ['MAX_COORDINATE', 'check_cloud', 'configure', 'read_cloud', 'register_pair',
           'run', 'write_png', 'METHODS']  # fmt: skip

# m: no LiDAR measures this far; a cloud with more than a few such points is not in metres
MAX_COORDINATE = 10_000.0
_SUFFIXES = ('.bin', '.npy', '.pcd', '.ply')  # what relato_lab.data.kitti.load_cloud reads


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the command's arguments."""
    parser.add_argument('source', type=Path, help='source cloud (.bin .pcd .ply .npy)')
    parser.add_argument('target', type=Path, help='target cloud (.bin .pcd .ply .npy)')
    parser.add_argument('--method', choices=list(METHODS), default='relato', help='default relato')
    parser.add_argument('--config', type=Path, help='YAML config (sections as config.py)')
    parser.add_argument(
        '--coarse', choices=list(COARSE_ABILITIES), help='override pipeline.coarse'
    )
    parser.add_argument('--yaw', type=float, default=0.0, help='rotate the source first (deg)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--png', type=Path, help='write a before/after top view here')


def register_pair(
    source: np.ndarray, target: np.ndarray, method: str, config: Any
) -> dict[str, Any]:
    """Runs one method of :data:`~relato_lab.methods.METHODS` on one pair.

    Args:
        source: ``(N, 3+)`` cloud (m).
        target: ``(M, 3+)`` cloud (m).
        method: ``'relato'`` or a peer name.
        config: the :class:`~relato_core.config.RelatoConfig`.

    Returns:
        A JSON-able dict: ``method, transform (4x4 list), network_transform, fitness,
        inlier_rmse, success, message, covariance, timings`` (ms).
    """
    res = make_method(method, config).register(source, target)
    return {
        'method': method,
        'transform': res.transform.tolist(),
        'network_transform': None
        if res.network_transform is None
        else res.network_transform.tolist(),
        'fitness': res.fitness,
        'inlier_rmse': res.inlier_rmse,
        'success': res.success,
        'message': res.message,
        'covariance': res.covariance.tolist(),
        'timings': res.timings,
    }


def write_png(
    path: Path, source: np.ndarray, target: np.ndarray, T: np.ndarray, title: str = ''
) -> None:
    """Top view (x-y) of the target and the source before and after ``T``.

    Args:
        path: the PNG to write (parents are created).
        source: ``(N, 3+)`` source cloud.
        target: ``(M, 3+)`` target cloud.
        T: ``(4, 4)`` ``T_target_source``.
        title: figure title.
    """
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)

    def thin(p: np.ndarray) -> np.ndarray:
        p = p[np.all(np.isfinite(p[:, :3]), axis=1), :3]
        p = p[np.linalg.norm(p, axis=1) < 50.0]
        return p[rng.choice(len(p), min(len(p), 20000), replace=False)] if len(p) else p

    src, tgt = thin(source), thin(target)
    moved = src @ T[:3, :3].T + T[:3, 3]
    fig, axes = plt.subplots(1, 2, figsize=(12, 6), sharex=True, sharey=True)
    for ax, pts, name in ((axes[0], src, 'before'), (axes[1], moved, 'after')):
        ax.scatter(tgt[:, 0], tgt[:, 1], s=0.2, c='0.55', label='target')
        ax.scatter(pts[:, 0], pts[:, 1], s=0.2, c='tab:red', label='source')
        ax.set_title(name)
        ax.set_aspect('equal')
        ax.set_xlabel('x (m)')
    axes[0].set_ylabel('y (m)')
    axes[0].legend(loc='upper right', markerscale=20)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def check_file(path: Path) -> None:
    """What can be told of a cloud file without reading it: it exists, has a known suffix, is
    not empty and (``.bin``) holds whole points.

    Raises:
        DataError: one line saying what is wrong.
    """
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise DataError(f'unsupported cloud format {suffix!r} ({path}); use {_SUFFIXES}')
    if not path.is_file():
        raise DataError(f'cloud file not found: {path}')
    size = path.stat().st_size
    if size == 0:
        raise DataError(f'{path}: empty file (0 bytes)')
    if suffix == '.bin' and size % 16:
        raise DataError(f'{path}: size {size} B is not a multiple of 16 (float32 x, y, z, r)')


def check_cloud(points: np.ndarray, path: Path) -> None:
    """Refuses a cloud whose numbers are no coordinates in metres (random bytes, another dtype):
    no finite point, or more than 1 % of the finite ones beyond :data:`MAX_COORDINATE`.
    Non-finite points alone are allowed (organised clouds mark missing returns so).

    Raises:
        DataError: one line with the counts.
    """
    xyz = points[:, :3]
    finite = np.isfinite(xyz).all(axis=1)
    n_finite = int(finite.sum())
    if n_finite == 0:
        raise DataError(f'{path}: none of its {len(xyz)} points is finite: not a point cloud')
    far = int((np.abs(xyz[finite]) > MAX_COORDINATE).any(axis=1).sum())
    if far > 0.01 * n_finite:
        raise DataError(
            f'{path}: {far} of {len(xyz)} points lie beyond {MAX_COORDINATE / 1000:g} km and '
            f'{len(xyz) - n_finite} are not finite: not a point cloud in metres (random data, '
            'or not float32 x, y, z, r?)'
        )


@contextmanager
def _quiet_library() -> Iterator[list[str]]:
    """Keeps what C++ libraries (Open3D) print on fds 1 and 2 off the terminal; the text is
    handed back (the caller puts it in its error when the read failed)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    said: list[str] = []
    with tempfile.TemporaryFile(mode='w+b') as sink:
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield said
        finally:
            _flush_c_stdio()  # a pipe's C stdout is block-buffered: flushed into the sink
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            said.extend(sink.read().decode(errors='replace').split('\n'))


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


def _raw_points(path: Path) -> np.ndarray | None:
    """The numbers of a ``.bin`` or ``.npy`` file as ``(N, 3+)``, read with numpy alone for
    :func:`check_cloud` (``None``: another format, or not an ``(N, 3+)`` array, which the
    loader then refuses)."""
    suffix = path.suffix.lower()
    try:
        if suffix == '.bin':
            return np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        if suffix == '.npy':
            array = np.load(path, mmap_mode='r', allow_pickle=False)
            if array.ndim == 2 and array.shape[1] >= 3 and array.dtype.kind == 'f':
                return np.asarray(array)
    except (OSError, ValueError):
        return None
    return None


def read_cloud(path: Path) -> np.ndarray:
    """The cloud at ``path``, checked (:func:`check_file`, :func:`check_cloud`).

    Raises:
        DataError: one line saying what is wrong.
    """
    check_file(path)
    raw = _raw_points(path)
    if raw is not None:  # refused before the loader (and what it imports) is loaded
        check_cloud(raw, path)
    from relato_lab.data.kitti import load_cloud

    if path.suffix.lower() in ('.pcd', '.ply'):
        import open3d as o3d

        # its warnings are C++ streams that a pipe buffers past any capture: off for the read
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        with _quiet_library() as said:
            try:
                points = load_cloud(path)
            except DataError:
                points = None
        if points is None:
            lines = [re.sub(r'\x1b\[[0-9;]*m|\[Open3D \w+\]', '', line).strip() for line in said]
            detail = next((line for line in reversed(lines) if line), 'Open3D read no points')
            raise DataError(f'{path}: not a readable point cloud ({detail})')
    else:
        points = load_cloud(path)
    check_cloud(points, path)
    return points


def run(args: argparse.Namespace) -> int:
    """Runs the command; 0 when the registration succeeded, 1 when untrusted, 2 on errors."""
    try:
        for path in (args.source, args.target):
            check_file(path)  # before anything is loaded
        config = load_config(args.config)
        if args.coarse:
            config = config.replace('pipeline', coarse=args.coarse)
        source = read_cloud(args.source)
        target = read_cloud(args.target)
        if args.yaw:
            from relato_core.geometry import rot_z

            R = rot_z(np.deg2rad(args.yaw))
            source = source.copy()
            source[:, :3] = source[:, :3] @ R[:3, :3].T.astype(source.dtype)
        out = register_pair(source, target, args.method, config)
    except RelatoError as err:
        print(f'relato register: error: {err}', file=sys.stderr)
        return 2
    out['source'], out['target'], out['yaw_deg'] = str(args.source), str(args.target), args.yaw
    if args.png:
        title = f'{args.method}: fitness {out["fitness"]:.3f}, {out["message"]}'
        write_png(args.png, source, target, np.array(out['transform']), title)
        out['png'] = str(args.png)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print_text(out)
    return 0 if out['success'] else 1


def _print_text(out: dict[str, Any]) -> None:
    T = np.array(out['transform'])
    print(f'method: {out["method"]}  (source yawed by {out["yaw_deg"]:g} deg)')
    print('T_target_source:')
    for row in T:
        print('  ' + ' '.join(f'{v: .6f}' for v in row))
    print(f'fitness: {out["fitness"]:.3f}  inlier RMSE: {out["inlier_rmse"]:.3f} m')
    print(f'success: {out["success"]}  message: {out["message"]}')
    print('timings (ms): ' + ', '.join(f'{k} {v:.1f}' for k, v in out['timings'].items()))
    if 'png' in out:
        print(f'wrote {out["png"]}')

"""The map artifact: one ``.npz`` file (numpy's zip of arrays, read without pickle).

What it holds:

* ``header``: JSON text: ``format`` (``'relato-map'``), ``version`` (:data:`MAP_VERSION`), the
  config it was built with (all sections), the descriptor's shape, where it came from;
* ``map_points``: ``(M, 3)`` float32, the merged voxel map (``map.voxel_size``) in the map
  frame: what an answer is refined and verified against;
* per keyframe ``k``: ``kf_poses`` ``(K, 4, 4)`` map <- sensor; ``kf_context`` ``(K, R, S)``
  Scan Context (its ring key is derived on load); the scan as the registrar prepares it
  (``kf_net`` ``(K, n, 3)`` the network's input, ``kf_refine`` the refiner's voxel cloud, all
  keyframes' rows one after the other, split by ``kf_offsets``, and ``kf_meta``: valid points,
  min range, the two voxel sizes, ring spacing, ground share), so that relocalising registers
  against keyframes without preparing them again; ``kf_frames``: the source frame ids.

:func:`load_map` checks all of it and raises :class:`MapError` (one line) for anything that is
not a map of this version: a missing, empty, truncated or foreign file.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.errors import DataError
from relato_core.localisation.descriptor import RINGS, SECTORS
from relato_core.preprocess import PreparedCloud

__all__ = ['MAP_FORMAT', 'MAP_VERSION', 'MapData', 'MapError', 'load_map', 'save_map']

MAP_FORMAT = 'relato-map'
MAP_VERSION = 1
_META = ('num_valid', 'min_range', 'voxel_size', 'refine_voxel_size', 'ring_spacing', 'ground')
_ARRAYS = ('map_points', 'kf_poses', 'kf_context', 'kf_net', 'kf_refine', 'kf_offsets')


class MapError(DataError):
    """A map file is missing, unreadable, of another version or not a relato map."""


@dataclass
class MapData:
    """A loaded (or freshly built) map; see the module docstring for the fields."""

    map_points: np.ndarray
    kf_poses: np.ndarray
    kf_context: np.ndarray
    kf_prepared: list[PreparedCloud]
    kf_frames: np.ndarray
    config: dict[str, Any]
    source: str = ''

    def __len__(self) -> int:
        return len(self.kf_poses)

    @property
    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` corners (m) of the map points' bounding box."""
        if len(self.map_points) == 0:
            return np.zeros(3), np.zeros(3)
        return self.map_points.min(axis=0), self.map_points.max(axis=0)

    def path_length(self) -> float:
        """Metres along the keyframes, in their order."""
        xyz = self.kf_poses[:, :3, 3]
        return float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum()) if len(xyz) > 1 else 0.0


def save_map(path: str | Path, data: MapData) -> Path:
    """Writes ``data`` to ``path`` (``.npz`` is appended by numpy when missing; returned)."""
    path = Path(path)
    if path.suffix != '.npz':
        path = path.with_name(path.name + '.npz')
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {
        'format': MAP_FORMAT,
        'version': MAP_VERSION,
        'keyframes': len(data),
        'rings': RINGS,
        'sectors': SECTORS,
        'source': data.source,
        'config': data.config,
    }
    prepared = data.kf_prepared
    offsets = np.cumsum([0] + [len(p.refine_points) for p in prepared]).astype(np.int64)
    refine = [p.refine_points for p in prepared] or [np.zeros((0, 3))]
    meta = [[getattr(p, f if f != 'ground' else 'ground_share') for f in _META] for p in prepared]
    np.savez_compressed(
        path,
        header=np.array(json.dumps(header)),
        map_points=np.asarray(data.map_points, np.float32).reshape(-1, 3),
        kf_poses=np.asarray(data.kf_poses, np.float64).reshape(-1, 4, 4),
        kf_context=np.asarray(data.kf_context, np.float32).reshape(-1, RINGS, SECTORS),
        kf_net=np.asarray([p.net_points for p in prepared], np.float32).reshape(len(data), -1, 3),
        kf_refine=np.concatenate(refine).astype(np.float32),
        kf_offsets=offsets,
        kf_meta=np.asarray(meta, np.float64).reshape(-1, len(_META)),
        kf_frames=np.asarray(data.kf_frames, np.int64),
    )
    return path


def load_map(path: str | Path) -> MapData:
    """Reads and checks a map file.

    Raises:
        MapError: not there, not readable, not a relato map, another version, inconsistent.
    """
    path = Path(path)
    if not path.is_file():
        raise MapError(f'{path}: no such map file')
    if path.stat().st_size == 0:
        raise MapError(f'{path}: empty file, not a relato map')
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as err:
        raise MapError(f'{path}: not a relato map (unreadable: {err})') from err
    header = _header(path, arrays)
    return _assemble(path, header, arrays)


def _header(path: Path, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    if 'header' not in arrays:
        raise MapError(f'{path}: not a relato map (no header)')
    try:
        header = json.loads(str(arrays['header']))
    except ValueError as err:
        raise MapError(f'{path}: not a relato map (unreadable header)') from err
    if not isinstance(header, dict) or header.get('format') != MAP_FORMAT:
        raise MapError(f'{path}: not a relato map (format {header.get("format")!r})')
    if header.get('version') != MAP_VERSION:
        raise MapError(
            f'{path}: map format version {header.get("version")!r}, this relato reads '
            f'version {MAP_VERSION} (rebuild it with relato map build)'
        )
    if (header.get('rings'), header.get('sectors')) != (RINGS, SECTORS):
        raise MapError(f'{path}: its descriptor is not {RINGS} x {SECTORS} (rebuild the map)')
    missing = [k for k in (*_ARRAYS, 'kf_meta', 'kf_frames') if k not in arrays]
    if missing:
        raise MapError(f'{path}: damaged map, missing {missing}')
    return header


def _assemble(path: Path, header: dict[str, Any], a: dict[str, np.ndarray]) -> MapData:
    k = len(a['kf_poses'])
    offsets = a['kf_offsets']
    shapes_ok = (
        k >= 1
        and a['map_points'].ndim == 2
        and a['map_points'].shape[1] == 3
        and len(a['map_points']) > 0
        and a['kf_poses'].shape == (k, 4, 4)
        and a['kf_context'].shape == (k, RINGS, SECTORS)
        and a['kf_net'].ndim == 3
        and len(a['kf_net']) == k
        and a['kf_meta'].shape == (k, len(_META))
        and offsets.shape == (k + 1,)
        and offsets[0] == 0
        and offsets[-1] == len(a['kf_refine'])
        and bool(np.all(np.diff(offsets) >= 0))
        and header.get('keyframes') == k
    )
    if not shapes_ok:
        raise MapError(f'{path}: damaged map (its arrays do not fit together)')
    if not all(np.all(np.isfinite(a[n])) for n in ('map_points', 'kf_poses', 'kf_refine')):
        raise MapError(f'{path}: damaged map (non-finite values)')
    prepared = []
    for i in range(k):
        meta = a['kf_meta'][i]
        refine = a['kf_refine'][offsets[i] : offsets[i + 1]].astype(np.float64)
        net = np.ascontiguousarray(a['kf_net'][i], np.float32)
        prepared.append(PreparedCloud(net, refine, int(meta[0]), *map(float, meta[1:])))
    return MapData(
        map_points=np.ascontiguousarray(a['map_points'], np.float32),
        kf_poses=a['kf_poses'].astype(np.float64),
        kf_context=a['kf_context'].astype(np.float32),
        kf_prepared=prepared,
        kf_frames=a['kf_frames'].astype(np.int64),
        config=dict(header.get('config') or {}),
        source=str(header.get('source', '')),
    )

"""Building a map from scans with known poses (a KITTI sequence's, a replay's odometry).

Every scan offered with :meth:`MapBuilder.add` may become a keyframe: the first, then one each
``map.keyframe_distance`` metres or ``map.keyframe_angle_deg`` of turn (or every N-th scan,
``every``). A keyframe keeps its pose, its Scan Context and its scan prepared as the registrar
prepares a target; its points, within the preprocessing's range, go into the merged voxel map.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.errors import DataError
from relato_core.geometry import transform_errors
from relato_core.geometry.voxel import voxel_means
from relato_core.localisation.descriptor import scan_context
from relato_core.localisation.mapfile import MapData
from relato_core.preprocess import PreparedCloud, preprocess, valid_points

__all__ = ['MapBuilder']

_MERGE_EVERY = 16  # keyframes' points gathered before they are merged into the voxel map


class MapBuilder:
    """Collects keyframes and the merged map.

    Args:
        config: the config (``map`` and ``preprocess`` sections are used; all is stored).
        every: a keyframe every N-th offered scan instead of by distance and angle (0: off).
        source: where the scans came from (stored in the map).
    """

    def __init__(self, config: RelatoConfig, every: int = 0, source: str = '') -> None:
        if every < 0:
            raise DataError(f'every must be >= 0, got {every}')
        self.config = config.validate()
        self.every = int(every)
        self.source = source
        self._offered = 0
        self._poses: list[np.ndarray] = []
        self._contexts: list[np.ndarray] = []
        self._prepared: list[PreparedCloud] = []
        self._frames: list[int] = []
        self._pending: list[np.ndarray] = []
        self._map = np.zeros((0, 3))

    def __len__(self) -> int:
        return len(self._poses)

    def wants(self, pose: np.ndarray) -> bool:
        """Whether a scan at ``pose`` (map <- sensor) would become a keyframe now."""
        if not self._poses:
            return True
        if self.every:
            return self._offered % self.every == 0
        rot, trans = transform_errors(pose, self._poses[-1])
        m = self.config.map
        return trans >= m.keyframe_distance or rot >= m.keyframe_angle_deg

    def add(self, scan: np.ndarray, pose: np.ndarray, frame: int = -1) -> bool:
        """Offers one scan ``(N, 3+)`` (sensor frame) at ``pose`` ``(4, 4)`` map <- sensor.

        Returns:
            Whether it became a keyframe (a scan with too few valid points does not).
        """
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise DataError(f'a keyframe pose must be a finite (4, 4) matrix, got {pose.shape}')
        wanted = self.wants(pose)
        self._offered += 1
        if not wanted:
            return False
        pre = self.config.preprocess
        try:
            prepared = preprocess(scan, pre)
        except DataError:
            return False
        if len(prepared.refine_points) < self.config.verify.min_points:
            return False
        xyz = valid_points(scan, prepared.min_range, pre.max_range)
        self._poses.append(pose)
        self._contexts.append(scan_context(prepared.refine_points))
        self._prepared.append(prepared)
        self._frames.append(int(frame))
        self._pending.append(xyz @ pose[:3, :3].T + pose[:3, 3])
        if len(self._pending) >= _MERGE_EVERY:
            self._merge()
        return True

    def finish(self) -> MapData:
        """The map of the keyframes so far.

        Raises:
            DataError: no keyframe was added.
        """
        self._merge()
        if not self._poses:
            raise DataError('no keyframes: no scan had enough valid points')
        config: dict[str, Any] = self.config.to_dict()
        return MapData(
            map_points=self._map.astype(np.float32),
            kf_poses=np.stack(self._poses),
            kf_context=np.stack(self._contexts),
            kf_prepared=list(self._prepared),
            kf_frames=np.asarray(self._frames, np.int64),
            config=config,
            source=self.source,
        )

    def _merge(self) -> None:
        if not self._pending:
            return
        merged = np.concatenate([self._map, *self._pending])
        self._map = voxel_means(merged, self.config.map.voxel_size, origin=True)
        self._pending.clear()

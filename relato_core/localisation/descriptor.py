"""A rotation-invariant place descriptor: Scan Context (Kim and Kim, IROS 2018) and its ring key.

A scan is binned in a polar grid about the sensor (``RINGS`` rings out to ``MAX_RADIUS``,
``SECTORS`` sectors); each bin holds the highest point's height above the ground under the
sensor (the ground plane of :mod:`relato_core.geometry.ground`, so that sensors mounted at
other heights describe a place alike), counting only the points ``_LOW`` to ``_HIGH`` metres
over it: the ground (whose coverage follows the sensor's beams) and what only a wide vertical
field of view sees (an OS1-64's treetops, absent from an HDL-64E's map) are left out, so that
one place looks alike to different sensors. It is computed on the registrar's prepared cloud
(the refiner's voxel grid), which the map stores for every keyframe. A turn of the sensor
about z shifts the sectors circularly, so the ring key (each ring's occupied share and mean
height) does not change with yaw: the keyframes nearest by it are re-ranked by the Scan
Context distance minimised over the sector shifts, whose best shift is also a yaw estimate.
"""

from __future__ import annotations

import numpy as np

from relato_core.geometry.ground import ground_plane

__all__ = [
    'RINGS',
    'SECTORS',
    'MAX_RADIUS',
    'scan_context',
    'ring_key',
    'context_distance',
]

RINGS = 20
SECTORS = 60
MAX_RADIUS = 60.0  # m
_MIN_RADIUS = 1.0  # m; nearer points (the vehicle, the ground under it) are left out
_EMPTY = -1.0  # an empty bin (heights are clipped at 0: nothing is below the ground)
_SENSOR_HEIGHT = 1.73  # m; assumed where no ground plane is found
_LOW, _HIGH = 0.3, 2.5  # m over the ground: the band that is described


def scan_context(xyz: np.ndarray, seed: int = 0) -> np.ndarray:
    """The ``(RINGS, SECTORS)`` float32 Scan Context of a scan in its sensor frame (z up).

    Args:
        xyz: ``(N, 3+)`` metres; non-finite rows are ignored.
        seed: the ground fit's random stream (the descriptor is deterministic for a seed).
    """
    pts = np.asarray(xyz)[:, :3].astype(np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    r = np.hypot(pts[:, 0], pts[:, 1])
    keep = (r > _MIN_RADIUS) & (r < MAX_RADIUS)
    pts, r = pts[keep], r[keep]
    out = np.full((RINGS, SECTORS), _EMPTY, np.float32)
    if len(pts) == 0:
        return out
    plane = ground_plane(pts, np.random.default_rng(seed))
    if plane is None:
        height = pts[:, 2] + _SENSOR_HEIGHT
    else:
        a, b, c = plane
        height = pts[:, 2] - (a * pts[:, 0] + b * pts[:, 1] + c)
    band = height >= _LOW
    pts, r, height = pts[band], r[band], np.minimum(height[band], _HIGH)
    ring = np.minimum((r * (RINGS / MAX_RADIUS)).astype(np.intp), RINGS - 1)
    angle = np.arctan2(pts[:, 1], pts[:, 0]) + np.pi
    sector = np.minimum((angle * (SECTORS / (2 * np.pi))).astype(np.intp), SECTORS - 1)
    flat = out.reshape(-1)
    np.maximum.at(flat, ring * SECTORS + sector, height.astype(np.float32))
    return out


def ring_key(context: np.ndarray) -> np.ndarray:
    """The yaw-invariant key ``(2 * RINGS,)`` float32 of one Scan Context (or ``(K, 2R)`` of
    ``(K, R, S)``): each ring's occupied share, then its mean height (m / 10) over the bins."""
    ctx = np.asarray(context, np.float32)
    occupied = ctx >= 0.0
    share = occupied.mean(axis=-1)
    height = np.where(occupied, ctx, 0.0).mean(axis=-1) / 10.0
    return np.concatenate([share, height], axis=-1).astype(np.float32)


def context_distance(query: np.ndarray, contexts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scan Context distances of one query ``(R, S)`` to ``contexts (K, R, S)``, minimised
    over the circular sector shifts.

    The distance is the mean over the sectors occupied in either of ``1 - cos`` between their
    columns (empty bins count as height 0); the query's column ``j`` matched with the
    keyframe's ``j + s``: the query sensor is turned by ``s`` sectors from the keyframe's.

    Returns:
        ``(distance (K,), yaw (K,))``: the yaw (rad) of the query sensor in the keyframe's
        frame at the best shift.
    """
    q = np.clip(np.asarray(query, np.float32), 0.0, None)
    c = np.clip(np.asarray(contexts, np.float32), 0.0, None)
    if len(c) == 0:
        return np.zeros(0), np.zeros(0)
    qn = q / np.maximum(np.linalg.norm(q, axis=0, keepdims=True), 1e-6)
    cn = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-6)
    q_used = np.linalg.norm(q, axis=0) > 0
    c_used = np.linalg.norm(c, axis=1) > 0  # (K, S)
    # FFT over the sectors: for every shift s, sum_j cos(q[:, j], c[:, j + s]) at once
    fq = np.fft.rfft(qn, axis=1)
    fc = np.fft.rfft(cn, axis=2)
    corr = np.fft.irfft(np.conj(fq)[None] * fc, n=SECTORS, axis=2).sum(axis=1)  # (K, S)
    fu = np.fft.rfft(q_used.astype(np.float32))
    fcu = np.fft.rfft(c_used.astype(np.float32), axis=1)
    both = np.fft.irfft(np.conj(fu)[None] * fcu, n=SECTORS, axis=1)
    either = q_used.sum() + c_used.sum(axis=1)[:, None] - both
    dist = 1.0 - corr / np.maximum(either, 1.0)
    best = np.argmin(dist, axis=1)
    yaw = best * (2 * np.pi / SECTORS)
    yaw = np.where(yaw > np.pi, yaw - 2 * np.pi, yaw)
    return dist[np.arange(len(c)), best], yaw

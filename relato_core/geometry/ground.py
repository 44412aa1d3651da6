"""The ground plane under a LiDAR, and which points lie on it.

A spinning LiDAR on a vehicle or a robot sees the ground as rings centred on itself. The
network's yaw-variant features are taken about the sensor, and those rings tell it where the
sensor is in each cloud whatever the scene: matched ring to ring, they pull a translation
towards "the sensors at the same place" (docs/notes/2026-12-18-ground-out-of-the-input.md:
+0.33 m along travel on the
simulated HDL-64E's re-centred pass with them, +0.01 m without). The network's input therefore
leaves the ground out (``preprocess.ground``); the refiner's cloud keeps it (it holds z, roll
and pitch).

:func:`ground_plane` fits one plane by RANSAC to the lower half of the points within
``radius`` (horizontally) of the sensor, keeping only planes whose normal is within
``max_tilt_deg`` of the sensor's z axis and which pass below the sensor, then refines it by
least squares on its inliers. :func:`ground_mask` marks the points less than ``above`` over it
(and everything under it). No plane (a tilted hand-held sensor, a cloud with no floor) marks
nothing: the cloud is used whole. Deterministic for a given ``rng``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ['GroundPlane', 'ground_mask', 'ground_plane']

GroundPlane = tuple[float, float, float]  # z = a x + b y + c in the sensor frame


def ground_plane(
    xyz: np.ndarray,
    rng: np.random.Generator,
    *,
    radius: float = 30.0,
    max_tilt_deg: float = 15.0,
    inlier: float = 0.15,
    trials: int = 48,
    sample: int = 2000,
    min_inliers: int = 50,
) -> GroundPlane | None:
    """The ground plane ``(a, b, c)`` (``z = a x + b y + c``) of a cloud in its sensor frame.

    Args:
        xyz: ``(N, 3)`` metres, sensor frame (z up).
        rng: drawn from for the sample and the RANSAC triples.
        radius: m; only points this near (horizontally) are fitted (the ground nearby is
            densest and flattest).
        max_tilt_deg: planes tilted more than this from horizontal are not ground.
        inlier: m; RANSAC's inlier band.
        trials: RANSAC triples.
        sample: at most this many of the lower points are fitted.
        min_inliers: fewer inliers than this: no plane.

    Returns:
        The plane, or ``None`` when none is found (too few points, nothing level under the
        sensor).
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3 or len(xyz) < min_inliers:
        return None
    pts = xyz[:: max(1, len(xyz) // (4 * sample)), :3]  # every k-th, ~4x the sample
    x, y = pts[:, 0], pts[:, 1]
    near = pts[x * x + y * y < radius * radius]
    if len(near) < 2 * min_inliers:
        return None
    low = near[near[:, 2] <= np.median(near[:, 2])].astype(np.float64)
    if len(low) > sample:
        low = low[:: len(low) // sample + 1]
    if len(low) < min_inliers:
        return None
    tri = low[rng.integers(0, len(low), (trials, 3))]  # (T, 3 points, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-9
    normal[ok] /= length[ok, None]
    normal *= np.where(normal[:, 2:3] < 0.0, -1.0, 1.0)
    ok &= normal[:, 2] >= math.cos(math.radians(max_tilt_deg))
    if not ok.any():
        return None
    normal, tri = normal[ok], tri[ok]
    offset = -np.einsum('ij,ij->i', normal, tri[:, 0])
    counts = (np.abs(low @ normal.T + offset) < inlier).sum(axis=0)
    best = int(np.argmax(counts))
    if counts[best] < min_inliers:
        return None
    inl = low[np.abs(low @ normal[best] + offset[best]) < inlier]
    design = np.column_stack([inl[:, 0], inl[:, 1], np.ones(len(inl))])
    a, b, c = np.linalg.lstsq(design, inl[:, 2], rcond=None)[0]
    if math.hypot(a, b) > math.tan(math.radians(max_tilt_deg)) or c >= 0.0:
        return None  # refined off level, or not under the sensor (a table top, a ceiling)
    return float(a), float(b), float(c)


def ground_mask(xyz: np.ndarray, plane: GroundPlane | None, above: float = 0.25) -> np.ndarray:
    """``(N,)`` bool: the points of ``xyz (N, 3+)`` under ``above`` m over ``plane`` (all False
    without a plane)."""
    if plane is None:
        return np.zeros(len(xyz), dtype=bool)
    a, b, c = plane
    return xyz[:, 2] - (a * xyz[:, 0] + b * xyz[:, 1] + c) < above

"""Training augmentation: source yaw, roll/pitch jitter, sensor noise, point dropout.

Augmenting the source by a rigid ``A`` changes the ground truth ``T_tgt_src`` into
``T @ inv(A)``; augmenting the target by ``B`` turns it into ``B @ T``.
"""

from __future__ import annotations

import numpy as np

__all__ = ['random_rotation', 'dropout', 'jitter', 'augment_pair', 'swap', 'recentre']


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def random_rotation(rng: np.random.Generator, yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """A ``(4, 4)`` rotation: yaw in ``±yaw_deg``, roll and pitch in ``±tilt_deg``."""
    yaw = np.deg2rad(rng.uniform(-yaw_deg, yaw_deg))
    roll, pitch = np.deg2rad(rng.uniform(-tilt_deg, tilt_deg, size=2))
    T = np.eye(4)
    T[:3, :3] = _rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll)
    return T


def dropout(points: np.ndarray, share: float, rng: np.random.Generator) -> np.ndarray:
    """Drops about ``share`` of the rows of ``points (N, C)`` at random."""
    if share <= 0.0:
        return points
    return points[rng.random(len(points)) >= share]


def jitter(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Adds isotropic Gaussian noise of ``sigma`` metres to ``points (N, 3)``."""
    if sigma <= 0.0:
        return points
    return (points + rng.normal(0.0, sigma, size=points.shape)).astype(points.dtype)


def swap(
    src: np.ndarray, tgt: np.ndarray, T: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exchanges the roles of source and target (``T -> inv(T)``)."""
    return tgt, src, np.linalg.inv(T)


def augment_pair(
    src: np.ndarray,
    tgt: np.ndarray,
    T: np.ndarray,
    rng: np.random.Generator,
    yaw_deg: float,
    tilt_deg: float,
    noise: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random rigid motion of the source (yaw + tilt), a tilt of the target, noise on both.

    Args:
        src: ``(N, 3)`` source points (metres).
        tgt: ``(N, 3)`` target points.
        T: ``(4, 4)`` ground truth ``T_tgt_src``.
        rng: random generator.
        yaw_deg: source yaw range (±).
        tilt_deg: roll/pitch range (±) for both clouds.
        noise: Gaussian sigma (m).

    Returns:
        ``(src', tgt', T')`` with ``T' = B @ T @ inv(A)``.
    """
    A = random_rotation(rng, yaw_deg, tilt_deg)
    B = random_rotation(rng, 0.0, tilt_deg)
    src_a = (src @ A[:3, :3].T).astype(np.float32)
    tgt_b = (tgt @ B[:3, :3].T).astype(np.float32)
    T_new = B @ T @ np.linalg.inv(A)
    return jitter(src_a, noise, rng), jitter(tgt_b, noise, rng), T_new


def recentre(src: np.ndarray, T: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray]:
    """Moves the source ``share`` of the way towards the target (translation only).

    What a second inference pass sees (:attr:`ModelConfig.iterations`): the source cloud
    shifted by ``share * R^T t`` so that its coordinates are close to the target's, observed
    from its own viewpoint. ``share = 1`` leaves a pure rotation.

    Returns:
        ``(src', T')`` with ``T' = T @ inv(M)``.
    """
    M = np.eye(4)
    M[:3, 3] = share * (T[:3, :3].T @ T[:3, 3])
    return (src + M[:3, 3]).astype(src.dtype), T @ np.linalg.inv(M)

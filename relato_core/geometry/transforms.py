"""Rigid transforms as ``(..., 4, 4)`` homogeneous matrices, numpy or torch.

Convention (written once): a transform ``T_a_b`` maps coordinates in frame ``b`` into frame
``a``, ``q = p @ R.T + t`` and ``T_a_c = T_a_b @ T_b_c``. Every function takes numpy arrays
(any float dtype; the result is float64 numpy) or torch tensors (the result keeps the input's
dtype and device), with arbitrary leading batch dimensions. The computation itself is written
once, in torch; numpy inputs are wrapped without copying where possible.

Euler angles follow ROS (REP 103): ``xyzrpy = (x, y, z, roll, pitch, yaw)`` with fixed-axis
roll about x, then pitch about y, then yaw about z, i.e. ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
Quaternions are in ROS order ``(x, y, z, w)``, unit norm, with ``w >= 0``.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
import torch

from relato_core.errors import DataError

__all__ = [
    'make_transform',
    'apply_transform',
    'inverse_transform',
    'compose',
    'rot_z',
    'xyzrpy_to_transform',
    'transform_to_xyzrpy',
    'quaternion_from_matrix',
    'matrix_from_quaternion',
]

Array = TypeVar('Array', np.ndarray, torch.Tensor)

# Below this value of cos(pitch) the roll/yaw split is ambiguous (gimbal lock): roll is set to 0.
_GIMBAL_EPS = 1e-9


def _as_torch(x: Any, like: torch.Tensor | None = None) -> tuple[torch.Tensor, bool]:
    """Return ``(tensor, was_numpy)``; numpy (and python scalars) become float64 tensors."""
    if isinstance(x, torch.Tensor):
        if like is not None:
            x = x.to(dtype=like.dtype, device=like.device)
        return x, False
    arr = np.asarray(x, dtype=np.float64)
    if not (arr.flags.c_contiguous and arr.flags.writeable):
        arr = arr.copy()  # (not np.ascontiguousarray: it turns 0-d arrays into 1-d)
    t = torch.from_numpy(arr)
    if like is not None:
        t = t.to(dtype=like.dtype, device=like.device)
        return t, False
    return t, True


def _out(x: torch.Tensor, was_numpy: bool) -> Any:
    return x.detach().cpu().numpy() if was_numpy else x


def _check_shape(x: torch.Tensor, tail: tuple[int, ...], name: str) -> None:
    if x.shape[x.dim() - len(tail) :] != torch.Size(tail) or x.dim() < len(tail):
        raise DataError(
            f'{name} must have shape (..., {", ".join(map(str, tail))}), got {tuple(x.shape)}'
        )


def make_transform(R: Array, t: Array) -> Array:
    """Assemble homogeneous transforms.

    Args:
        R: rotations ``(..., 3, 3)``.
        t: translations ``(..., 3)`` (broadcast against ``R``'s batch dimensions).

    Returns:
        ``(..., 4, 4)`` transforms ``[[R, t], [0, 1]]``.
    """
    if isinstance(R, torch.Tensor) or isinstance(t, torch.Tensor):
        ref = R if isinstance(R, torch.Tensor) else t
        R_, _ = _as_torch(R, ref)
        t_, _ = _as_torch(t, ref)
        was_numpy = False
    else:
        R_, was_numpy = _as_torch(R)
        t_, _ = _as_torch(t)
    _check_shape(R_, (3, 3), 'R')
    _check_shape(t_, (3,), 't')
    batch = torch.broadcast_shapes(R_.shape[:-2], t_.shape[:-1])
    T = torch.zeros(*batch, 4, 4, dtype=R_.dtype, device=R_.device)
    T[..., :3, :3] = R_
    T[..., :3, 3] = t_
    T[..., 3, 3] = 1.0
    return _out(T, was_numpy)


def apply_transform(points: Array, T: Array) -> Array:
    """Map points with ``q = p @ R.T + t``.

    Args:
        points: ``(..., N, 3)``; extra columns ``(..., N, C>3)`` are passed through unchanged.
        T: ``(..., 4, 4)``, batch dimensions broadcast against those of ``points``.

    Returns:
        Transformed points, same shape as ``points`` (float64 for numpy input; torch keeps the
        points' dtype and device).
    """
    if isinstance(points, torch.Tensor):
        p, was_numpy = points, False
        T_, _ = _as_torch(T, p)
    else:
        p, was_numpy = _as_torch(points)
        T_, _ = _as_torch(T, p)
    if p.dim() < 2 or p.shape[-1] < 3:
        raise DataError(f'points must have shape (..., N, >=3), got {tuple(p.shape)}')
    _check_shape(T_, (4, 4), 'T')
    R = T_[..., :3, :3]
    t = T_[..., None, :3, 3]
    q = p[..., :3] @ R.transpose(-1, -2) + t
    if p.shape[-1] > 3:
        rest = p[..., 3:].expand(*q.shape[:-1], p.shape[-1] - 3)
        q = torch.cat([q, rest], dim=-1)
    return _out(q, was_numpy)


def inverse_transform(T: Array) -> Array:
    """Invert rigid transforms: ``T_b_a`` from ``T_a_b``.

    Args:
        T: ``(..., 4, 4)`` rigid transforms.

    Returns:
        ``(..., 4, 4)`` inverses ``[[R.T, -R.T t], [0, 1]]``.
    """
    T_, was_numpy = _as_torch(T)
    _check_shape(T_, (4, 4), 'T')
    Rt = T_[..., :3, :3].transpose(-1, -2)
    t = -(Rt @ T_[..., :3, 3:4])[..., 0]
    return _out(make_transform(Rt, t), was_numpy)


def compose(T_ab: Array, T_bc: Array) -> Array:
    """Compose transforms: ``T_a_c = T_a_b @ T_b_c``.

    Args:
        T_ab: ``(..., 4, 4)``.
        T_bc: ``(..., 4, 4)``, batch dimensions broadcast.

    Returns:
        ``(..., 4, 4)``.
    """
    if isinstance(T_ab, torch.Tensor) or isinstance(T_bc, torch.Tensor):
        ref = T_ab if isinstance(T_ab, torch.Tensor) else T_bc
        a, _ = _as_torch(T_ab, ref)
        b, _ = _as_torch(T_bc, ref)
        was_numpy = False
    else:
        a, was_numpy = _as_torch(T_ab)
        b, _ = _as_torch(T_bc)
    _check_shape(a, (4, 4), 'T_ab')
    _check_shape(b, (4, 4), 'T_bc')
    return _out(a @ b, was_numpy)


def _rot_xyz(roll: torch.Tensor, pitch: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` as ``(..., 3, 3)``."""
    cr, sr = torch.cos(roll), torch.sin(roll)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def rot_z(angle_rad: float | np.ndarray | torch.Tensor) -> Any:
    """Rotation about z as a homogeneous transform.

    Args:
        angle_rad: a scalar or an array/tensor of angles ``(...)`` in radians.

    Returns:
        ``(4, 4)`` float64 numpy for a python/numpy scalar, ``(..., 4, 4)`` for arrays, torch
        (same dtype/device) for a torch input.
    """
    a, was_numpy = _as_torch(angle_rad)
    zero = torch.zeros_like(a)
    R = _rot_xyz(zero, zero, a)
    T = make_transform(R, torch.zeros(*a.shape, 3, dtype=a.dtype, device=a.device))
    return _out(T, was_numpy)


def xyzrpy_to_transform(v: Array) -> Array:
    """Transform from ``(x, y, z, roll, pitch, yaw)`` (ROS fixed-axis convention).

    Args:
        v: ``(..., 6)``, angles in radians.

    Returns:
        ``(..., 4, 4)`` with ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    v_, was_numpy = _as_torch(v)
    _check_shape(v_, (6,), 'v')
    R = _rot_xyz(v_[..., 3], v_[..., 4], v_[..., 5])
    return _out(make_transform(R, v_[..., :3]), was_numpy)


def transform_to_xyzrpy(T: Array) -> Array:
    """``(x, y, z, roll, pitch, yaw)`` of transforms (inverse of :func:`xyzrpy_to_transform`).

    Pitch lies in ``[-pi/2, pi/2]``, roll and yaw in ``(-pi, pi]``. At gimbal lock
    (``|pitch| = pi/2``) roll is set to 0 and the whole rotation about z goes into yaw, so the
    returned angles still reproduce the matrix.

    Args:
        T: ``(..., 4, 4)``.

    Returns:
        ``(..., 6)``.
    """
    T_, was_numpy = _as_torch(T)
    _check_shape(T_, (4, 4), 'T')
    R = T_[..., :3, :3]
    cp = torch.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    pitch = torch.atan2(-R[..., 2, 0], cp)
    locked = cp < _GIMBAL_EPS
    roll = torch.where(locked, torch.zeros_like(cp), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    yaw = torch.where(
        locked,
        torch.atan2(-R[..., 0, 1], R[..., 1, 1]),
        torch.atan2(R[..., 1, 0], R[..., 0, 0]),
    )
    out = torch.cat([T_[..., :3, 3], torch.stack([roll, pitch, yaw], dim=-1)], dim=-1)
    return _out(out, was_numpy)


def quaternion_from_matrix(R: Array) -> Array:
    """Unit quaternions ``(x, y, z, w)`` of rotation matrices.

    Robust everywhere, including rotations near 180 degrees: the quaternion is computed from
    whichever of ``w, x, y, z`` is largest (Shepperd's method), then normalised and given
    ``w >= 0``.

    Args:
        R: ``(..., 3, 3)`` rotations or ``(..., 4, 4)`` transforms (the rotation block is used).

    Returns:
        ``(..., 4)`` in ROS order ``(x, y, z, w)``.
    """
    if not isinstance(R, torch.Tensor):
        return _quaternion_from_matrix_numpy(np.asarray(R, dtype=np.float64))
    R_, was_numpy = _as_torch(R)
    if R_.shape[-2:] == (4, 4):
        R_ = R_[..., :3, :3]
    _check_shape(R_, (3, 3), 'R')
    m00, m01, m02 = R_[..., 0, 0], R_[..., 0, 1], R_[..., 0, 2]
    m10, m11, m12 = R_[..., 1, 0], R_[..., 1, 1], R_[..., 1, 2]
    m20, m21, m22 = R_[..., 2, 0], R_[..., 2, 1], R_[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    sq = torch.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    q_abs = torch.sqrt(torch.clamp(sq, min=0.0))  # 2 * |(w, x, y, z)|
    # Row i: 4 * q_i * (w, x, y, z); divide by 4 * q_i = 2 * q_abs_i.
    cand = torch.stack(
        [
            torch.stack([sq[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, sq[..., 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, sq[..., 2], m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, sq[..., 3]], dim=-1),
        ],
        dim=-2,
    )
    cand = cand / (2.0 * torch.clamp(q_abs, min=0.1))[..., None]
    best = q_abs.argmax(dim=-1)
    idx = best[..., None, None].expand(*best.shape, 1, 4)
    wxyz = torch.gather(cand, -2, idx)[..., 0, :]
    wxyz = wxyz / torch.linalg.vector_norm(wxyz, dim=-1, keepdim=True)
    wxyz = torch.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    return _out(wxyz[..., [1, 2, 3, 0]], was_numpy)


def _quaternion_from_matrix_numpy(R: np.ndarray) -> np.ndarray:
    """:func:`quaternion_from_matrix` for numpy input, in numpy.

    The node converts one pose per message: thirty tiny torch calls each hand the GIL back
    and wait to get it again while another thread runs (the executor), numpy's do not.
    """
    if R.shape[-2:] == (4, 4):
        R = R[..., :3, :3]
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise DataError(f'R must have shape (..., 3, 3), got {tuple(R.shape)}')
    m = R
    sq = np.stack(
        [
            1.0 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
            1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1.0 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1.0 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        axis=-1,
    )
    q_abs = np.sqrt(np.clip(sq, 0.0, None))
    a, b, c = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    d, e, f = m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]
    cand = np.stack(
        [
            np.stack([sq[..., 0], a, b, c], axis=-1),
            np.stack([a, sq[..., 1], d, e], axis=-1),
            np.stack([b, d, sq[..., 2], f], axis=-1),
            np.stack([c, e, f, sq[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    cand = cand / (2.0 * np.clip(q_abs, 0.1, None))[..., None]
    best = q_abs.argmax(axis=-1)
    wxyz = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    wxyz = wxyz / np.linalg.norm(wxyz, axis=-1, keepdims=True)
    wxyz = np.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    return wxyz[..., [1, 2, 3, 0]]


def matrix_from_quaternion(q: Array) -> Array:
    """Rotation matrices of quaternions ``(x, y, z, w)`` (normalised first).

    Args:
        q: ``(..., 4)`` in ROS order ``(x, y, z, w)``, non-zero.

    Returns:
        ``(..., 3, 3)`` rotations.
    """
    q_, was_numpy = _as_torch(q)
    _check_shape(q_, (4,), 'q')
    norm = torch.linalg.vector_norm(q_, dim=-1, keepdim=True)
    if bool((norm == 0).any()):
        raise DataError('matrix_from_quaternion: zero quaternion')
    x, y, z, w = (q_ / norm).unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    R = torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)
    return _out(R, was_numpy)

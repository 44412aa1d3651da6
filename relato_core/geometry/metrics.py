"""The paper's registration errors: rotation error (degrees) and translation error (metres).

``RE = arccos(clip((tr(R_gt^T R) - 1) / 2, -1, 1))`` in degrees, ``TE = ||t - t_gt||``. numpy in
-> float64 numpy out; torch in -> torch out (dtype/device kept). Batched over leading dims.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from relato_core.errors import DataError

__all__ = ['rotation_error_deg', 'translation_error', 'transform_errors']


def _pair(a: Any, b: Any) -> tuple[Any, Any, bool]:
    """Both as torch or both as float64 numpy; returns ``(a, b, is_torch)``."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        ref = a if isinstance(a, torch.Tensor) else b
        a = torch.as_tensor(a, dtype=ref.dtype, device=ref.device)
        b = torch.as_tensor(b, dtype=ref.dtype, device=ref.device)
        return a, b, True
    return np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), False


def _rotation_block(R: Any, name: str) -> Any:
    if R.shape[-2:] == (4, 4):
        return R[..., :3, :3]
    if R.shape[-2:] != (3, 3):
        raise DataError(f'{name} must be (..., 3, 3) or (..., 4, 4), got {tuple(R.shape)}')
    return R


def rotation_error_deg(R_pred: Any, R_gt: Any) -> Any:
    """Geodesic rotation error in degrees.

    Args:
        R_pred: ``(..., 3, 3)`` rotations or ``(..., 4, 4)`` transforms.
        R_gt: same shape (batch dimensions broadcast).

    Returns:
        ``(...)`` errors in ``[0, 180]`` degrees.
    """
    a, b, is_torch = _pair(R_pred, R_gt)
    a = _rotation_block(a, 'R_pred')
    b = _rotation_block(b, 'R_gt')
    trace = (a * b).sum((-1, -2))  # tr(R_gt^T R_pred)
    if is_torch:
        cos = torch.clamp((trace - 1.0) / 2.0, -1.0, 1.0)
        return torch.rad2deg(torch.arccos(cos))
    cos = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def translation_error(t_pred: Any, t_gt: Any) -> Any:
    """Euclidean translation error.

    Args:
        t_pred: ``(..., 3)`` translations or ``(..., 4, 4)`` transforms.
        t_gt: same shape (batch dimensions broadcast).

    Returns:
        ``(...)`` errors in the input's unit (metres).
    """
    a, b, is_torch = _pair(t_pred, t_gt)
    if a.shape[-2:] == (4, 4):
        a = a[..., :3, 3]
    if b.shape[-2:] == (4, 4):
        b = b[..., :3, 3]
    if a.shape[-1] != 3 or b.shape[-1] != 3:
        raise DataError(f'translations must be (..., 3), got {tuple(a.shape)}, {tuple(b.shape)}')
    if is_torch:
        return torch.linalg.vector_norm(a - b, dim=-1)
    return np.linalg.norm(a - b, axis=-1)


def transform_errors(T_pred: Any, T_gt: Any) -> tuple[Any, Any]:
    """``(RE in degrees, TE in metres)`` of transforms.

    Args:
        T_pred: ``(..., 4, 4)``.
        T_gt: ``(..., 4, 4)``.

    Returns:
        ``(re_deg (...), te_m (...))``.
    """
    a, b, _ = _pair(T_pred, T_gt)
    if a.shape[-2:] != (4, 4) or b.shape[-2:] != (4, 4):
        raise DataError(f'transforms must be (..., 4, 4), got {tuple(a.shape)}, {tuple(b.shape)}')
    return rotation_error_deg(a, b), translation_error(a, b)

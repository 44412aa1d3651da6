"""Weighted Procrustes (Kabsch): the rigid transform that best aligns weighted correspondences.

Solves ``min_{R, t} sum_i w_i ||R src_i + t - tgt_i||^2`` in closed form, batched, in float64,
on the inputs' device. The result maps source coordinates into the target frame (``T_tgt_src``,
``tgt ~ src @ R.T + t``).

Gradients: the rotation is the (reflection-corrected) orthogonal polar factor ``U D V^T`` of the
weighted cross-covariance ``H = U S V^T``. Its exact derivative involves only
``1 / (s_i + s_j)`` (with the sign of the last singular value folded in), not the
``1 / (s_i^2 - s_j^2)`` terms of a generic SVD backward, so repeated singular values (e.g. an
isotropic point set) do not make gradients explode. The custom backward below implements that
derivative with the denominators regularised as ``l / (l^2 + eps)``, which keeps gradients
finite even when the rotation is genuinely undetermined (collinear points, all-zero weights).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from relato_core.errors import DataError

__all__ = ['weighted_procrustes', 'WeightedProcrustes']


class _PolarRotation(torch.autograd.Function):
    """``R = U diag(1, 1, det(U V^T)) V^T`` for ``H = U S V^T`` with a gradient-safe backward."""

    @staticmethod
    def forward(ctx, H: torch.Tensor, eps_rel: float):  # noqa: D102
        U, S, Vh = torch.linalg.svd(H)
        d = torch.sign(torch.linalg.det(U @ Vh))
        d = torch.where(d == 0, torch.ones_like(d), d)
        Ud = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], dim=-1)
        Sd = torch.cat([S[..., :2], S[..., 2:] * d[..., None]], dim=-1)
        R = Ud @ Vh
        ctx.save_for_backward(Ud, Sd, Vh)
        ctx.mark_non_differentiable(Sd)
        ctx.eps_rel = eps_rel
        return R, Sd

    @staticmethod
    def backward(ctx, grad_R: torch.Tensor, grad_S: torch.Tensor):  # noqa: D102
        Ud, Sd, Vh = ctx.saved_tensors
        V = Vh.transpose(-1, -2)
        lam = Sd[..., :, None] + Sd[..., None, :]  # (B, 3, 3): s_i + s_j
        eps = ctx.eps_rel * (Sd[..., :1, None].abs() ** 2) + 1e-300
        K = lam / (lam * lam + eps)
        K = K * (1.0 - torch.eye(3, dtype=K.dtype, device=K.device))
        M = Ud.transpose(-1, -2) @ grad_R @ V
        grad_H = Ud @ (K * (M - M.transpose(-1, -2))) @ Vh
        # grad_S (the signed singular values are returned only for validity checks) is ignored.
        return grad_H, None


def _check_shapes(src: torch.Tensor, tgt: torch.Tensor, weights: torch.Tensor | None) -> None:
    if src.dim() != 3 or src.shape[-1] != 3 or tgt.shape != src.shape:
        raise DataError(
            f'weighted_procrustes: src and tgt must both be (B, N, 3), got {tuple(src.shape)} '
            f'and {tuple(tgt.shape)}'
        )
    B, N, _ = src.shape
    if weights is not None and weights.shape != (B, N):
        raise DataError(
            f'weighted_procrustes: weights must be ({B}, {N}), got {tuple(weights.shape)}'
        )


def _cleaned(
    src: torch.Tensor, tgt: torch.Tensor, weights: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """float64 ``(p, q, w, ok)``: non-finite points zeroed, their weights and those that are
    negative or not finite set to zero; ``ok``: the correspondences that count."""
    B, N, _ = src.shape
    p = src.to(torch.float64)
    q = tgt.to(torch.float64)
    if weights is None:
        w = torch.ones(B, N, dtype=torch.float64, device=src.device)
    else:
        w = weights.to(device=src.device, dtype=torch.float64)
    finite = torch.isfinite(p).all(-1) & torch.isfinite(q).all(-1)
    ok = finite & torch.isfinite(w) & (w > 0)
    w = torch.where(ok, w, torch.zeros_like(w))
    p = torch.where(finite[..., None], p, torch.zeros_like(p))
    q = torch.where(finite[..., None], q, torch.zeros_like(q))
    return p, q, w, ok


def weighted_procrustes(
    src: torch.Tensor,
    tgt: torch.Tensor,
    weights: torch.Tensor | None = None,
    *,
    rank_tol: float = 1e-6,
    min_points: int = 3,
    eps_rel: float = 1e-12,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid transform ``T_tgt_src`` minimising the weighted squared residuals.

    Weights that are negative, NaN or infinite count as zero; so do correspondences with a
    non-finite coordinate. Degenerate problems (all weights zero, fewer than ``min_points``
    positive weights, collinear or coincident points, a rotation that is not unique) give
    ``valid = False`` and a finite transform: the identity when no weight is positive, else the
    best translation with ``R = I`` (``t = mean_w(tgt) - mean_w(src)``).

    Args:
        src: ``(B, N, 3)`` source points (or ``(N, 3)``, then outputs are unbatched).
        tgt: ``(B, N, 3)`` corresponding target points.
        weights: ``(B, N)`` non-negative weights, or None for uniform weights.
        rank_tol: the problem is degenerate when the two smallest (sign-corrected) singular
            values of the cross-covariance sum to less than ``rank_tol`` times the largest.
        min_points: minimum number of positive weights.
        eps_rel: regularisation of the backward denominators, relative to ``s_max^2``.

    Returns:
        ``T`` ``(B, 4, 4)`` in the dtype of ``src`` (float64 inside), and ``valid`` ``(B,)``
        bool.

    Raises:
        DataError: on mismatching shapes.
    """
    unbatched = src.dim() == 2
    if unbatched:
        src, tgt = src[None], tgt[None]
        weights = None if weights is None else weights[None]
    _check_shapes(src, tgt, weights)
    B = src.shape[0]
    out_dtype = src.dtype if src.is_floating_point() else torch.float32
    if not torch.is_grad_enabled() and src.device.type == 'cpu':
        T, valid = _procrustes_numpy(src, tgt, weights, rank_tol, min_points)
        T = T.to(out_dtype)
        return (T[0], valid[0]) if unbatched else (T, valid)
    p, q, w, ok = _cleaned(src, tgt, weights)

    w_sum = w.sum(-1, keepdim=True)  # (B, 1)
    has_weight = w_sum[..., 0] > 0
    wn = w / w_sum.clamp_min(torch.finfo(torch.float64).tiny)  # (B, N), sums to 1 (or 0)
    mu_p = (wn[..., None] * p).sum(1)  # (B, 3)
    mu_q = (wn[..., None] * q).sum(1)  # (B, 3)
    pc = p - mu_p[:, None]
    qc = q - mu_q[:, None]
    H = (wn[..., None] * pc).transpose(1, 2) @ qc  # (B, 3, 3) = sum w p q^T
    # R maps src to tgt: R = V D U^T for H = U S V^T; equivalently the polar factor of H^T.
    R, Sd = _PolarRotation.apply(H.transpose(1, 2), eps_rel)

    s_max = Sd[..., 0]
    rank_ok = (Sd[..., 1] + Sd[..., 2]) > rank_tol * s_max
    count_ok = ok.sum(-1) >= min_points
    valid = has_weight & count_ok & rank_ok & (s_max > 0) & torch.isfinite(R).all((-1, -2))

    eye = torch.eye(3, dtype=torch.float64, device=src.device).expand(B, 3, 3)
    R = torch.where(valid[:, None, None], R, eye)
    t = mu_q - (R @ mu_p[..., None])[..., 0]
    t = torch.where(has_weight[:, None], t, torch.zeros_like(t))
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=src.device)
    T = torch.cat([torch.cat([R, t[..., None]], dim=-1), bottom.expand(B, 1, 4)], dim=1)
    T = T.to(out_dtype)
    if unbatched:
        return T[0], valid[0]
    return T, valid


def _procrustes_numpy(
    src: torch.Tensor,
    tgt: torch.Tensor,
    weights: torch.Tensor | None,
    rank_tol: float,
    min_points: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`weighted_procrustes` without autograd, on the CPU: the same steps in numpy
    float64 (~60 tiny torch calls cost ~0.25 ms a solve; a match makes ~8 of them)."""
    p = src.detach().numpy().astype(np.float64)
    q = tgt.detach().numpy().astype(np.float64)
    B, N, _ = p.shape
    w = np.ones((B, N)) if weights is None else weights.detach().numpy().astype(np.float64)
    finite = np.isfinite(p).all(-1) & np.isfinite(q).all(-1)
    with np.errstate(invalid='ignore'):
        ok = finite & np.isfinite(w) & (w > 0)
    w = np.where(ok, w, 0.0)
    p = np.where(finite[..., None], p, 0.0)
    q = np.where(finite[..., None], q, 0.0)
    w_sum = w.sum(-1, keepdims=True)
    has_weight = w_sum[:, 0] > 0
    wn = w / np.maximum(w_sum, np.finfo(np.float64).tiny)
    mu_p = np.einsum('bn,bnc->bc', wn, p)
    mu_q = np.einsum('bn,bnc->bc', wn, q)
    H = np.einsum('bn,bni,bnj->bij', wn, p - mu_p[:, None], q - mu_q[:, None])
    U, S, Vh = np.linalg.svd(np.swapaxes(H, 1, 2))  # the polar factor of H^T, as above
    d = np.sign(np.linalg.det(U @ Vh))
    d = np.where(d == 0, 1.0, d)
    U[..., 2] *= d[:, None]
    S[..., 2] *= d
    R = U @ Vh
    rank_ok = (S[:, 1] + S[:, 2]) > rank_tol * S[:, 0]
    count_ok = ok.sum(-1) >= min_points
    valid = has_weight & count_ok & rank_ok & (S[:, 0] > 0) & np.isfinite(R).all((-1, -2))
    R = np.where(valid[:, None, None], R, np.eye(3))
    t = mu_q - np.einsum('bij,bj->bi', R, mu_p)
    t = np.where(has_weight[:, None], t, 0.0)
    T = np.zeros((B, 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
    return torch.from_numpy(T), torch.from_numpy(valid)


class WeightedProcrustes(nn.Module):
    """Module wrapper of :func:`weighted_procrustes` (no parameters).

    Args:
        weight_thresh: weights at or below this value are set to zero before solving.
        rank_tol: see :func:`weighted_procrustes`.
        min_points: see :func:`weighted_procrustes`.
    """

    def __init__(self, weight_thresh: float = 0.0, rank_tol: float = 1e-6, min_points: int = 3):
        super().__init__()
        self.weight_thresh = float(weight_thresh)
        self.rank_tol = float(rank_tol)
        self.min_points = int(min_points)

    def forward(
        self, src: torch.Tensor, tgt: torch.Tensor, weights: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(T (B, 4, 4), valid (B,))`` from ``src, tgt (B, N, 3)`` and ``weights (B, N)``."""
        if weights is not None and self.weight_thresh > 0:
            weights = torch.where(weights > self.weight_thresh, weights, torch.zeros_like(weights))
        return weighted_procrustes(
            src, tgt, weights, rank_tol=self.rank_tol, min_points=self.min_points
        )

"""Training losses: the paper's pose loss and our per-point correspondence terms.

Paper: ``L = lambda (L_rot + L_trans)_coarse + (1 - lambda) (L_rot + L_trans)_refined`` with
``L_rot = ||R_gt^T R - I||_F`` and ``L_trans = ||t_gt - t|| / trans_loss_scale`` (metres / 10
by default). Ours adds, from the same ground-truth pose: a cross-entropy of each pooled source
point's similarity row toward the target point nearest its gt-transformed position (and the
symmetric column term), counted where that neighbour lies within ``corr_distance``; and, for
the denoising, the distance (m) of each relocated point to the gt position of its matched
target point, counted where that position is within ``refine_corr_distance`` of the point.
With ``refinement: 'local'`` the denoising term is instead the distance of each re-matched
target ``y*`` to the gt position ``T_gt x'`` of its source point, counted where a target
decoder point lies within ``refine_corr_distance`` of that position (it is visible in both).
"""

from __future__ import annotations

import torch

from relato_core.geometry import knn
from relato_lab.train_config import TrainingConfig

__all__ = [
    'pose_loss', 'correspondence_loss', 'refinement_loss', 'rematch_loss', 'total_loss'
]  # fmt: skip


def _apply(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def _inverse(T: torch.Tensor) -> torch.Tensor:
    R = T[:, :3, :3].transpose(1, 2)
    out = torch.zeros_like(T)
    out[:, :3, :3] = R
    out[:, :3, 3] = -(R @ T[:, :3, 3:]).squeeze(-1)
    out[:, 3, 3] = 1.0
    return out


def pose_loss(
    T: torch.Tensor, T_gt: torch.Tensor, trans_scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(L_rot, L_trans)`` batch means for ``(B, 4, 4)`` predictions and ground truths."""
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    rot = torch.linalg.norm(T_gt[:, :3, :3].transpose(1, 2) @ T[:, :3, :3] - eye, dim=(1, 2))
    trans = torch.linalg.norm(T_gt[:, :3, 3] - T[:, :3, 3], dim=-1) / trans_scale
    return rot.mean(), trans.mean()


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per pair the mean over its counted points, then the mean over the batch ``(B, M)``.

    Every pair weighs the same whatever its overlap, so the loss of a batch is the mean of its
    pairs' losses: split across processes (DDP averages their gradients) it is unchanged.
    """
    per_pair = (x * mask).sum(dim=1) / mask.sum(dim=1).clamp_min(1)
    return per_pair.mean()


def correspondence_loss(
    logits: torch.Tensor,
    src_pooled: torch.Tensor,
    tgt_pooled: torch.Tensor,
    T_gt: torch.Tensor,
    max_distance: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy of similarity rows and columns toward the gt nearest neighbours.

    Args:
        logits: ``(B, M, M)`` similarity / temperature.
        src_pooled: ``(B, M, 3)`` metres.
        tgt_pooled: ``(B, M, 3)`` metres.
        T_gt: ``(B, 4, 4)`` ``T_tgt_src``.
        max_distance: m.

    Returns:
        The mean cross-entropy and the share of points with a counted neighbour.
    """
    with torch.no_grad():
        d_s, j = knn(_apply(src_pooled, T_gt), tgt_pooled, 1)  # (B, M, 1)
        d_t, i = knn(_apply(tgt_pooled, _inverse(T_gt)), src_pooled, 1)
        m_s = (d_s[..., 0] < max_distance).to(logits.dtype)
        m_t = (d_t[..., 0] < max_distance).to(logits.dtype)
    rows = -torch.log_softmax(logits, dim=2).gather(2, j).squeeze(-1)  # (B, M)
    cols = -torch.log_softmax(logits, dim=1).gather(1, i.transpose(1, 2)).squeeze(1)  # (B, M)
    loss = 0.5 * (_masked_mean(rows, m_s) + _masked_mean(cols, m_t))
    return loss, 0.5 * (m_s.mean() + m_t.mean())


def refinement_loss(
    relocated: torch.Tensor,
    src_selected: torch.Tensor,
    tgt_selected: torch.Tensor,
    T_gt: torch.Tensor,
    max_distance: float,
) -> torch.Tensor:
    """Mean distance (m) of relocated points to their matched target points' gt positions.

    Args:
        relocated: ``(B, K, 3)`` metres.
        src_selected: ``(B, K, 3)`` the selected source points before denoising.
        tgt_selected: ``(B, K, 3)`` their matched target points.
        T_gt: ``(B, 4, 4)``.
        max_distance: pairs whose gt position is farther than this from the source point are
            not counted (the match is wrong; denoising cannot fix it).

    Returns:
        A scalar.
    """
    with torch.no_grad():
        goal = _apply(tgt_selected, _inverse(T_gt))
        mask = (torch.linalg.norm(goal - src_selected, dim=-1) < max_distance).to(goal.dtype)
    return _masked_mean(torch.linalg.norm(relocated - goal, dim=-1), mask)


def rematch_loss(
    rematched: torch.Tensor,
    src_points: torch.Tensor,
    tgt_points: torch.Tensor,
    T_gt: torch.Tensor,
    max_distance: float,
) -> torch.Tensor:
    """Mean distance (m) of re-matched targets ``y*`` to their source points' gt positions.

    Args:
        rematched: ``(B, S, 3)`` metres, target frame.
        src_points: ``(B, S, 3)`` the source points they were re-matched for.
        tgt_points: ``(B, N, 3)`` the target decoder points.
        T_gt: ``(B, 4, 4)``.
        max_distance: m; a point counts where a target point lies within this of its gt
            position.

    Returns:
        A scalar.
    """
    with torch.no_grad():
        goal = _apply(src_points, T_gt)
        d, _ = knn(goal, tgt_points, 1)
        mask = (d[..., 0] < max_distance).to(goal.dtype)
    return _masked_mean(torch.linalg.norm(rematched - goal, dim=-1), mask)


def total_loss(
    out: dict[str, torch.Tensor], T_gt: torch.Tensor, cfg: TrainingConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """The training objective and its terms (floats, for the log).

    Args:
        out: the network's output dict.
        T_gt: ``(B, 4, 4)`` ground-truth ``T_tgt_src`` (metres).
        cfg: the training config (``loss_lambda``, ``trans_loss_scale``, ``corr_*``).

    Returns:
        ``(loss, terms)``.
    """
    T_gt = T_gt.to(out['coarse'].dtype)
    rc, tc = pose_loss(out['coarse'], T_gt, cfg.trans_loss_scale)
    rr, tr = pose_loss(out['refined'], T_gt, cfg.trans_loss_scale)
    lam = cfg.loss_lambda
    loss = lam * (rc + tc) + (1.0 - lam) * (rr + tr)
    terms = {'rot_coarse': rc, 'trans_coarse': tc, 'rot_refined': rr, 'trans_refined': tr}
    if cfg.corr_loss:
        ce, share = correspondence_loss(
            out['logits'], out['src_pooled'], out['tgt_pooled'], T_gt, cfg.corr_distance
        )
        if 'rematch_points' in out:
            ref = rematch_loss(
                out['rematch_points'],
                out['rematch_src'],
                out['tgt_points'],
                T_gt,
                cfg.refine_corr_distance,
            )
        else:
            ref = refinement_loss(
                out['relocated'],
                out['src_selected'],
                out['tgt_selected'],
                T_gt,
                cfg.refine_corr_distance,
            )
        loss = loss + cfg.corr_weight * ce + cfg.denoise_weight * ref
        terms.update({'corr': ce, 'corr_share': share, 'denoise': ref})
    terms['loss'] = loss
    return loss, {k: float(v.detach()) for k, v in terms.items()}

"""ReLaTo: siamese Ge-Latto encoder-decoder, softmax pooling, target-guided denoising.

Inputs and outputs are in metres. Inside, each pair is rescaled by one scalar (its largest
point norm mapped to ``scale_to``, the same for source and target) and, for the paper variant
only, each cloud is centred on its centroid. The yaw variant keeps the sensor origin, so a
rotation of the source about the sensor's z axis leaves its features unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

from relato_core.config import ModelConfig
from relato_core.model.encoder import Encoder, input_features, take
from relato_core.model.pooling import (
    bilateral_consensus,
    next_hypotheses,
    similarity,
    solve,
    top_k_pairs,
)
from relato_core.model.refinement import Decoder, Denoiser

__all__ = ['ReLaTo', 'canonical_order']


def canonical_order(points: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """A permutation putting the point farthest from ``centre`` first (where FPS starts).

    Makes FPS, hence the whole network, independent of the input order.

    Args:
        points: ``(B, N, 3)``.
        centre: ``(B, 3)``.

    Returns:
        ``(B, N)`` indices: the identity with element 0 and the farthest point swapped.
    """
    B, N, _ = points.shape
    far = torch.linalg.norm(points - centre[:, None], dim=-1).argmax(dim=1)  # (B,)
    perm = torch.arange(N, device=points.device).repeat(B, 1)
    rows = torch.arange(B, device=points.device)
    perm[rows, far] = 0
    perm[rows, 0] = far
    return perm


class ReLaTo(nn.Module):
    """The network.

    Args:
        cfg: the model section of the configuration.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.yaw = cfg.variant == 'yaw'
        self.encoder = Encoder(
            in_dim=2 if self.yaw else 3,
            widths=cfg.widths,
            radii=cfg.radii,
            fps_points=cfg.fps_points,
            middle_points=cfg.middle_points,
            middle_radius=cfg.middle_radius,
            max_neighbours=cfg.max_neighbours,
            yaw_canonical=self.yaw,
        )
        level_widths = list(cfg.widths) + [cfg.widths[-1]]
        self.decoder = Decoder(level_widths, cfg.decoder_dim)
        self.denoiser = Denoiser(cfg.decoder_dim, cfg.denoise_neighbours)

    def _normalise(
        self, src: torch.Tensor, tgt: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        if self.yaw:
            cs = torch.zeros_like(src[:, 0])
            ct = torch.zeros_like(tgt[:, 0])
        else:
            cs, ct = src.mean(dim=1), tgt.mean(dim=1)
        xs, ys = src - cs[:, None], tgt - ct[:, None]
        reach = torch.maximum(
            torch.linalg.norm(xs, dim=-1).amax(dim=1), torch.linalg.norm(ys, dim=-1).amax(dim=1)
        )
        scale = (reach / self.cfg.scale_to).clamp_min(1e-6).detach()  # metres per unit (B,)
        return xs / scale[:, None, None], ys / scale[:, None, None], scale, cs, ct

    @staticmethod
    def _to_metres(
        T: torch.Tensor, scale: torch.Tensor, cs: torch.Tensor, ct: torch.Tensor
    ) -> torch.Tensor:
        R = T[:, :3, :3]
        t = T[:, :3, 3] * scale[:, None] + ct - (R @ cs.unsqueeze(-1)).squeeze(-1)
        out = T.clone()
        out[:, :3, 3] = t
        return out

    def embed(self, points: torch.Tensor) -> tuple[list, torch.Tensor]:
        """Encoder levels and decoder features of rescaled points ``(B, N, 3)``."""
        levels = self.encoder(points, input_features(points, self.yaw))
        return levels, self.decoder(levels)

    def forward(
        self, src: torch.Tensor, tgt: torch.Tensor, top_k: int | None = None
    ) -> dict[str, torch.Tensor]:
        """Registers ``src`` onto ``tgt``.

        Args:
            src: ``(B, N, 3)`` source points in metres.
            tgt: ``(B, N, 3)`` target points in metres.
            top_k: overrides ``cfg.top_k`` (the K ablation).

        Returns:
            ``coarse``, ``refined`` ``(B, 4, 4)`` ``T_tgt_src`` in metres; ``consensus`` and
            ``logits`` ``(B, M, M)`` over the pooled points; ``src_idx``, ``tgt_idx`` ``(B, K)``
            into the pooled points; ``weights (B, K)``; ``src_pooled``, ``tgt_pooled``
            ``(B, M, 3)`` and ``relocated (B, K, 3)`` in metres; ``candidates``
            ``(B, H, 4, 4)`` next-best hypotheses (``H`` may be 0).
        """
        cfg = self.cfg
        xs, ys, scale, cs, ct = self._normalise(src, tgt)
        perm_s, perm_t = (
            canonical_order(xs, torch.zeros_like(cs)),
            canonical_order(ys, torch.zeros_like(ct)),
        )
        xs, ys = take(xs, perm_s), take(ys, perm_t)
        # Siamese: one pass over source and target stacked on the batch.
        B = xs.shape[0]
        levels, dec = self.embed(torch.cat([xs, ys], dim=0))
        pooled = levels[-2]
        px, py = pooled.points[:B], pooled.points[B:]
        logits = similarity(pooled.feats[:B], pooled.feats[B:], cfg.similarity, cfg.temperature)
        consensus = bilateral_consensus(logits)
        src_idx, tgt_idx, weights = top_k_pairs(consensus, top_k or cfg.top_k)
        x_sel, y_sel = take(px, src_idx), take(py, tgt_idx)  # (B, K, 3)
        coarse = solve(x_sel, y_sel, weights)
        # Refinement: decoder points are the input points; pooled points are a subset of them.
        tgt_dec_sel = take(dec[B:], take(pooled.idx[B:, :, None], tgt_idx).squeeze(-1))
        relocated, theta, _ = self.denoiser(x_sel, xs, dec[:B], tgt_dec_sel)
        refined = solve(relocated, y_sel, weights)
        s3 = scale[:, None, None]
        hyps = (
            next_hypotheses(
                x_sel, y_sel, weights, coarse, cfg.hypothesis_inlier / scale.max(), cfg.hypotheses
            )
            if not self.training and cfg.hypotheses
            else []
        )
        candidates = (
            torch.stack([self._to_metres(T, scale, cs, ct) for T in hyps], dim=1)
            if hyps
            else src.new_zeros((B, 0, 4, 4))
        )
        return {
            'coarse': self._to_metres(coarse, scale, cs, ct),
            'refined': self._to_metres(refined, scale, cs, ct),
            'consensus': consensus,
            'logits': logits,
            'src_idx': src_idx,
            'tgt_idx': tgt_idx,
            'weights': weights,
            'src_pooled': px * s3 + cs[:, None],
            'tgt_pooled': py * s3 + ct[:, None],
            'src_selected': x_sel * s3 + cs[:, None],
            'tgt_selected': y_sel * s3 + ct[:, None],
            'relocated': relocated * s3 + cs[:, None],
            'theta': theta,
            'candidates': candidates,
        }

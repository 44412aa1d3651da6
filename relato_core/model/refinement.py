"""Decoder up-sampling and target-guided denoising (the refinement stage).

The decoder mirrors the encoder: from the middle level back to the input points, each step
interpolates the coarser features with 3-NN inverse-distance weights, concatenates the skip
features of the finer level and applies an MLP. Denoising relocates each selected source point
to a softmax-weighted mean of its ``P`` nearest decoder points, the weights coming from an MLP
on ``Q_i - F^{Y''}_i`` (neighbour features minus the matched target point's decoder feature).
"""

from __future__ import annotations

import torch
from torch import nn

from relato_core.geometry import gather, knn
from relato_core.model.encoder import Level

__all__ = ['interpolation_weights', 'interpolate', 'Decoder', 'Denoiser']


def interpolation_weights(
    fine: torch.Tensor, coarse: torch.Tensor, k: int = 3
) -> tuple[torch.Tensor, torch.Tensor]:
    """3-NN inverse-distance weights of ``coarse (B, M, 3)`` points for ``fine (B, N, 3)``.

    Returns:
        ``idx (B, N, k)`` into ``coarse`` and normalised weights ``(B, N, k)``.
    """
    with torch.no_grad():
        dist, idx = knn(fine, coarse, min(k, coarse.shape[1]))  # (B, N, k)
        w = 1.0 / (dist + 1e-8)
        return idx, w / w.sum(dim=-1, keepdim=True)


def interpolate(feats: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``feats (B, M, C)`` interpolated with ``idx, w (B, N, k)`` -> ``(B, N, C)``."""
    return (gather(feats, idx) * w.unsqueeze(-1)).sum(dim=2)


class Decoder(nn.Module):
    """Up-sampling from the middle level back to the input level.

    Args:
        level_widths: feature widths of the encoder levels, finest first, middle last.
        out_dim: the decoder's output width (at the input points).
    """

    def __init__(self, level_widths: list[int], out_dim: int) -> None:
        super().__init__()
        stages = []
        prev = level_widths[-1]
        finer = list(reversed(level_widths[:-1]))
        for i, skip in enumerate(finer):
            width = out_dim if i == len(finer) - 1 else skip
            stages.append(
                nn.Sequential(
                    nn.Linear(prev + skip, width),
                    nn.LayerNorm(width),
                    nn.ReLU(),
                    nn.Linear(width, width),
                )
            )
            prev = width
        self.stages = nn.ModuleList(stages)

    @staticmethod
    def structure(level_points: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Interpolation ``(idx, w)`` per stage, from each level's points (finest first)."""
        pairs = list(zip(level_points[:-1], level_points[1:], strict=True))
        return [interpolation_weights(fine, coarse) for fine, coarse in reversed(pairs)]

    def forward(self, levels: list[Level], structure: list | None = None) -> torch.Tensor:
        """``levels`` from the encoder -> decoder features ``(B, N_0, out_dim)``.

        ``structure``: from :meth:`structure` (computed when ``None``).
        """
        if structure is None:
            structure = self.structure([level.points for level in levels])
        h = levels[-1].feats
        for stage, level, (idx, w) in zip(
            self.stages, reversed(levels[:-1]), structure, strict=True
        ):
            h = stage(torch.cat([interpolate(h, idx, w), level.feats], dim=-1))
        return h


class Denoiser(nn.Module):
    """Target-guided denoising.

    Args:
        dim: decoder feature width.
        neighbours: ``P``.
    """

    def __init__(self, dim: int, neighbours: int) -> None:
        super().__init__()
        self.p = int(neighbours)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1))

    def forward(
        self,
        src_sel: torch.Tensor,
        src_dense: torch.Tensor,
        src_dec: torch.Tensor,
        tgt_dec_sel: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Relocates the selected source points.

        Args:
            src_sel: ``(B, K, 3)`` selected source points ``x'``.
            src_dense: ``(B, N, 3)`` decoder points ``X''``.
            src_dec: ``(B, N, D)`` their decoder features.
            tgt_dec_sel: ``(B, K, D)`` decoder features of the matched target points ``y'``.

        Returns:
            ``relocated (B, K, 3)``, ``theta (B, K, P)`` and the neighbour indices
            ``(B, K, P)`` into ``src_dense``.
        """
        _, idx = knn(src_sel, src_dense, min(self.p, src_dense.shape[1]))  # (B, K, P)
        q = gather(src_dec, idx)  # (B, K, P, D)
        diff = q - tgt_dec_sel.unsqueeze(2)
        theta = torch.softmax(self.mlp(diff).squeeze(-1), dim=-1)  # (B, K, P)
        relocated = (theta.unsqueeze(-1) * gather(src_dense, idx)).sum(dim=2)
        return relocated, theta, idx

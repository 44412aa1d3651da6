"""Decoder up-sampling and target-guided denoising (the refinement stage).

The decoder mirrors the encoder: from the middle level back to the input points, each step
interpolates the coarser features with 3-NN inverse-distance weights, concatenates the skip
features of the finer level and applies an MLP. Denoising relocates each selected source point
to a softmax-weighted mean of its ``P`` nearest decoder points, the weights coming from an MLP
on ``Q_i - F^{Y''}_i`` (neighbour features minus the matched target point's decoder feature).

:class:`LocalRematcher` (``model.refinement: 'local'``, ours) denoises on the target side after
the coarse alignment instead: each source point, moved by the (detached) coarse transform, is
re-matched to a softmax-weighted mean of its ``P`` nearest TARGET decoder points, which after
the alignment lie within a metre or two, not spread over the ~5 m that the source's own
neighbours among 1,024 points span.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from relato_core.geometry import gather, knn
from relato_core.geometry.neighbours import tree_query
from relato_core.model.encoder import Level

__all__ = ['interpolation_weights', 'interpolate', 'Decoder', 'Denoiser', 'LocalRematcher']


def interpolation_weights(
    fine: torch.Tensor, coarse: torch.Tensor, k: int = 3
) -> tuple[torch.Tensor, torch.Tensor]:
    """3-NN inverse-distance weights of ``coarse (B, M, 3)`` points for ``fine (B, N, 3)``.

    Returns:
        ``idx (B, N, k)`` into ``coarse`` and normalised weights ``(B, N, k)``.
    """
    with torch.no_grad():
        dist, idx = knn(fine, coarse, min(k, coarse.shape[1]))  # (B, N, k)
        return _normalised(idx, dist)


def _weights_from_tree(
    tree: Any, fine: torch.Tensor, k: int = 3
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`interpolation_weights` of one cloud ``fine (N, 3)`` (CPU) whose coarse level's
    KD-tree is ``tree``."""
    dist, idx = tree_query(tree, fine.numpy(), min(k, tree.n))
    dist = torch.from_numpy(dist).to(fine.dtype)  # as knn returns it
    return _normalised(torch.from_numpy(idx.astype(np.int64))[None], dist[None])


def _normalised(idx: torch.Tensor, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse-distance weights of neighbours at ``dist``, summing to one per point."""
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
    def structure(
        level_points: list[torch.Tensor], trees: list | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Interpolation ``(idx, w)`` per stage, from each level's points (finest first).

        ``trees``: each level's scipy ``cKDTree`` of one cloud (``Encoder.structure``'s), to
        query instead of building them again (the same neighbours)."""
        if trees:
            return [
                _weights_from_tree(trees[i + 1], fine[0])
                for i, fine in reversed(list(enumerate(level_points[:-1])))
            ]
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


def _apply(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


class LocalRematcher(nn.Module):
    """Target-side local re-matching after the coarse alignment (``model.refinement: 'local'``).

    For each source point ``x'`` with decoder feature ``F^{X''}(x')``: ``a = T_c x'`` (coarse,
    detached), its ``P`` nearest target decoder points ``y''_j``, scores and a confidence from
    an MLP on ``[F^{X''}(x') - F^{Y''}_j, (y''_j - a) / offset_scale, |y''_j - a|]`` (the offset
    in ``a``'s bearing frame for the yaw variant, so that a rotation about the sensor's z leaves
    it unchanged), ``theta = softmax_j(score)``, ``y* = sum_j theta_j y''_j`` and the pair's
    confidence ``sigmoid(sum_j theta_j c_j)``.

    Args:
        dim: decoder feature width.
        neighbours: ``P``.
        metres_per_unit: metres per rescaled unit (offsets are fed in metres).
        bearing_frame: express offsets in the bearing frame of ``a`` (yaw variant).
        offset_scale: m; offsets are divided by it.
    """

    def __init__(
        self,
        dim: int,
        neighbours: int,
        metres_per_unit: float,
        bearing_frame: bool,
        offset_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.p = int(neighbours)
        self.metres = float(metres_per_unit)
        self.bearing = bool(bearing_frame)
        self.offset_scale = float(offset_scale)
        hidden = 2 * dim
        # ReLUs in place: the (B, K, P, 2D) temporaries are not needed twice (autograd keeps
        # what it needs); the layer indices, hence the checkpoints' keys, are unchanged
        self.mlp = nn.Sequential(
            nn.Linear(dim + 4, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, 2),
        )

    def forward(
        self,
        src: torch.Tensor,
        src_feat: torch.Tensor,
        coarse: torch.Tensor,
        tgt_dense: torch.Tensor,
        tgt_dec: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Re-matches source points among the target decoder points near their coarse image.

        Args:
            src: ``(B, K, 3)`` source points ``x'`` (rescaled units).
            src_feat: ``(B, K, D)`` their decoder features.
            coarse: ``(B, 4, 4)`` coarse ``T_tgt_src`` (rescaled units); not differentiated.
            tgt_dense: ``(B, N, 3)`` target decoder points ``Y''``.
            tgt_dec: ``(B, N, D)`` their decoder features.

        Returns:
            ``y_star (B, K, 3)``, ``confidence (B, K)`` in (0, 1), ``theta (B, K, P)`` and the
            neighbour indices ``(B, K, P)`` into ``tgt_dense``.
        """
        with torch.no_grad():
            aligned = _apply(src, coarse.detach())
            _, idx = knn(aligned, tgt_dense, min(self.p, tgt_dense.shape[1]))  # (B, K, P)
        ys = gather(tgt_dense, idx)  # (B, K, P, 3)
        off = (ys - aligned.unsqueeze(2)) * (self.metres / self.offset_scale)
        if self.bearing:
            phi = torch.atan2(aligned[..., 1], aligned[..., 0]).unsqueeze(-1)  # (B, K, 1)
            c, s = torch.cos(phi), torch.sin(phi)
            ox, oy = off[..., 0], off[..., 1]
            off = torch.stack([c * ox + s * oy, c * oy - s * ox, off[..., 2]], dim=-1)
        dist = torch.linalg.norm(off, dim=-1, keepdim=True)
        diff = src_feat.unsqueeze(2) - gather(tgt_dec, idx)
        h = self.mlp(torch.cat([diff, off, dist], dim=-1))  # (B, K, P, 2)
        theta = torch.softmax(h[..., 0], dim=-1)
        y_star = (theta.unsqueeze(-1) * ys).sum(dim=2)
        confidence = torch.sigmoid((theta * h[..., 1]).sum(dim=-1))
        return y_star, confidence, theta, idx

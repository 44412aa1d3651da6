"""The siamese encoder: ResNet layers of Ge-Latto, FPS down-sampling, the middle layer.

``1024 -> (2 ResNet layers, r0) -> FPS 512 -> (2, r1) -> FPS 256 -> (2, r2)`` gives the
256 pooled features; a last FPS to 128 points feeds the middle Ge-Latto layer. Every level's
points, features and indices are kept for the decoder's skip connections.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from relato_core.geometry import farthest_point_sampling, gather
from relato_core.geometry.neighbours import ball_from_tree
from relato_core.model.attention import GeLatto, neighbourhood

__all__ = ['Level', 'ResNetLayer', 'Encoder', 'input_features', 'take']


def take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of ``x (B, N, C)`` at ``idx (B, M)`` -> ``(B, M, C)``."""
    return gather(x, idx.unsqueeze(-1)).squeeze(2)


def input_features(points: torch.Tensor, yaw_invariant: bool) -> torch.Tensor:
    """Per-point input features.

    Args:
        points: ``(B, N, 3)`` rescaled coordinates.
        yaw_invariant: ``(horizontal range, height)`` instead of ``(x, y, z)``.

    Returns:
        ``(B, N, 3)`` or ``(B, N, 2)``.
    """
    if not yaw_invariant:
        return points
    rho = torch.linalg.norm(points[..., :2], dim=-1, keepdim=True)
    return torch.cat([rho, points[..., 2:3]], dim=-1)


class ResNetLayer(nn.Module):
    """Linear -> Ge-Latto -> linear with a residual connection and layer norms.

    Args:
        in_dim: input width.
        out_dim: output width.
        radius: Ge-Latto radius.
        max_neighbours: Ge-Latto neighbours.
        yaw_canonical: yaw-canonical relative positions.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        radius: float,
        max_neighbours: int,
        yaw_canonical: bool,
        groups: int = 0,
    ) -> None:
        super().__init__()
        self.pre = nn.Sequential(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.ReLU())
        self.attn = GeLatto(out_dim, out_dim, radius, max_neighbours, yaw_canonical, groups)
        self.norm = nn.LayerNorm(out_dim)
        self.post = nn.Sequential(nn.Linear(out_dim, out_dim), nn.LayerNorm(out_dim))
        self.shortcut = nn.Identity() if in_dim == out_dim else nn.Linear(in_dim, out_dim)

    def forward(
        self, points: torch.Tensor, feats: torch.Tensor, hood: tuple | None = None
    ) -> torch.Tensor:
        """``(B, N, 3)``, ``(B, N, C_in)`` -> ``(B, N, C_out)`` (``hood``: see GeLatto)."""
        h = self.pre(feats)
        h = torch.relu(self.norm(self.attn(points, h, hood)))
        return torch.relu(self.post(h) + self.shortcut(feats))


@dataclass
class Level:
    """One resolution of the encoder.

    Attributes:
        points: ``(B, N_l, 3)`` rescaled coordinates.
        feats: ``(B, N_l, C_l)``.
        idx: ``(B, N_l)`` indices of these points in the input (level 0) cloud.
    """

    points: torch.Tensor
    feats: torch.Tensor
    idx: torch.Tensor


class Encoder(nn.Module):
    """Encoder blocks plus the middle Ge-Latto layer.

    Args:
        in_dim: input feature width (3 or 2).
        widths: per block.
        radii: per block (rescaled units).
        fps_points: points after each block but the last (e.g. ``[512, 256]``).
        middle_points: points of the middle layer (after a last FPS).
        middle_radius: its radius.
        max_neighbours: Ge-Latto neighbours.
        yaw_canonical: yaw-canonical relative positions.
        groups: attention groups (0: one per channel).
    """

    def __init__(
        self,
        in_dim: int,
        widths: list[int],
        radii: list[float],
        fps_points: list[int],
        middle_points: int,
        middle_radius: float,
        max_neighbours: int,
        yaw_canonical: bool,
        groups: int = 0,
    ) -> None:
        super().__init__()
        self.fps_points = list(fps_points)
        self.middle_points = int(middle_points)
        self.stem = nn.Sequential(nn.Linear(in_dim, widths[0]), nn.ReLU())
        blocks = []
        prev = widths[0]
        for width, radius in zip(widths, radii, strict=True):
            blocks.append(
                nn.ModuleList(
                    [
                        ResNetLayer(prev, width, radius, max_neighbours, yaw_canonical, groups),
                        ResNetLayer(width, width, radius, max_neighbours, yaw_canonical, groups),
                    ]
                )
            )
            prev = width
        self.blocks = nn.ModuleList(blocks)
        self.middle = ResNetLayer(prev, prev, middle_radius, max_neighbours, yaw_canonical, groups)

    def structure(self, points: torch.Tensor, trees: list | None = None) -> tuple[list, list]:
        """The parameter-free part: each level's neighbourhoods and the FPS between levels.

        It depends only on distances, so it holds for any rigid motion of ``points`` (and,
        approximately, for slightly noisy copies), which lets training compute it once per
        cached cloud.

        One cloud on the CPU (inference) is done in numpy with one KD-tree per level (the same
        neighbours and samples as the batched path: the same tree queries and FPS calls without
        the tensor round trips between them, ~3 ms less a 1,024-point cloud; tested equal).

        Args:
            points: ``(B, N, 3)`` rescaled, canonical first point.
            trees: a list to receive each level's scipy ``cKDTree`` (one-cloud CPU path only;
                the decoder's interpolation re-uses them); left empty otherwise.

        Returns:
            ``hoods``: per level (blocks then middle) ``(idx, mask)`` ``(B, N_l, k)``;
            ``sels``: per block ``(B, N_{l+1})`` FPS indices into level ``l``.
        """
        if points.shape[0] == 1 and points.device.type == 'cpu':
            return self._structure_one(points[0].detach().numpy(), trees)
        hoods, sels = [], []
        sizes = self.fps_points + [self.middle_points]
        with torch.no_grad():
            for block, size in zip(self.blocks, sizes, strict=True):
                attn = block[0].attn
                hoods.append(neighbourhood(points, points, attn.radius, attn.k))
                sel = farthest_point_sampling(points, min(size, points.shape[1]))
                sels.append(sel)
                points = take(points, sel)
            attn = self.middle.attn
            hoods.append(neighbourhood(points, points, attn.radius, attn.k))
        return hoods, sels

    def _structure_one(self, points: np.ndarray, trees: list | None) -> tuple[list, list]:
        """:meth:`structure` of one cloud ``(N, 3)`` float32 in numpy (batch axis added back)."""
        from scipy.spatial import cKDTree

        hoods, sels = [], []
        layers = [block[0].attn for block in self.blocks] + [self.middle.attn]
        sizes: list[Any] = self.fps_points + [self.middle_points, None]
        for attn, size in zip(layers, sizes, strict=True):
            tree = cKDTree(points)
            if trees is not None:
                trees.append(tree)
            idx, mask = ball_from_tree(tree, points, attn.radius, min(attn.k, len(points)))
            hoods.append((torch.from_numpy(idx)[None], torch.from_numpy(mask)[None]))
            if size is not None:
                sel = farthest_point_sampling(points, min(size, len(points)))
                sels.append(torch.from_numpy(sel)[None])
                points = points[sel]
        return hoods, sels

    def forward(
        self, points: torch.Tensor, feats: torch.Tensor, structure: tuple | None = None
    ) -> list[Level]:
        """Runs every block.

        Args:
            points: ``(B, N, 3)`` rescaled, with a canonical first point (FPS starts there).
            feats: ``(B, N, C_in)`` input features.
            structure: ``(hoods, sels)`` from :meth:`structure` (computed when ``None``).

        Returns:
            Levels from the finest (input) to the middle one: ``len(widths) + 1`` of them.
            ``levels[-2]`` holds the pooled (e.g. 256-point) features.
        """
        hoods, sels = self.structure(points) if structure is None else structure
        B, N, _ = points.shape
        idx = torch.arange(N, device=points.device).expand(B, N)
        h = self.stem(feats)
        levels: list[Level] = []
        for block, hood, sel in zip(self.blocks, hoods[:-1], sels, strict=True):
            full = block[0].attn.neighbours(points, hood)  # shared by the block's two layers
            for layer in block:
                h = layer(points, h, full)
            levels.append(Level(points, h, idx))
            points, h, idx = take(points, sel), take(h, sel), torch.gather(idx, 1, sel)
        h = self.middle(points, h, self.middle.attn.neighbours(points, hoods[-1]))
        levels.append(Level(points, h, idx))
        return levels

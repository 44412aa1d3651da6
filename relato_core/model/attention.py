"""Ge-Latto: geometric-latent attention inside a radius (Cuevas-Velasquez et al., 2021).

For each centre point ``i`` and its neighbours ``j`` within a radius (at most ``k``, nearest
first), a geometric head encodes the relative position and a latent head the feature
difference ``f_j - f_i``; their scores are added and soft-maxed over the neighbours, per
channel (or per group of channels, ``model.attn_groups``, to save compute), and the output
is ``sum_j attn_ij * (value_j + pos_ij)``. Everything is vectorised over ``(B, M, k, C)``.

The ``yaw`` flavour expresses each relative position in the centre point's yaw-canonical
frame (its offset rotated by minus the centre's bearing ``atan2(y, x)`` about the sensor's
z axis), so that a rotation of the whole scan about the sensor leaves every feature unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from relato_core.geometry import ball_query, gather

__all__ = ['GeLatto', 'neighbourhood', 'relative_positions']

_NEG = -1e9


def neighbourhood(
    query: torch.Tensor, ref: torch.Tensor, radius: float, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The (at most ``k``) nearest points of ``ref`` within ``radius`` of each query point.

    Nearest-first selection keeps the result independent of the point order.

    Args:
        query: ``(B, M, 3)``.
        ref: ``(B, N, 3)``.
        radius: ball radius (same units as the points).
        k: most neighbours per query point.

    Returns:
        ``idx (B, M, k)`` into ``ref`` and ``mask (B, M, k)`` (True inside the ball; the
        nearest neighbour is always kept so that no row is empty).
    """
    return ball_query(query, ref, radius, min(k, ref.shape[1]))


def relative_positions(
    centre: torch.Tensor, neighbours: torch.Tensor, yaw_canonical: bool
) -> torch.Tensor:
    """Neighbour offsets ``p_j - p_i``, optionally in the centre's yaw-canonical frame.

    Args:
        centre: ``(B, M, 3)``.
        neighbours: ``(B, M, k, 3)``.
        yaw_canonical: rotate each offset by ``-atan2(y_i, x_i)`` about z.

    Returns:
        ``(B, M, k, 3)``.
    """
    rel = neighbours - centre.unsqueeze(2)
    if not yaw_canonical:
        return rel
    rho = torch.linalg.norm(centre[..., :2], dim=-1, keepdim=True).clamp_min(1e-9)
    cos = (centre[..., 0:1] / rho).unsqueeze(2)  # (B, M, 1, 1)
    sin = (centre[..., 1:2] / rho).unsqueeze(2)
    x = cos * rel[..., 0:1] + sin * rel[..., 1:2]
    y = -sin * rel[..., 0:1] + cos * rel[..., 1:2]
    return torch.cat([x, y, rel[..., 2:3]], dim=-1)


class GeLatto(nn.Module):
    """One geometric-latent attention layer.

    Args:
        in_dim: input feature width.
        out_dim: output feature width.
        radius: receptive field (rescaled units).
        max_neighbours: most neighbours per point.
        yaw_canonical: relative positions in the yaw-canonical local frame.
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
        self.radius = float(radius)
        self.k = int(max_neighbours)
        self.yaw_canonical = bool(yaw_canonical)
        self.groups = out_dim if groups <= 0 else int(groups)
        if out_dim % self.groups:
            raise ValueError(f'Ge-Latto width {out_dim} is not a multiple of {self.groups} groups')
        self.latent = nn.Linear(in_dim, out_dim)
        self.value = nn.Linear(in_dim, out_dim)
        self.geometric = nn.Sequential(
            nn.Linear(3, out_dim), nn.ReLU(inplace=True), nn.Linear(out_dim, out_dim)
        )
        self.geo_score = nn.Linear(out_dim, self.groups)
        self.latent_score = nn.Sequential(nn.ReLU(), nn.Linear(out_dim, self.groups))

    def neighbours(
        self, points: torch.Tensor, hood: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``idx, mask (B, N, k)`` (searched unless given) and ``rel (B, N, k, 3)``."""
        idx, mask = neighbourhood(points, points, self.radius, self.k) if hood is None else hood
        rel = relative_positions(points, gather(points, idx), self.yaw_canonical)
        return idx, mask, rel

    def forward(
        self,
        points: torch.Tensor,
        feats: torch.Tensor,
        hood: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Attention over each point's neighbourhood.

        Args:
            points: ``(B, N, 3)`` rescaled coordinates.
            feats: ``(B, N, C_in)``.
            hood: ``(idx, mask, rel)`` from :meth:`neighbours` (computed when ``None``);
                layers on the same points and radius share it.

        Returns:
            ``(B, N, C_out)``.
        """
        idx, mask, rel = self.neighbours(points) if hood is None else hood
        if not torch.is_grad_enabled():
            return self._attend_in_place(feats, idx, mask, rel)
        pos = self.geometric(rel)  # (B, N, k, C)
        lat = self.latent(feats)  # (B, N, C)
        diff = gather(lat, idx) - lat.unsqueeze(2)  # (B, N, k, C)
        score = self.latent_score(diff) + self.geo_score(pos)
        score = score.masked_fill(~mask.unsqueeze(-1), _NEG)
        # (B, N, k, G): over the neighbours, per group; soft-maxed along the last axis of the
        # transposed scores (2x faster on the CPU than along a middle axis, same values)
        attn = torch.softmax(score.transpose(2, 3).contiguous(), dim=-1).transpose(2, 3)
        values = gather(self.value(feats), idx) + pos  # (B, N, k, C)
        B, N, k, C = values.shape
        out = attn.unsqueeze(-1) * values.view(B, N, k, self.groups, C // self.groups)
        return out.sum(dim=2).reshape(B, N, C)

    def _attend_in_place(
        self, feats: torch.Tensor, idx: torch.Tensor, mask: torch.Tensor, rel: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`forward` without autograd: the same values (to float rounding, tested), with
        the ``(B, N, k, C)`` temporaries overwritten in place (~15 % faster on the CPU)."""
        pos = self.geometric(rel)  # (B, N, k, C)
        lat = self.latent(feats)
        diff = gather(lat, idx).sub_(lat.unsqueeze(2)).relu_()
        linear = self.latent_score[1]
        score = F.linear(diff, linear.weight, linear.bias).add_(self.geo_score(pos))
        score = score.masked_fill_(~mask.unsqueeze(-1), _NEG).transpose(2, 3).contiguous()
        attn = torch.softmax(score, dim=-1).transpose(2, 3)  # (B, N, k, G), as in forward
        values = gather(self.value(feats), idx).add_(pos)  # (B, N, k, C)
        B, N, k, C = values.shape
        grouped = values.view(B, N, k, self.groups, C // self.groups).mul_(attn.unsqueeze(-1))
        return grouped.sum(dim=2).reshape(B, N, C)

"""Ge-Latto: geometric-latent attention inside a radius (Cuevas-Velasquez et al., 2021).

For each centre point ``i`` and its neighbours ``j`` within a radius (at most ``k``, nearest
first), a geometric head encodes the relative position and a latent head the feature
difference ``f_j - f_i``; their scores are added and soft-maxed over the neighbours, per
channel (or per group of channels, ``model.attn_groups``, to save compute), and the output
is ``sum_j attn_ij * (value_j + pos_ij)``. Everything is vectorised over ``(B, M, k, C)``.

The ``yaw`` flavour expresses each relative position in the centre point's yaw-canonical
frame (its offset rotated by minus the centre's bearing ``atan2(y, x)`` about the sensor's
z axis), so that a rotation of the whole scan about the sensor leaves every feature unchanged.

Without autograd (inference) a sparse neighbourhood is *packed*: only the slots inside the ball
are computed (:class:`PackedHood`). On a KITTI scan's 1,024-point level 42-69 % of the 16 slots
are, and a slot outside the ball gets exactly zero attention, so the output is the same (to
float summation order) for about half the work of that level.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from relato_core.geometry import ball_query, gather
from relato_core.model import kernels

__all__ = ['GeLatto', 'PackedHood', 'neighbourhood', 'relative_positions']

_NEG = -1e9
# Pack a neighbourhood (inference) when fewer of its slots than this are inside the ball: the
# packed layer's own gathers and scatters cost about what the skipped slots save at ~0.85
# (measured per level on KITTI scans: 0.42-0.72 filled -> 1.1-1.8x faster, 0.9+ -> slower).
PACK_BELOW = 0.8


@dataclass
class PackedHood:
    """The slots of a ``(B, N, k)`` neighbourhood that are inside the ball, flattened.

    Attributes:
        rows: ``(E,)`` the centre of each slot, ``b * N + i``.
        cols: ``(E,)`` its neighbour, ``b * N + j``.
        slots: ``(E,)`` its place in the ``(B * N * k)`` slots.
        rel: ``(E, 3)`` the neighbour's relative position.
        shape: ``(B, N, k)``.
    """

    rows: torch.Tensor
    cols: torch.Tensor
    slots: torch.Tensor
    rel: torch.Tensor
    shape: tuple[int, int, int]

    @staticmethod
    def of(
        points: torch.Tensor, idx: torch.Tensor, mask: torch.Tensor, yaw_canonical: bool
    ) -> PackedHood:
        """The packed form of ``idx, mask (B, N, k)`` over ``points (B, N, 3)``."""
        B, N, k = idx.shape
        slots = mask.reshape(-1).nonzero().squeeze(1)
        cols = idx.reshape(B, N * k)
        if B > 1:
            cols = cols + torch.arange(B, device=idx.device).mul_(N)[:, None]
        cols = cols.reshape(-1).index_select(0, slots)
        rows = torch.div(slots, k, rounding_mode='floor')
        flat = points.reshape(B * N, 3)
        centre, neighbour = flat.index_select(0, rows), flat.index_select(0, cols)
        rel = relative_positions(centre[None], neighbour[None, :, None], yaw_canonical)
        return PackedHood(rows, cols, slots, rel.reshape(-1, 3), (B, N, k))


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
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | PackedHood:
        """``idx, mask (B, N, k)`` (searched unless given) and ``rel (B, N, k, 3)``; without
        autograd, a :class:`PackedHood` instead when few slots are inside the ball
        (:data:`PACK_BELOW`)."""
        idx, mask = neighbourhood(points, points, self.radius, self.k) if hood is None else hood
        if not torch.is_grad_enabled() and mask.numel() and mask.float().mean() < PACK_BELOW:
            return PackedHood.of(points, idx, mask, self.yaw_canonical)
        rel = relative_positions(points, gather(points, idx), self.yaw_canonical)
        return idx, mask, rel

    def forward(
        self,
        points: torch.Tensor,
        feats: torch.Tensor,
        hood: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | PackedHood | None = None,
    ) -> torch.Tensor:
        """Attention over each point's neighbourhood.

        Args:
            points: ``(B, N, 3)`` rescaled coordinates.
            feats: ``(B, N, C_in)``.
            hood: ``(idx, mask, rel)`` or a :class:`PackedHood` (inference only) from
                :meth:`neighbours` (computed when ``None``); layers on the same points and
                radius share it.

        Returns:
            ``(B, N, C_out)``.
        """
        hood = self.neighbours(points) if hood is None else hood
        if isinstance(hood, PackedHood):
            return self._attend_packed(feats, hood)
        idx, mask, rel = hood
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
        """:meth:`forward` without autograd: the same values (to float rounding, tested).

        The geometric head's last linear map is applied after the attention instead of to
        every slot: ``sum_j a_jg (W h_j + b) = W (sum_j a_jg h_j) + b`` (the weights of a
        group sum to one), a product over the ``N`` centres instead of ``N * k`` slots; its
        score head takes ``h`` through the composed map. The scores are group-major
        (:func:`_scores_t`) so that the softmax runs along contiguous memory."""
        first, last = self.geometric[0], self.geometric[2]
        hid = F.linear(rel, first.weight, first.bias).relu_()  # (B, N, k, C)
        lat = self.latent(feats)
        diff = gather(lat, idx).sub_(lat.unsqueeze(2)).relu_()
        B, N, k, C = hid.shape
        G = self.groups
        geo_w, geo_b = self._geo_score_through()
        score = _scores_t(self.latent_score[1], diff.view(-1, C), hid.view(-1, C), geo_w, geo_b)
        score = score.view(G, B * N, k).masked_fill_(~mask.reshape(1, B * N, k), _NEG)
        attn = torch.softmax(score, dim=-1)  # (G, B*N, k)
        values = gather(self.value(feats), idx)  # (B, N, k, C)
        a = attn.permute(1, 2, 0)  # (B*N, k, G)
        grouped = values.view(B * N, k, G, C // G).mul_(a.unsqueeze(-1))
        out = grouped.sum(dim=1).view(B * N, C)
        pooled = torch.bmm(attn.transpose(0, 1), hid.view(B * N, k, C))  # (B*N, G, C)
        return self._geometric_out(pooled, last).add_(out).view(B, N, C)

    def _geo_score_through(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The score head composed with the geometric head's last linear map (``G x C``)."""
        last = self.geometric[2]
        w = self.geo_score.weight @ last.weight
        return w, self.geo_score.weight @ last.bias + self.geo_score.bias

    def _geometric_out(self, pooled: torch.Tensor, last: nn.Linear) -> torch.Tensor:
        """``(M, C)``: channel ``c`` of group ``g`` is ``last``'s row ``c`` applied to
        ``pooled[:, g]`` (``(M, G, C)``: the group's attention-weighted hidden features), plus
        its bias."""
        M, G, C = pooled.shape
        w = last.weight.view(G, C // G, C)  # (G, Cg, C)
        out = torch.bmm(w, pooled.permute(1, 2, 0))  # (G, Cg, M)
        return out.permute(2, 0, 1).reshape(M, C).add_(last.bias)

    def _attend_packed(self, feats: torch.Tensor, hood: PackedHood) -> torch.Tensor:
        """:meth:`forward` over the slots inside the ball only (no autograd: in place).

        The scores are group-major (:func:`_scores_t`); with numba the softmax and the
        weighted sum run in one pass over the slots (:func:`kernels.attend_packed`), else they
        are scattered back into the ``(G, B * N * k)`` slots (the others at ``_NEG``, as in
        :meth:`forward`) for the softmax, and the weighted values summed per centre with
        ``index_add_``."""
        B, N, k = hood.shape
        G = self.groups
        pos = self.geometric(hood.rel)  # (E, C)
        flat = feats.reshape(B * N, -1)
        lat = self.latent(flat)
        diff = lat.index_select(0, hood.cols).sub_(lat.index_select(0, hood.rows)).relu_()
        score = _scores_t(
            self.latent_score[1], diff, pos, self.geo_score.weight, self.geo_score.bias
        )  # (G, E)
        if kernels.applies(score, pos, flat) and score.shape[1]:
            vals = self.value(flat)
            return kernels.attend_packed(score, hood.rows, hood.cols, vals, pos, B * N).view(
                B, N, -1
            )
        slots = torch.full((G, B * N * k), _NEG, dtype=score.dtype, device=score.device)
        slots.index_copy_(1, hood.slots, score)
        attn = torch.softmax(slots.view(G, B * N, k), dim=-1).view(G, B * N * k)
        attn = attn.index_select(1, hood.slots).t()  # (E, G)
        values = self.value(flat).index_select(0, hood.cols).add_(pos)  # (E, C)
        E, C = values.shape
        values = values.view(E, G, C // G).mul_(attn.unsqueeze(-1)).view(E, C)
        out = torch.zeros(B * N, C, dtype=values.dtype, device=values.device)
        return out.index_add_(0, hood.rows, values).view(B, N, C)


def _scores_t(
    latent: nn.Linear,
    diff: torch.Tensor,
    pos: torch.Tensor,
    geo_weight: torch.Tensor,
    geo_bias: torch.Tensor,
) -> torch.Tensor:
    """``latent(diff) + pos @ geo_weight.T + geo_bias`` for rows ``(E, C)``, transposed:
    ``(G, E)``.

    The score heads are only ``G`` (8) wide: as ``W @ x^T`` the product's long side is the
    rows' (MKL's kernels are ~2.5x faster so than for an ``(E, C) x (C, 8)`` product on this
    host), and the softmax over each centre's slots then runs along contiguous memory."""
    score = torch.addmm(latent.bias[:, None], latent.weight, diff.t())
    return score.addmm_(geo_weight, pos.t()).add_(geo_bias[:, None])

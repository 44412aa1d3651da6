"""ReLaTo: siamese Ge-Latto encoder-decoder, softmax pooling, target-guided denoising.

Inputs and outputs are in metres. Inside, both clouds are rescaled by one scalar
(``rescale_range`` metres -> ``scale_to``, the paper's [-2, 2]) and, for the paper variant
only, each cloud is centred on its centroid. The yaw variant keeps the sensor origin, so a
rotation of the source about the sensor's z axis leaves its features unchanged.

The parameter-free part of a forward pass (canonical order, FPS, neighbourhoods, interpolation
weights: a :class:`Structure`) depends only on distances; training computes it once per cached
cloud and reuses it under every rigid augmentation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from relato_core.config import ArchitectureConfig, ModelConfig
from relato_core.model.encoder import Encoder, Level, input_features, take
from relato_core.model.pooling import (
    bilateral_consensus,
    next_hypotheses,
    robust_solve,
    similarity,
    solve,
    top_k_pairs,
)
from relato_core.model.refinement import Decoder, Denoiser, LocalRematcher

__all__ = ['Encoded', 'Pooled', 'ReLaTo', 'Structure', 'canonical_order']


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


@dataclass
class Structure:
    """The parameter-free part of a pass over ``B`` clouds (all tensors batch first).

    Attributes:
        perm: ``(B, N)`` canonical order of the input points.
        hoods: per encoder level and the middle one, ``(idx, mask)`` ``(B, N_l, k)``.
        sels: per encoder block, FPS indices ``(B, N_{l+1})`` into its level.
        interp: per decoder stage, interpolation ``(idx, w)`` ``(B, N_l, 3)``.
    """

    perm: torch.Tensor
    hoods: list[tuple[torch.Tensor, torch.Tensor]]
    sels: list[torch.Tensor]
    interp: list[tuple[torch.Tensor, torch.Tensor]]

    @staticmethod
    def cat(parts: list[Structure]) -> Structure:
        """Concatenates structures along the batch."""

        def pairs(get):
            return [
                tuple(torch.cat(t, dim=0) for t in zip(*items, strict=True))
                for items in zip(*[get(p) for p in parts], strict=True)
            ]

        return Structure(
            torch.cat([p.perm for p in parts]),
            pairs(lambda p: p.hoods),
            [torch.cat(t) for t in zip(*[p.sels for p in parts], strict=True)],
            pairs(lambda p: p.interp),
        )

    def split(self) -> list[Structure]:
        """One structure per batch element."""
        return [
            Structure(
                self.perm[b : b + 1],
                [(i[b : b + 1], m[b : b + 1]) for i, m in self.hoods],
                [s[b : b + 1] for s in self.sels],
                [(i[b : b + 1], w[b : b + 1]) for i, w in self.interp],
            )
            for b in range(self.perm.shape[0])
        ]


@dataclass
class Encoded:
    """Clouds through the siamese encoder-decoder, ready to be matched (batch first).

    Each cloud's encoding depends on that cloud only (per-sample normalisation, its own
    structure), so in odometry a scan is encoded once: as the source of one pair and the
    target of the next (:meth:`ReLaTo.encode`, :meth:`ReLaTo.match`).

    Attributes:
        xy: ``(B, N, 3)`` rescaled points in canonical order.
        centre: ``(B, 3)`` metres, the centre they were rescaled about.
        levels: the encoder's levels (``levels[-2]`` is the pooled one).
        dec: ``(B, N, C)`` decoder features of ``xy``.
    """

    xy: torch.Tensor
    centre: torch.Tensor
    levels: list
    dec: torch.Tensor

    def rows(self, start: int, stop: int) -> Encoded:
        """The batch elements ``start:stop``."""
        levels = [
            type(lv)(lv.points[start:stop], lv.feats[start:stop], lv.idx[start:stop])
            for lv in self.levels
        ]
        return Encoded(self.xy[start:stop], self.centre[start:stop], levels, self.dec[start:stop])

    def to_numpy(self, match_only: bool = False) -> dict[str, Any]:
        """The tensors as numpy arrays (to cross a process boundary; see :meth:`from_numpy`).

        ``match_only``: only what :meth:`ReLaTo.match` reads of a target (the pooled level,
        the decoder features, the points): the other levels are ``None`` (half the bytes).
        """
        pooled = len(self.levels) - 2
        levels = [
            None
            if match_only and i != pooled
            else (v.points.numpy(), v.feats.numpy(), v.idx.numpy())
            for i, v in enumerate(self.levels)
        ]
        return {
            'xy': self.xy.numpy(),
            'centre': self.centre.numpy(),
            'levels': levels,
            'dec': self.dec.numpy(),
        }

    @staticmethod
    def from_numpy(data: dict[str, Any], device: str | torch.device = 'cpu') -> Encoded:
        """The encoding :meth:`to_numpy` gave, on ``device``."""

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        levels = [None if v is None else Level(t(v[0]), t(v[1]), t(v[2])) for v in data['levels']]
        return Encoded(t(data['xy']), t(data['centre']), levels, t(data['dec']))


@dataclass
class Pooled:
    """The pooling of a pair (:meth:`ReLaTo.pool`; rescaled units, batch first).

    Attributes:
        logits: ``(B, M, M)`` similarities of the pooled points.
        consensus: ``(B, M, M)`` their bilateral consensus.
        src_idx: ``(B, K)`` the selected pairs' source points among the pooled ones.
        tgt_idx: ``(B, K)`` their target points.
        weights: ``(B, K)`` consensus weights of the selected pairs.
        x_sel: ``(B, K, 3)`` the selected source points.
        y_sel: ``(B, K, 3)`` the selected target points.
        coarse: ``(B, 4, 4)`` the weighted (robust) SVD of the selected pairs.
    """

    logits: torch.Tensor
    consensus: torch.Tensor
    src_idx: torch.Tensor
    tgt_idx: torch.Tensor
    weights: torch.Tensor
    x_sel: torch.Tensor
    y_sel: torch.Tensor
    coarse: torch.Tensor


class ReLaTo(nn.Module):
    """The network.

    Args:
        architecture: its shape (what a checkpoint stores with the weights).
        model: the run-time settings (variant, K, robust solve, hypotheses); default: the
            config's defaults.
    """

    def __init__(self, architecture: ArchitectureConfig, model: ModelConfig | None = None) -> None:
        super().__init__()
        model = model or ModelConfig()
        architecture.validate()
        model.validate()
        self.architecture = architecture
        self.model_cfg = model
        self.yaw = model.variant == 'yaw'
        cfg = architecture
        self.encoder = Encoder(
            in_dim=2 if self.yaw else 3,
            widths=cfg.widths,
            radii=cfg.radii,
            fps_points=cfg.fps_points,
            middle_points=cfg.middle_points,
            middle_radius=cfg.middle_radius,
            max_neighbours=cfg.max_neighbours,
            yaw_canonical=self.yaw,
            groups=cfg.attn_groups,
        )
        level_widths = list(cfg.widths) + [cfg.widths[-1]]
        self.decoder = Decoder(level_widths, cfg.decoder_dim)
        self.local = cfg.refinement == 'local'
        # another engine for the encoder's learned part (``model.engine``; set by the estimator:
        # relato_core/model/compiled.py), used where it applies; None: eager
        self.engine: Any = None
        if self.local:  # ours: target-side re-matching after the coarse alignment
            self.rematcher = LocalRematcher(
                cfg.decoder_dim, cfg.refine_neighbours, self.scale, bearing_frame=self.yaw
            )
        else:  # the paper's target-guided denoising
            self.denoiser = Denoiser(cfg.decoder_dim, cfg.denoise_neighbours)

    @property
    def scale(self) -> float:
        """Metres per rescaled unit."""
        return self.architecture.rescale_range / self.architecture.scale_to

    def _frame(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rescaled ``(B, N, 3)`` and the centre ``(B, 3)`` (metres) it was taken about."""
        centre = torch.zeros_like(points[:, 0]) if self.yaw else points.mean(dim=1)
        return (points - centre[:, None]) / self.scale, centre

    def _to_metres(self, T: torch.Tensor, cs: torch.Tensor, ct: torch.Tensor) -> torch.Tensor:
        R = T[:, :3, :3]
        t = T[:, :3, 3] * self.scale + ct - (R @ cs.unsqueeze(-1)).squeeze(-1)
        out = T.clone()
        out[:, :3, 3] = t
        return out

    def structure(self, points: torch.Tensor) -> Structure:
        """The parameter-free part of the pass for clouds ``(B, N, 3)`` in metres."""
        with torch.no_grad():
            xs, _ = self._frame(points)
            perm = canonical_order(xs, torch.zeros_like(xs[:, 0]))
            xs = take(xs, perm)
            trees: list = []  # one cloud on the CPU: the encoder's KD-trees, for the decoder
            hoods, sels = self.encoder.structure(xs, trees)
            level_points = [xs]
            for sel in sels:
                level_points.append(take(level_points[-1], sel))
            interp = self.decoder.structure(level_points, trees)
        return Structure(perm, hoods, sels, interp)

    def embed(
        self, points: torch.Tensor, structure: Structure | None = None
    ) -> tuple[list, torch.Tensor]:
        """Encoder levels and decoder features of rescaled, canonically ordered points."""
        enc = None if structure is None else (structure.hoods, structure.sels)
        levels = self.encoder(points, input_features(points, self.yaw), enc)
        return levels, self.decoder(levels, None if structure is None else structure.interp)

    def forward(
        self,
        src: torch.Tensor,
        tgt: torch.Tensor,
        top_k: int | None = None,
        structure: Structure | None = None,
    ) -> dict[str, torch.Tensor]:
        """Registers ``src`` onto ``tgt``.

        Args:
            src: ``(B, N, 3)`` source points in metres.
            tgt: ``(B, N, 3)`` target points in metres.
            top_k: overrides ``model.top_k`` (the K ablation).
            structure: of ``cat([src, tgt])`` (:meth:`structure`, up to rigid motions of each
                cloud); computed when ``None``.

        Returns:
            ``coarse``, ``refined`` ``(B, 4, 4)`` ``T_tgt_src`` in metres; ``consensus`` and
            ``logits`` ``(B, M, M)`` over the pooled points; ``src_idx``, ``tgt_idx`` ``(B, K)``
            into the pooled points; ``weights (B, K)``; ``src_pooled``, ``tgt_pooled``
            ``(B, M, 3)``, ``src_selected``, ``tgt_selected`` and ``relocated`` ``(B, K, 3)``
            in metres; ``candidates`` ``(B, H, 4, 4)`` next-best hypotheses (``H`` may be 0).
            With ``refinement: 'local'`` also ``rematch_src``, ``rematch_points`` ``(B, S, 3)``
            (metres: the re-matched source points, their targets ``y*``), ``rematch_weights
            (B, S)`` and ``tgt_points (B, N, 3)`` (metres); ``relocated`` is then
            ``src_selected`` (the source points are not moved).
        """
        B = src.shape[0]
        both = self.encode(torch.cat([src, tgt], dim=0), structure)
        return self.match(both.rows(0, B), both.rows(B, 2 * B), top_k)

    def encode(self, points: torch.Tensor, structure: Structure | None = None) -> Encoded:
        """Encodes clouds ``(B, N, 3)`` in metres (``structure``: of ``points``, optional)."""
        if structure is None:
            structure = self.structure(points)
        xy, centre = self._frame(points)
        xy = take(xy, structure.perm)
        out = None
        engine = self.engine
        if engine is not None and engine.applies(xy):
            out = engine(xy, structure)  # None: its compile failed, eager from now on
        levels, dec = self.embed(xy, structure) if out is None else out
        return Encoded(xy, centre, levels, dec)

    def pool(self, src_enc: Encoded, tgt_enc: Encoded, top_k: int | None = None) -> Pooled:
        """The softmax pooling and the coarse transform of a pair, without the refinement.

        What an intermediate pass of the estimator needs (only its coarse transform moves the
        source for the next pass); :meth:`match` goes on from it.
        """
        arch = self.architecture
        ps, pt = src_enc.levels[-2], tgt_enc.levels[-2]
        logits = similarity(ps.feats, pt.feats, arch.similarity, arch.temperature)
        consensus = bilateral_consensus(logits)
        src_idx, tgt_idx, weights = top_k_pairs(consensus, top_k or self.model_cfg.top_k)
        x_sel, y_sel = take(ps.points, src_idx), take(pt.points, tgt_idx)  # (B, K, 3)
        coarse = self._solve(x_sel, y_sel, weights)
        return Pooled(logits, consensus, src_idx, tgt_idx, weights, x_sel, y_sel, coarse)

    def in_metres(self, T: torch.Tensor, src_enc: Encoded, tgt_enc: Encoded) -> torch.Tensor:
        """A ``(B, 4, 4)`` transform between the rescaled clouds of a pair, in metres."""
        return self._to_metres(T, src_enc.centre, tgt_enc.centre)

    def _solve(self, src: torch.Tensor, tgt: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """The weighted SVD of pairs ``(B, K, 3)`` (rescaled units); at inference the robust
        one (spatial consistency, re-solves without outliers) when the config asks for it."""
        cfg = self.model_cfg
        if self.training or not (cfg.consistency_sigma > 0 or cfg.robust_iterations > 0):
            return solve(src, tgt, weights)
        sigma, inlier = cfg.consistency_sigma / self.scale, cfg.robust_inlier / self.scale
        return robust_solve(src, tgt, weights, sigma, inlier, cfg.robust_iterations)

    def match(
        self,
        src_enc: Encoded,
        tgt_enc: Encoded,
        top_k: int | None = None,
        pooled: Pooled | None = None,
    ) -> dict[str, torch.Tensor]:
        """Registers encoded source clouds onto encoded target clouds (see :meth:`forward`).

        ``pooled``: this pair's :meth:`pool` (computed when ``None``).
        """
        cfg = self.model_cfg
        xs, B = src_enc.xy, src_enc.xy.shape[0]
        cs, ct = src_enc.centre, tgt_enc.centre
        pt = tgt_enc.levels[-2]
        px, py = src_enc.levels[-2].points, pt.points
        pooled = self.pool(src_enc, tgt_enc, top_k) if pooled is None else pooled
        logits, consensus, weights = pooled.logits, pooled.consensus, pooled.weights
        src_idx, tgt_idx, coarse = pooled.src_idx, pooled.tgt_idx, pooled.coarse
        x_sel, y_sel = pooled.x_sel, pooled.y_sel
        # Refinement: decoder points are the input points; pooled points are a subset of them.
        extra: dict[str, torch.Tensor] = {}
        if self.local:
            refined, extra = self._rematch(src_enc, tgt_enc, x_sel, src_idx, weights, coarse)
            relocated, theta = x_sel, extra.pop('theta')
            extra['rematch_src'] = extra['rematch_src'] * self.scale + cs[:, None]
            extra['rematch_points'] = extra['rematch_points'] * self.scale + ct[:, None]
            extra['tgt_points'] = tgt_enc.xy * self.scale + ct[:, None]
        else:
            tgt_dec_sel = take(tgt_enc.dec, take(pt.idx[:, :, None], tgt_idx).squeeze(-1))
            relocated, theta, _ = self.denoiser(x_sel, xs, src_enc.dec, tgt_dec_sel)
            refined = self._solve(relocated, y_sel, weights)
        hyps = []
        if not self.training and cfg.hypotheses:
            inlier = cfg.hypothesis_inlier / self.scale
            hyps = next_hypotheses(x_sel, y_sel, weights, coarse, inlier, cfg.hypotheses)
        candidates = (
            torch.stack([self._to_metres(T, cs, ct) for T in hyps], dim=1)
            if hyps
            else xs.new_zeros((B, 0, 4, 4))
        )
        s = self.scale
        return {
            'coarse': self._to_metres(coarse, cs, ct),
            'refined': self._to_metres(refined, cs, ct),
            'consensus': consensus,
            'logits': logits,
            'src_idx': src_idx,
            'tgt_idx': tgt_idx,
            'weights': weights,
            'src_pooled': px * s + cs[:, None],
            'tgt_pooled': py * s + ct[:, None],
            'src_selected': x_sel * s + cs[:, None],
            'tgt_selected': y_sel * s + ct[:, None],
            'relocated': relocated * s + cs[:, None],
            'theta': theta,
            'candidates': candidates,
            **extra,
        }

    def _rematch(
        self,
        src_enc: Encoded,
        tgt_enc: Encoded,
        x_sel: torch.Tensor,
        src_idx: torch.Tensor,
        weights: torch.Tensor,
        coarse: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The ``'local'`` refinement: re-matched targets, then a weighted solve.

        Source points: the ``K`` selected ones (``refine_source: 'selected'``, weights = the
        pooling weights x the learned confidence) or every decoder point (``'dense'``, weights
        = the confidence). Returns ``refined (B, 4, 4)`` (rescaled units) and ``rematch_src``
        / ``rematch_points`` ``(B, S, 3)`` (source points and their re-matched targets, rescaled
        units), ``rematch_weights (B, S)``, ``theta (B, S, P)``.
        """
        if self.architecture.refine_source == 'dense':
            pts, feats, base = src_enc.xy, src_enc.dec, torch.ones_like(src_enc.xy[..., 0])
        else:
            ps = src_enc.levels[-2]
            pts = x_sel
            feats = take(src_enc.dec, take(ps.idx[:, :, None], src_idx).squeeze(-1))
            base = weights
        y_star, conf, theta, _ = self.rematcher(pts, feats, coarse, tgt_enc.xy, tgt_enc.dec)
        w = base * conf
        refined = self._solve(pts, y_star, w)
        return refined, {
            'rematch_src': pts,
            'rematch_points': y_star,
            'rematch_weights': w,
            'theta': theta,
        }

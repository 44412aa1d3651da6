"""The encoder's learned part through ``torch.compile`` (``model.engine: compile``).

Measured side by side with eager PyTorch, ONNX Runtime and OpenVINO
(docs/notes/2026-12-18-inference-engines.md,
``tools/bench_engines.py``): on one CPU thread ``torch.compile`` of the *dense* embed (every
neighbourhood slot computed, so that no branch depends on the data) takes 0.65-0.72 of the
eager, packed embed; the other engines were slower than eager. Same features to ~4e-6.

What it costs: the first compile takes ~90 s on a 2-core host with an empty inductor cache
(``TORCHINDUCTOR_CACHE_DIR``, default ``/tmp/torchinductor_$USER``), 2-5 s from it; it needs a
C++ compiler at run time. So it is opt-in, and paid in :meth:`NetworkEstimator.warm_up`. A
compile that fails (no compiler, an old torch) logs a warning and leaves the network eager.

Only the shape it was compiled for is run compiled (batch 1, ``preprocess.num_points``): a
different one (a training batch, a smaller cloud) runs eager rather than recompiling, and so
does anything with autograd on.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import torch

from relato_core.geometry import gather
from relato_core.model.attention import relative_positions
from relato_core.model.encoder import Level, input_features, take

__all__ = ['CompiledEmbed', 'dense_embed', 'levels_of']

_LOG = logging.getLogger(__name__)


def dense_embed(
    net: Any,
    xy: torch.Tensor,
    hoods: list[tuple[torch.Tensor, torch.Tensor]],
    sels: list[torch.Tensor],
    interp: list[tuple[torch.Tensor, torch.Tensor]],
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """:meth:`ReLaTo.embed` of ``net`` with every neighbourhood slot computed (no packing):
    the same layers and values (to float rounding), with the relative positions taken here so
    that no branch depends on the data. Returns each level's features and the decoder's."""
    enc = net.encoder
    points, h = xy, enc.stem(input_features(xy, net.yaw))
    levels: list[Level] = []
    for block, (idx, mask), sel in zip(enc.blocks, hoods[:-1], sels, strict=True):
        rel = relative_positions(points, gather(points, idx), block[0].attn.yaw_canonical)
        for layer in block:
            h = layer(points, h, (idx, mask, rel))
        levels.append(Level(points, h, None))
        points, h = take(points, sel), take(h, sel)
    idx, mask = hoods[-1]
    rel = relative_positions(points, gather(points, idx), enc.middle.attn.yaw_canonical)
    levels.append(Level(points, enc.middle(points, h, (idx, mask, rel)), None))
    return [lv.feats for lv in levels], net.decoder(levels, interp)


class CompiledEmbed:
    """``torch.compile`` of :func:`dense_embed` for one network, used by :meth:`ReLaTo.encode`
    where it applies (see the module docstring). Calls are serialised (the estimator may be
    shared between threads; torch runs one thread here anyway).

    Args:
        net: the :class:`~relato_core.model.network.ReLaTo` (eval mode).
        num_points: the only cloud size run compiled.
    """

    def __init__(self, net: Any, num_points: int) -> None:
        self.num_points = int(num_points)
        self.failed = ''  # why it runs eager after all
        self._lock = threading.Lock()

        def embed(xy, hoods, sels, interp):
            return dense_embed(net, xy, hoods, sels, interp)

        self._fn = torch.compile(embed, dynamic=False)

    def applies(self, xy: torch.Tensor) -> bool:
        """Whether ``xy (B, N, 3)`` runs compiled: batch 1 of the compiled size, no autograd,
        and no failed compile."""
        return (
            not self.failed
            and not torch.is_grad_enabled()
            and xy.shape[0] == 1
            and xy.shape[1] == self.num_points
        )

    def __call__(
        self, xy: torch.Tensor, structure: Any
    ) -> tuple[list[Level], torch.Tensor] | None:
        """The levels and decoder features of ``xy`` (canonical order, rescaled) with its
        :class:`Structure`, or ``None`` when the compile failed (run eager)."""
        with self._lock:
            if self.failed:
                return None
            try:
                feats = self._fn(xy, structure.hoods, structure.sels, structure.interp)
            except Exception as err:  # noqa: BLE001 - any compiler failure: stay eager
                self.failed = _summary(err)
                _LOG.warning('model.engine compile failed, running eager: %s', self.failed)
                return None
        level_feats, dec = feats
        return levels_of(xy, structure.sels, level_feats), dec


def levels_of(
    xy: torch.Tensor, sels: list[torch.Tensor], feats: list[torch.Tensor]
) -> list[Level]:
    """The encoder's :class:`Level` list from each level's features (an engine's outputs):
    the points and input indices of each level follow ``xy (B, N, 3)`` through the FPS
    selections ``sels``, as :meth:`Encoder.forward` keeps them."""
    B, N, _ = xy.shape
    pts, idx = xy, torch.arange(N, device=xy.device).expand(B, N)
    levels = []
    for i, f in enumerate(feats):
        levels.append(Level(pts, f, idx))
        if i < len(sels):
            pts, idx = take(pts, sels[i]), torch.gather(idx, 1, sels[i])
    return levels


def _summary(err: Exception) -> str:
    """The first two lines of a compile error (inductor's first line is only "backend='inductor'
    raised:"; the second names the failure, e.g. ``CppCompileError: C++ compile error``)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return f'{type(err).__name__}: {" / ".join(lines[:2])}'[:300]

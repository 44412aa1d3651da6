"""The network as a numpy-in, numpy-out estimator with the shipped weights.

Example:
    >>> est = NetworkEstimator(RelatoConfig())  # doctest: +SKIP
    >>> out = est.estimate(source_scan, target_scan)  # doctest: +SKIP
    >>> out.refined  # (4, 4) float64 T_target_source  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from relato_core.config import ModelConfig, PreprocessConfig, RelatoConfig, lifetime
from relato_core.errors import DataError, WeightsError
from relato_core.model.network import ReLaTo
from relato_core.model.serialization import configs_of, load_checkpoint
from relato_core.preprocess import PreparedCloud, preprocess

__all__ = [
    'NETWORK_PREPROCESS',
    'NetworkEstimate',
    'NetworkEstimator',
    'check_preprocess',
    'default_weights_path',
    'load_network',
]

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / 'weights'
# Fields of the model section that may differ from the training config at inference.
RUNTIME_FIELDS = tuple(
    f.name for f in dataclasses.fields(ModelConfig) if lifetime('model', f.name) == 'runtime'
)
# Preprocess fields that shape the network's input: they must match the checkpoint's.
NETWORK_PREPROCESS = ('min_range', 'max_range', 'voxel_size', 'num_random', 'num_points')


@dataclass
class NetworkEstimate:
    """The network's answer for one pair (all transforms ``T_target_source``, metres).

    Attributes:
        coarse: ``(4, 4)`` float64 from the softmax pooling.
        refined: ``(4, 4)`` float64 after target-guided denoising.
        candidates: extra ``(4, 4)`` hypotheses from the next-best consensus clusters.
        weights: ``(K,)`` consensus weights of the selected pairs.
        timings: ms: ``preprocess``, ``network``, ``total``.
        source: the prepared source cloud (its ``refine_points`` serve the refiner).
        target: the prepared target cloud.
        passes: network passes run (``model.iterations`` caps them).
    """

    coarse: np.ndarray
    refined: np.ndarray
    candidates: list[np.ndarray] = field(default_factory=list)
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    timings: dict[str, float] = field(default_factory=dict)
    source: PreparedCloud | None = None
    target: PreparedCloud | None = None
    passes: int = 1


def default_weights_path(variant: str) -> Path:
    """``relato_core/weights/relato_<variant>.pt``."""
    return WEIGHTS_DIR / f'relato_{variant}.pt'


def check_preprocess(trained: PreprocessConfig, runtime: PreprocessConfig, path: Path) -> None:
    """Refuses a preprocessing that feeds the network other clouds than it was trained on.

    Raises:
        WeightsError: one of :data:`NETWORK_PREPROCESS` differs from the checkpoint's.
    """
    diff = [
        f'preprocess.{name} = {getattr(runtime, name)!r} (trained with {getattr(trained, name)!r})'
        for name in NETWORK_PREPROCESS
        if getattr(runtime, name) != getattr(trained, name)
    ]
    if diff:
        raise WeightsError(
            f'{path} was trained on other input clouds: {"; ".join(diff)}. Use the '
            "checkpoint's preprocessing, or weights trained with yours"
        )


def load_network(
    model_cfg: ModelConfig, pre_cfg: PreprocessConfig | None = None
) -> tuple[ReLaTo, ModelConfig]:
    """The network for ``model_cfg`` with its weights (``default``, ``none`` or a path).

    The architecture comes from the checkpoint's own training config; the runtime fields
    (device, threads, top_k, hypotheses) come from ``model_cfg``. With ``pre_cfg``, the
    checkpoint's preprocessing must agree with it (:func:`check_preprocess`).

    Raises:
        WeightsError: missing file, a checkpoint of another variant, weights that do not fit,
            or a preprocessing the network was not trained for.
    """
    if model_cfg.weights == 'none':
        net = ReLaTo(model_cfg)
        return net.to(model_cfg.device).eval(), model_cfg
    path = (
        default_weights_path(model_cfg.variant)
        if model_cfg.weights == 'default'
        else Path(model_cfg.weights)
    )
    if not path.is_file():
        raise WeightsError(
            f'no weights for variant {model_cfg.variant!r} at {path} '
            "(train them with `relato train`, or set model.weights: 'none')"
        )
    data = load_checkpoint(path)
    trained, trained_pre = configs_of(data)
    if pre_cfg is not None:
        check_preprocess(trained_pre, pre_cfg, path)
    if trained.variant != model_cfg.variant:
        raise WeightsError(
            f'{path} holds a {trained.variant!r} network, model.variant is {model_cfg.variant!r}'
        )
    runtime = {name: getattr(model_cfg, name) for name in RUNTIME_FIELDS}
    cfg = dataclasses.replace(trained, **runtime)
    net = ReLaTo(cfg)
    try:
        net.load_state_dict(data['state_dict'])
    except (RuntimeError, KeyError) as err:
        raise WeightsError(f'{path} does not fit the network its config describes: {err}') from err
    return net.to(cfg.device).eval(), cfg


class NetworkEstimator:
    """Loads the network once; estimates ``T_target_source`` for numpy clouds.

    Args:
        cfg: the whole configuration (``model`` and ``preprocess`` sections are used).

    Raises:
        WeightsError: see :func:`load_network`.
    """

    def __init__(self, cfg: RelatoConfig | None = None) -> None:
        self.cfg = (cfg or RelatoConfig()).validate()
        if self.cfg.model.threads > 0:
            torch.set_num_threads(self.cfg.model.threads)
        self.net, self.model_cfg = load_network(self.cfg.model, self.cfg.preprocess)
        self.device = torch.device(self.model_cfg.device)

    def prepare(self, points: np.ndarray | PreparedCloud) -> PreparedCloud:
        """Pre-processes a raw ``(N, 3+)`` cloud (a :class:`PreparedCloud` passes through)."""
        if isinstance(points, PreparedCloud):
            return points
        return preprocess(points, self.cfg.preprocess, self.cfg.preprocess.seed)

    def _passes(
        self, src: PreparedCloud, tgt: PreparedCloud
    ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], np.ndarray, int]:
        """Runs the network up to ``model.iterations`` times.

        After each pass the source cloud is moved by the composed coarse estimate and the
        network runs again on it, as long as the last pass moved it by at least
        ``iterate_min_translation``: the yaw variant's features are taken about the sensor
        origin, so a pair several metres apart is first under-estimated (points are matched
        at similar ranges); once re-centred it is a near pair. Network only: no other stage
        and no other points than the network's own.

        Returns:
            ``(coarse, refined, candidates, weights, passes)``, transforms composed
            ``T_target_source``.
        """
        cfg = self.model_cfg
        tgt_t = torch.from_numpy(tgt.net_points).to(self.device)[None]
        base = src.net_points
        pts = base
        moved = np.eye(4)
        passes = 0
        while True:
            with torch.inference_mode():
                out = self.net(torch.from_numpy(pts).to(self.device)[None], tgt_t)
            passes += 1
            step = out['coarse'][0].double().cpu().numpy()
            coarse = step @ moved
            refined = out['refined'][0].double().cpu().numpy() @ moved
            candidates = [c.double().cpu().numpy() @ moved for c in out['candidates'][0]]
            if passes >= cfg.iterations or (
                np.linalg.norm(step[:3, 3]) < cfg.iterate_min_translation
            ):
                break
            moved = coarse
            pts = (base @ moved[:3, :3].T + moved[:3, 3]).astype(base.dtype)
        weights = out['weights'][0].double().cpu().numpy()
        return coarse, refined, candidates, weights, passes

    def estimate(
        self, src_points: np.ndarray | PreparedCloud, tgt_points: np.ndarray | PreparedCloud
    ) -> NetworkEstimate:
        """Registers a source cloud onto a target cloud.

        Args:
            src_points: ``(N, 3+)`` metres, or a prepared cloud.
            tgt_points: ``(M, 3+)`` metres, or a prepared cloud.

        Returns:
            The estimate (``refined`` maps source coordinates into the target frame).

        Raises:
            DataError: malformed or nearly empty clouds.
        """
        t0 = time.perf_counter()
        src, tgt = self.prepare(src_points), self.prepare(tgt_points)
        if src.net_points.shape != tgt.net_points.shape:
            raise DataError(
                f'prepared clouds differ in size: {src.net_points.shape} vs {tgt.net_points.shape}'
            )
        t1 = time.perf_counter()
        coarse, refined, candidates, weights, passes = self._passes(src, tgt)
        t2 = time.perf_counter()
        return NetworkEstimate(
            coarse=coarse,
            refined=refined,
            candidates=candidates,
            weights=weights,
            passes=passes,
            timings={
                'preprocess': 1e3 * (t1 - t0),
                'network': 1e3 * (t2 - t1),
                'total': 1e3 * (t2 - t0),
            },
            source=src,
            target=tgt,
        )

"""Stage 2, coarse: the global estimate, from no prior.

``network``: the ReLaTo network's coarse and refined transforms and its next-best candidates;
``fpfh``: FPFH + RANSAC (:mod:`relato_core.classical`); ``none``: nothing (identity or the
initial guess). Chosen by ``pipeline.coarse`` from :data:`COARSE`. Each is called as
``stage(src, tgt, seed=None)``: ``seed``, an optional start (the initial guess, with
``pipeline.seed_network``), only tells the network where its first pass starts; the estimate
is still global (its later passes correct a wrong start), and the other stages ignore it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.stages.prepare import Cloud

__all__ = [
    'COARSE',
    'Coarse',
    'NetworkCoarse',
    'FpfhCoarse',
    'NoCoarse',
    'get_coarse',
    'network_coarse',
]


@dataclass
class Coarse:
    """The global stage's answer (``T_target_source`` each)."""

    coarse: np.ndarray | None = None
    refined: np.ndarray | None = None
    candidates: list[np.ndarray] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    labels: tuple[str, str] = ('refined', 'coarse')  # names of (refined, coarse) hypotheses


class NetworkCoarse:
    """The network's estimate. ``network()`` returns the shared, loaded estimator."""

    def __init__(self, network: Callable[[], Any]) -> None:
        self.network = network

    def encode(self, cloud: Cloud, seed: np.ndarray | None = None) -> Any:
        """Encodes one prepared cloud ahead of :meth:`__call__` (the estimator caches it),
        moved by ``seed`` where the network starts there (a source; see
        :meth:`~relato_core.model.inference.NetworkEstimator.seed`).

        Returns:
            The :class:`~relato_core.model.network.Encoded` (``None`` without a prepared cloud).
        """
        if cloud.prepared is None:
            return None
        return self.network().encode(cloud.prepared, seed)[0]

    def first_start(self, start: np.ndarray) -> np.ndarray | None:
        """``start`` where the network's first pass would start there, else ``None`` (the
        registrar asks for it by this name; ``FpfhCoarse.seed`` is RANSAC's random seed)."""
        return self.network().seed(start)

    def encoded(self, cloud: Cloud) -> bool:
        """Whether the cloud's own encoding is cached (``True`` without a prepared cloud:
        nothing to encode)."""
        return cloud.prepared is None or self.network().encoded(cloud.prepared)

    def __call__(self, src: Cloud, tgt: Cloud, seed: np.ndarray | None = None) -> Coarse:
        return network_coarse(self.network().estimate(src.prepared, tgt.prepared, seed))


def network_coarse(est: Any) -> Coarse:
    """The :class:`Coarse` of a network estimate (a ``NetworkEstimate``, or a mapping with
    its ``coarse``, ``refined``, ``candidates`` and ``timings``: the helper process's reply)."""
    get = est.get if isinstance(est, dict) else lambda name, default=None: getattr(est, name)
    return Coarse(
        np.asarray(get('coarse'), np.float64),
        np.asarray(get('refined'), np.float64),
        [np.asarray(T, np.float64) for T in (get('candidates') or [])],
        dict(get('timings') or {}),
    )


class FpfhCoarse:
    """FPFH + RANSAC on the refiner's clouds (re-gridded when ``voxel`` is coarser)."""

    def __init__(self, voxel: float, grid: float, max_iterations: int, seed: int) -> None:
        self.voxel = voxel
        self.downsample = voxel > grid
        self.max_iterations = max_iterations
        self.seed = seed

    def __call__(self, src: Cloud, tgt: Cloud, seed: np.ndarray | None = None) -> Coarse:
        from relato_core.classical import fpfh_cloud, ransac_fpfh

        s, s_f = fpfh_cloud(src.points, self.voxel, downsample=self.downsample)
        t, t_f = fpfh_cloud(tgt.points, self.voxel, downsample=self.downsample)
        T, _ = ransac_fpfh(s, s_f, t, t_f, self.voxel, self.max_iterations, 0.999, self.seed)
        return Coarse(coarse=T, refined=T, labels=('fpfh', 'fpfh'))


class NoCoarse:
    """No global estimate: the hypotheses are the initial guess (or the identity)."""

    def __call__(self, src: Cloud, tgt: Cloud, seed: np.ndarray | None = None) -> Coarse:
        return Coarse()


def _network(config: RelatoConfig, network: Callable[[], Any]) -> NetworkCoarse:
    return NetworkCoarse(network)


def _fpfh(config: RelatoConfig, network: Callable[[], Any]) -> FpfhCoarse:
    return get_fpfh(config)


def _none(config: RelatoConfig, network: Callable[[], Any]) -> NoCoarse:
    return NoCoarse()


def get_fpfh(config: RelatoConfig) -> FpfhCoarse:
    """FPFH + RANSAC as ``pipeline.fpfh_voxel`` and ``ransac_max_iterations`` set it."""
    p, pre = config.pipeline, config.preprocess
    return FpfhCoarse(p.fpfh_voxel, pre.refine_voxel_size, p.ransac_max_iterations, pre.seed)


# pipeline.coarse -> factory(config, network)
COARSE: dict[str, Callable[[RelatoConfig, Callable[[], Any]], Any]] = {
    'network': _network,
    'fpfh': _fpfh,
    'none': _none,
}


def get_coarse(config: RelatoConfig, network: Callable[[], Any]) -> Any:
    """The coarse stage named by ``pipeline.coarse`` (``network`` loads the estimator lazily)."""
    return COARSE[config.pipeline.coarse](config, network)

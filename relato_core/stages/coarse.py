"""Stage 2, coarse: the global estimate, from no prior.

``network``: the ReLaTo network's coarse and refined transforms and its next-best candidates;
``fpfh``: FPFH + RANSAC (:mod:`relato_core.classical`); ``none``: nothing (identity or the
initial guess). Chosen by ``pipeline.coarse`` from :data:`COARSE`; what each can do is
declared (:class:`CoarseStage`, :mod:`relato_core.stage_registry`). Each is called as
``stage(src, tgt, seed=None)``: ``seed``, an optional start (the initial guess, with
``hypotheses.seed_network``), only tells the network where its first pass starts; the estimate
is still global (its later passes correct a wrong start), and the other stages ignore it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from relato_core.config import FpfhConfig, RelatoConfig
from relato_core.stage_registry import CoarseAbilities, coarse_abilities, reads
from relato_core.stages.prepare import Cloud

if TYPE_CHECKING:
    from relato_core.model.inference import NetworkEstimator
    from relato_core.model.network import Encoded

__all__ = [
    'COARSE',
    'Coarse',
    'CoarseStage',
    'NetworkCoarse',
    'FpfhCoarse',
    'NoCoarse',
    'get_coarse',
    'get_fpfh',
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
    unfinished: bool = False  # stopped at its ``passes`` while it wanted another (stops_early)


class CoarseStage(Protocol):
    """A coarse stage: its declared :class:`~relato_core.stage_registry.CoarseAbilities` say
    which of the methods below do anything (a caller asks ``abilities``, never the type)."""

    abilities: ClassVar[CoarseAbilities]

    def __call__(
        self, src: Cloud, tgt: Cloud, seed: np.ndarray | None = None, passes: int | None = None
    ) -> Coarse:
        """The global estimate (``seed``: the first pass's start, ``accepts_seed`` only;
        ``passes``: at most this many passes, ``stops_early`` only)."""
        ...

    def encode(self, cloud: Cloud, seed: np.ndarray | None = None) -> Encoded | None:
        """``can_encode``: the cloud encoded ahead of the call (else ``None``)."""
        ...

    def first_start(self, start: np.ndarray) -> np.ndarray | None:
        """``accepts_seed``: where the first pass starts for ``start`` (else ``None``)."""
        ...

    def encoded(self, cloud: Cloud) -> bool:
        """Whether the cloud's own encoding is ready (``True`` where nothing encodes)."""
        ...


class _Classical:
    """The methods of a coarse stage that neither encodes nor starts from a seed."""

    def encode(self, cloud: Cloud, seed: np.ndarray | None = None) -> Encoded | None:
        return None

    def first_start(self, start: np.ndarray) -> np.ndarray | None:
        return None

    def encoded(self, cloud: Cloud) -> bool:
        return True


class NetworkCoarse:
    """The network's estimate. ``network()`` returns the shared, loaded estimator."""

    abilities: ClassVar[CoarseAbilities] = coarse_abilities('network')

    def __init__(self, network: Callable[[], NetworkEstimator]) -> None:
        self.network = network

    def encode(self, cloud: Cloud, seed: np.ndarray | None = None) -> Encoded | None:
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
        """``start`` where the network's first pass would start there, else ``None``."""
        return self.network().seed(start)

    def encoded(self, cloud: Cloud) -> bool:
        """Whether the cloud's own encoding is cached (``True`` without a prepared cloud:
        nothing to encode)."""
        return cloud.prepared is None or self.network().encoded(cloud.prepared)

    def __call__(
        self, src: Cloud, tgt: Cloud, seed: np.ndarray | None = None, passes: int | None = None
    ) -> Coarse:
        est = self.network().estimate(src.prepared, tgt.prepared, seed, passes=passes)
        return network_coarse(est)


def network_coarse(est: Any) -> Coarse:
    """The :class:`Coarse` of a network estimate (a ``NetworkEstimate``, or a mapping with
    its ``coarse``, ``refined``, ``candidates`` and ``timings``: the helper process's reply)."""
    get = est.get if isinstance(est, dict) else lambda name, default=None: getattr(est, name)
    return Coarse(
        np.asarray(get('coarse'), np.float64),
        np.asarray(get('refined'), np.float64),
        [np.asarray(T, np.float64) for T in (get('candidates') or [])],
        dict(get('timings') or {}),
        unfinished=bool(get('unfinished', False)),
    )


class FpfhCoarse(_Classical):
    """FPFH + RANSAC on the refiner's clouds (re-gridded when ``fpfh.voxel`` is coarser than
    the refiner's grid ``grid``; ``seed``: RANSAC's random seed)."""

    abilities: ClassVar[CoarseAbilities] = coarse_abilities('fpfh')

    def __init__(self, config: FpfhConfig, grid: float, seed: int) -> None:
        self.config = config
        self.downsample = config.voxel > grid
        self.seed = seed

    def __call__(
        self, src: Cloud, tgt: Cloud, seed: np.ndarray | None = None, passes: int | None = None
    ) -> Coarse:
        from relato_core.classical import fpfh_cloud, ransac_fpfh

        voxel = self.config.voxel
        s, s_f = fpfh_cloud(src.points, voxel, downsample=self.downsample)
        t, t_f = fpfh_cloud(tgt.points, voxel, downsample=self.downsample)
        iterations = self.config.ransac_max_iterations
        T, _ = ransac_fpfh(s, s_f, t, t_f, voxel, iterations, 0.999, self.seed)
        return Coarse(coarse=T, refined=T, labels=('fpfh', 'fpfh'))


class NoCoarse(_Classical):
    """No global estimate: the hypotheses are the initial guess (or the identity)."""

    abilities: ClassVar[CoarseAbilities] = coarse_abilities('none')

    def __call__(
        self, src: Cloud, tgt: Cloud, seed: np.ndarray | None = None, passes: int | None = None
    ) -> Coarse:
        return Coarse()


Network = Callable[[], 'NetworkEstimator']  # the shared estimator, loaded on first call


@reads()  # the network is the registrar's (relato_core.registrar.Network)
def _network(config: RelatoConfig, network: Network) -> CoarseStage:
    return NetworkCoarse(network)


@reads('relato_core.stages.coarse:get_fpfh')
def _fpfh(config: RelatoConfig, network: Network) -> CoarseStage:
    return get_fpfh(config)


@reads()
def _none(config: RelatoConfig, network: Network) -> CoarseStage:
    return NoCoarse()


@reads('preprocess', 'fpfh')
def get_fpfh(config: RelatoConfig) -> FpfhCoarse:
    """FPFH + RANSAC of the ``fpfh`` section on the refiner's grid."""
    pre = config.preprocess
    return FpfhCoarse(config.fpfh, pre.refine_voxel_size, pre.seed)


# pipeline.coarse -> factory(config, network); the names and abilities: stage_registry
COARSE: dict[str, Callable[[RelatoConfig, Network], CoarseStage]] = {
    'network': _network,
    'fpfh': _fpfh,
    'none': _none,
}


@reads('pipeline', *COARSE.values())
def get_coarse(config: RelatoConfig, network: Network) -> CoarseStage:
    """The coarse stage named by ``pipeline.coarse`` (``network`` loads the estimator lazily)."""
    return COARSE[config.pipeline.coarse](config, network)

"""The network as a numpy-in, numpy-out estimator with the shipped weights.

Example:
    >>> est = NetworkEstimator(RelatoConfig())  # doctest: +SKIP
    >>> out = est.estimate(source_scan, target_scan)  # doctest: +SKIP
    >>> out.refined  # (4, 4) float64 T_target_source  # doctest: +SKIP
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from relato_core.config import ArchitectureConfig, ModelConfig, PreprocessConfig, RelatoConfig
from relato_core.errors import DataError, WeightsError
from relato_core.model import kernels
from relato_core.model.network import Encoded, ReLaTo
from relato_core.model.serialization import configs_of, load_checkpoint
from relato_core.preprocess import PreparedCloud, preprocess
from relato_core.preprocess import warm_up as preprocess_warm_up
from relato_core.runtime import keep_heap

__all__ = [
    'NETWORK_PREPROCESS',
    'NetworkEstimate',
    'NetworkEstimator',
    'check_preprocess',
    'default_weights_path',
    'load_network',
]

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / 'weights'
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
        timings: ms: ``preprocess``, ``network`` (``encode`` of the clouds not cached, then
            ``match``), ``total``; ``cached``: 0, 1 or 2 clouds whose encoding was reused.
        source: the prepared source cloud (its ``refine_points`` serve the refiner).
        target: the prepared target cloud.
        passes: network passes run (``model.iterations`` caps them).
        unfinished: it stopped at the ``passes`` asked of :meth:`NetworkEstimator.estimate`
            while the last pass still moved the source by ``iterate_min_translation`` or more
            (``model.iterations`` would have run another).
    """

    coarse: np.ndarray
    refined: np.ndarray
    candidates: list[np.ndarray] = field(default_factory=list)
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    timings: dict[str, float] = field(default_factory=dict)
    source: PreparedCloud | None = None
    target: PreparedCloud | None = None
    passes: int = 1
    unfinished: bool = False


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
    model_cfg: ModelConfig,
    pre_cfg: PreprocessConfig | None = None,
    architecture: ArchitectureConfig | None = None,
) -> tuple[ReLaTo, ArchitectureConfig]:
    """The network for ``model_cfg`` with its weights (``default``, ``none`` or a path).

    The architecture comes from the checkpoint (``architecture`` serves only an untrained
    network, ``weights: 'none'``; default: the config's); the run-time settings (device,
    threads, top_k, hypotheses, ...) are ``model_cfg``'s. With ``pre_cfg``, the checkpoint's
    preprocessing must agree with it (:func:`check_preprocess`).

    Returns:
        ``(network, its architecture)``.

    Raises:
        WeightsError: missing file, a checkpoint of another variant, weights that do not fit,
            or a preprocessing the network was not trained for.
    """
    if model_cfg.weights == 'none':
        arch = architecture or ArchitectureConfig()
        return ReLaTo(arch, model_cfg).to(model_cfg.device).eval(), arch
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
    stored = configs_of(data)
    if pre_cfg is not None:
        check_preprocess(stored.preprocess, pre_cfg, path)
    if stored.model.variant != model_cfg.variant:
        raise WeightsError(
            f'{path} holds a {stored.model.variant!r} network, model.variant is '
            f'{model_cfg.variant!r}'
        )
    net = ReLaTo(stored.architecture, model_cfg)
    try:
        net.load_state_dict(data['state_dict'])
    except (RuntimeError, KeyError) as err:
        raise WeightsError(f'{path} does not fit the network its config describes: {err}') from err
    return net.to(model_cfg.device).eval(), stored.architecture


class NetworkEstimator:
    """Loads the network once; estimates ``T_target_source`` for numpy clouds.

    The encodings of the last ``cache_size`` prepared clouds are kept (keyed by the
    :class:`PreparedCloud` object, which the pipeline itself caches per scan, and the start it
    was moved by): in odometry each scan is the source of one pair and the target of the next,
    so it is encoded once. Thread-safe (one estimator may serve several pipelines).

    Args:
        cfg: the whole configuration (``model``, ``preprocess`` and, for an untrained
            network, ``architecture`` are used).
        cache_size: encodings kept (0 disables the cache).

    Raises:
        WeightsError: see :func:`load_network`.
    """

    def __init__(self, cfg: RelatoConfig | None = None, cache_size: int = 4) -> None:
        self.cfg = (cfg or RelatoConfig()).validate()
        if self.cfg.model.threads > 0:
            torch.set_num_threads(self.cfg.model.threads)
        if self.cfg.pipeline.keep_heap:
            keep_heap()  # process-wide: the encoder's temporaries reuse the heap (once)
        self.model_cfg = self.cfg.model
        self.net, self.architecture = load_network(
            self.cfg.model, self.cfg.preprocess, self.cfg.architecture
        )
        self.device = torch.device(self.model_cfg.device)
        if self.model_cfg.engine == 'compile':
            from relato_core.model.compiled import CompiledEmbed

            self.net.engine = CompiledEmbed(self.net, self.cfg.preprocess.num_points)
        self.cache_size = cache_size
        self._cache_lock = threading.Lock()
        # (id(prepared), start) -> (prepared, encoding); the cloud is held so that its id stays
        # unique; start: the seed's bytes (None: the cloud as it is)
        self._cache: dict[tuple[int, bytes | None], tuple[PreparedCloud, Encoded]] = {}

    def warm_up(self, passes: int = 2) -> None:
        """Runs the network ``passes`` times on a synthetic cloud, so that a live system's first
        real registration does not pay torch's first-call costs (~4x a later call here), nor
        ``model.engine: compile``'s compile (seconds to ~90 s), nor numba's for the voxel grid
        and the packed attention (~0.4 s to load the compiled kernels, ~2 s each to compile
        them the first time on a machine)."""
        n = self.cfg.preprocess.num_points
        rng = np.random.default_rng(0)
        xyz = rng.uniform(-20.0, 20.0, (n, 3)).astype(np.float32)
        xyz[:, 2] *= 0.1
        preprocess_warm_up(self.cfg.preprocess)
        kernels.warm_up()
        pts = torch.from_numpy(xyz).to(self.device)[None]
        with torch.inference_mode():
            for _ in range(passes):
                enc = self.net.encode(pts)
                self.net.match(enc, enc)

    @property
    def engine_status(self) -> str:
        """``'eager'``, ``'compile'`` or ``'eager (compile failed: ...)'`` (``model.engine``)."""
        engine = self.net.engine
        if engine is None:
            return 'eager'
        return f'eager (compile failed: {engine.failed})' if engine.failed else 'compile'

    def clear_cache(self) -> None:
        """Forgets the cached encodings (cold timings)."""
        with self._cache_lock:
            self._cache.clear()

    def seed(self, start: np.ndarray | None) -> np.ndarray | None:
        """The start the first pass uses of a given ``start`` (``T_target_source``, e.g. the
        odometry's constant-velocity prediction), ``None`` for the cloud as it is.

        A start that moves the source by at least ``model.iterate_min_translation`` is used:
        the network then matches a near pair in its first pass instead of under-estimating a
        far one and passing again (each pass: an encode and a match, ~45 ms on a KITTI scan).
        A smaller one is not: that first pass is the only one anyway, and the source's own
        encoding is the one the next pair reuses as its target. A wrong start costs nothing
        but that: the passes go on from where it led (see :meth:`_passes`).
        """
        if start is None:
            return None
        T = np.asarray(start, np.float64).reshape(4, 4)
        if not np.all(np.isfinite(T)):
            return None
        if np.linalg.norm(T[:3, 3]) < self.model_cfg.iterate_min_translation:
            return None
        return T

    def encode(
        self, prepared: PreparedCloud, start: np.ndarray | None = None
    ) -> tuple[Encoded, bool]:
        """The encoding of one prepared cloud (moved by ``start`` when :meth:`seed` uses it),
        from the cache when it is there.

        Returns:
            ``(encoding, cached)``.
        """
        start = self.seed(start)
        key = _key(prepared, start)
        with self._cache_lock:
            hit = self._cache.pop(key, None)
            if hit is not None and hit[0] is prepared:
                self._cache[key] = hit  # most recently used last
                return hit[1], True
        pts = prepared.net_points
        if start is not None:
            pts = (pts @ start[:3, :3].T + start[:3, 3]).astype(pts.dtype)
        with torch.inference_mode():
            enc = self.net.encode(torch.from_numpy(pts).to(self.device)[None])
        self._remember(key, prepared, enc)
        return enc, False

    def encoded(self, prepared: PreparedCloud) -> bool:
        """Whether the cloud's own encoding (no start) is in the cache."""
        with self._cache_lock:
            hit = self._cache.get(_key(prepared, None))
        return hit is not None and hit[0] is prepared

    def adopt(self, prepared: PreparedCloud, encoding: dict[str, Any]) -> None:
        """Caches an encoding of ``prepared`` (as it is) made by this network in another
        process (``Encoded.to_numpy()``), as if :meth:`encode` had made it here."""
        enc = Encoded.from_numpy(encoding, self.device)
        self._remember(_key(prepared, None), prepared, enc)

    def _remember(self, key: tuple, prepared: PreparedCloud, enc: Encoded) -> None:
        if self.cache_size <= 0:
            return
        with self._cache_lock:
            self._cache.pop(key, None)
            self._cache[key] = (prepared, enc)
            while len(self._cache) > self.cache_size:
                self._cache.pop(next(iter(self._cache)))

    def prepare(self, points: np.ndarray | PreparedCloud) -> PreparedCloud:
        """Pre-processes a raw ``(N, 3+)`` cloud (a :class:`PreparedCloud` passes through)."""
        if isinstance(points, PreparedCloud):
            return points
        return preprocess(points, self.cfg.preprocess, self.cfg.preprocess.seed)

    def _passes(
        self,
        src: PreparedCloud,
        tgt: PreparedCloud,
        start: np.ndarray | None = None,
        limit: int | None = None,
    ) -> dict[str, Any]:
        """Runs the network up to ``model.iterations`` times (``limit``: fewer).

        The clouds are encoded once (from the cache when they are there: in odometry the
        target is the previous scan's source). After each pass the source cloud is moved by
        the composed coarse estimate, re-encoded and matched again, as long as the last pass
        moved it by at least ``iterate_min_translation``: the yaw variant's features are taken
        about the sensor origin, so a pair several metres apart is first under-estimated
        (points are matched at similar ranges); once re-centred it is a near pair. The first
        pass starts from ``start`` where :meth:`seed` takes it. Network only: no other stage
        and no other points than the network's own.

        Returns:
            ``coarse``, ``refined``, ``candidates``, ``weights``, ``passes``, ``unfinished``
            (stopped by ``limit`` while another pass was due), ``cached`` (clouds whose first
            encoding was reused) and ``t_encoded`` (perf_counter after the first encodings);
            transforms composed ``T_target_source``.
        """
        cfg = self.model_cfg
        most = cfg.iterations if limit is None else max(1, min(int(limit), cfg.iterations))
        unfinished = False
        tgt_enc, tgt_hit = self.encode(tgt)  # first: in odometry the cached one
        seed = self.seed(start)
        src_enc, src_hit = self.encode(src, seed)
        t_encoded = time.perf_counter()
        base = src.net_points
        moved = np.eye(4) if seed is None else seed
        passes = 0
        with torch.inference_mode():
            while True:
                # the pooling first: a pass that is not the last needs only its coarse step
                pooled = self.net.pool(src_enc, tgt_enc)
                step = self.net.in_metres(pooled.coarse, src_enc, tgt_enc)[0]
                step = step.double().cpu().numpy()
                passes += 1
                far = np.linalg.norm(step[:3, 3]) >= cfg.iterate_min_translation
                if passes >= most or not far:
                    unfinished = far and passes < cfg.iterations
                    break
                moved = step @ moved
                pts = torch.from_numpy((base @ moved[:3, :3].T + moved[:3, 3]).astype(base.dtype))
                # a new structure: re-using the first one (as training does under its rigid
                # augmentations) lost 3-10 % of the 1.5-10 m pairs
                # (docs/notes/2026-12-16-every-scan-at-10hz.md)
                src_enc = self.net.encode(pts.to(self.device)[None])
            out = self.net.match(src_enc, tgt_enc, pooled=pooled)
        coarse = step @ moved
        refined = out['refined'][0].double().cpu().numpy() @ moved
        candidates = [c.double().cpu().numpy() @ moved for c in out['candidates'][0]]
        return {
            'coarse': coarse,
            'refined': refined,
            'candidates': candidates,
            'weights': out['weights'][0].double().cpu().numpy(),
            'passes': passes,
            'unfinished': unfinished,
            'cached': src_hit + tgt_hit,
            't_encoded': t_encoded,
            'seeded': seed is not None,
        }

    def estimate(
        self,
        src_points: np.ndarray | PreparedCloud,
        tgt_points: np.ndarray | PreparedCloud,
        start: np.ndarray | None = None,
        passes: int | None = None,
    ) -> NetworkEstimate:
        """Registers a source cloud onto a target cloud.

        Args:
            src_points: ``(N, 3+)`` metres, or a prepared cloud.
            tgt_points: ``(M, 3+)`` metres, or a prepared cloud.
            start: optional ``(4, 4)`` ``T_target_source`` the first pass starts from (see
                :meth:`seed`; the answer is still the network's own, not a refinement of it).
            passes: at most this many passes (``None``: ``model.iterations``); the estimate
                says whether it stopped early (``unfinished``). A later call on the same
                clouds reuses their cached encodings, so finishing costs only the passes left.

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
        res = self._passes(src, tgt, start, passes)
        t_enc = res['t_encoded']
        coarse, refined, candidates = res['coarse'], res['refined'], res['candidates']
        t2 = time.perf_counter()
        return NetworkEstimate(
            coarse=coarse,
            refined=refined,
            candidates=candidates,
            weights=res['weights'],
            passes=res['passes'],
            unfinished=res['unfinished'],
            timings={
                'preprocess': 1e3 * (t1 - t0),
                'encode': 1e3 * (t_enc - t1),
                'match': 1e3 * (t2 - t_enc),
                'network': 1e3 * (t2 - t1),
                'total': 1e3 * (t2 - t0),
                'cached': float(res['cached']),
                'seeded': float(res['seeded']),
            },
            source=src,
            target=tgt,
        )


def _key(prepared: PreparedCloud, start: np.ndarray | None) -> tuple[int, bytes | None]:
    return id(prepared), None if start is None else np.ascontiguousarray(start).tobytes()

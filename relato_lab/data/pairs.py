"""Training pairs at frame gaps, cached as pre-processed network clouds.

A :class:`PairCache` holds, for every frame used, a few pre-processed variants of its
``num_points`` cloud (each from a different random sampling and point dropout) and a list of
pairs ``(target frame, source frame, T_tgt_src)``. Building it costs one pre-processing per
variant; training then draws pairs, variants and augmentations from it at no cost. It saves to
and loads from one ``.npz``.

Sources: KITTI-format sequence folders (ground-truth poses, or ``reference_pairs_icp.txt`` for
a raw drive) and the HDL-64E simulator (``synth:N`` for about ``N`` simulated pairs, along
generated trajectories and real KITTI pose files).

A spec may carry options after its name, ``:key=value`` each: ``steps`` (frame gaps, ``1-12``
or ``1+5+10``; overrides the run's), ``max_m`` (drop pairs farther apart, metres), and for
``synth`` ``speed`` (m/s of generated trajectories), ``hz`` (scan rate: a lower rate spaces
the scans of the pose-file scenes farther apart), ``frames`` (scans per scene), ``sensor``
(a model of ``relato_lab.data.sensors.SENSORS``, ``hdl64`` by default; ``+``-separated names
alternate scene by scene), ``rolling`` (``1``: rolling acquisition, ``0`` the default) and
``scene`` (``street``, the default, or ``building``: hand-held walks through the simulated
buildings of :mod:`relato_lab.data.building`, one building per scene; ``speed`` does not apply)
and ``offset`` (each scene's scans start a random 0 to ``offset`` frames into its trajectory,
``0`` the default: a building's walk then covers more of its route than its first metres).
Example: ``synth:600:speed=12:steps=1-8`` (pairs 1.2 to ~10 m apart),
``synth:400:sensor=vlp16+os1-128:rolling=1``,
``synth:800:scene=building:sensor=os0-64+os1-64:hz=2:steps=2-12`` (pairs ~1.3 to ~8 m apart),
``../shared/data/kitti_raw_drive_22frames:steps=1-12``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relato_core.config import PreprocessConfig
from relato_core.errors import DataError
from relato_core.preprocess import preprocess
from relato_lab.data.augment import augment_pair, dropout, recentre, swap
from relato_lab.data.kitti import KittiSequence

__all__ = [
    'PairCache',
    'sequence_pairs',
    'cache_sequence',
    'cache_synth',
    'build_cache',
    'sample_batch',
    'parse_spec',
    'parse_steps',
    'reference_chain',
]


@dataclass
class PairCache:
    """Pre-processed frames and the pairs between them.

    Attributes:
        clouds: ``(F, V, N, 3)`` float32: ``V`` variants of each of ``F`` frames.
        pairs: ``(P, 2)`` int: (target frame, source frame) rows into ``clouds``.
        transforms: ``(P, 4, 4)`` float64 ``T_tgt_src``.
        names: ``(F,)`` a label per frame (``source:frame``).
    """

    clouds: np.ndarray
    pairs: np.ndarray
    transforms: np.ndarray
    names: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.pairs)

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            clouds=self.clouds,
            pairs=self.pairs,
            transforms=self.transforms,
            names=np.array(self.names),
        )

    @classmethod
    def load(cls, path: str | Path) -> PairCache:
        try:
            with np.load(path) as data:
                return cls(data['clouds'], data['pairs'], data['transforms'], list(data['names']))
        except (OSError, KeyError, ValueError) as err:
            raise DataError(f'cannot read pair cache {path}: {err}') from err

    @staticmethod
    def concat(parts: Iterable[PairCache]) -> PairCache:
        parts = [p for p in parts if len(p)]
        if not parts:
            raise DataError('no training pairs')
        clouds, pairs, transforms, names, offset = [], [], [], [], 0
        variants = min(p.clouds.shape[1] for p in parts)
        for p in parts:
            clouds.append(p.clouds[:, :variants])
            pairs.append(p.pairs + offset)
            transforms.append(p.transforms)
            names += p.names
            offset += len(p.clouds)
        return PairCache(
            np.concatenate(clouds), np.concatenate(pairs), np.concatenate(transforms), names
        )

    def within(self, max_distance: float) -> PairCache:
        """The pairs whose frames are at most ``max_distance`` metres apart."""
        keep = np.linalg.norm(self.transforms[:, :3, 3], axis=1) <= max_distance
        return PairCache(self.clouds, self.pairs[keep], self.transforms[keep], self.names)

    def split(self, share: float, rng: np.random.Generator) -> tuple[PairCache, PairCache]:
        """Two caches over the same frames with disjoint pairs (``share`` in the second)."""
        order = rng.permutation(len(self.pairs))
        cut = len(order) - max(1, int(round(share * len(order))))
        a, b = order[:cut], order[cut:]
        return (
            PairCache(self.clouds, self.pairs[a], self.transforms[a], self.names),
            PairCache(self.clouds, self.pairs[b], self.transforms[b], self.names),
        )


def sequence_pairs(seq: KittiSequence, steps: Iterable[int]) -> list[tuple[int, int, np.ndarray]]:
    """``(i, j, T_i_j)`` pairs ``j - i`` in ``steps`` apart (poses, else the ICP references)."""
    steps = sorted(set(int(s) for s in steps))
    if seq.has_poses:
        present = set(seq.frames)
        return [
            (f, f + s, seq.relative(f, f + s))
            for f in seq.frames
            for s in steps
            if f + s in present
        ]
    return reference_chain(seq, steps)


def reference_chain(seq: KittiSequence, steps: list[int]) -> list[tuple[int, int, np.ndarray]]:
    """Reference pairs at ``steps``; a gap without a reference is the product of the step-1
    (else the longest available) references along the way (ICP drift: millimetres)."""
    refs = {(i, j): T for i, j, T, *_ in seq.reference_pairs()}
    frames = sorted({f for key in refs for f in key})
    out = []
    for i in frames:
        for s in steps:
            j = i + s
            if (i, j) in refs:
                out.append((i, j, refs[(i, j)]))
                continue
            T, k = np.eye(4), i
            while k < j:  # greedy: the longest reference hop that does not overshoot
                hop = next((h for h in range(j - k, 0, -1) if (k, k + h) in refs), 0)
                if not hop:
                    break
                T, k = T @ refs[(k, k + hop)], k + hop
            if k == j:
                out.append((i, j, T))
    return out


def _prepare(
    scan: np.ndarray, pre: PreprocessConfig, variants: int, drop: float, rng: np.random.Generator
) -> np.ndarray:
    out = []
    for v in range(variants):
        raw = scan if v == 0 else dropout(scan, drop, rng)
        out.append(preprocess(raw, pre, rng).net_points)
    return np.stack(out)


def cache_sequence(
    path: str | Path,
    steps: Iterable[int],
    pre: PreprocessConfig,
    variants: int,
    drop: float,
    rng: np.random.Generator,
) -> PairCache:
    """A cache over one KITTI-format sequence folder."""
    seq = KittiSequence(path)
    pairs = sequence_pairs(seq, steps)
    frames = sorted({f for i, j, _ in pairs for f in (i, j)})
    index = {f: k for k, f in enumerate(frames)}
    clouds = np.stack([_prepare(seq.scan(f), pre, variants, drop, rng) for f in frames])
    return PairCache(
        clouds,
        np.array([(index[i], index[j]) for i, j, _ in pairs], dtype=np.int64).reshape(-1, 2),
        np.array([T for *_, T in pairs], dtype=np.float64).reshape(-1, 4, 4),
        [f'{seq.name}:{f}' for f in frames],
    )


def cache_synth(
    num_pairs: int,
    steps: Iterable[int],
    pre: PreprocessConfig,
    variants: int,
    drop: float,
    seed: int,
    pose_files: list[Path] | None = None,
    frames_per_scene: int = 31,
    progress: bool = True,
    speed: float = 8.0,
    hz: float = 10.0,
    sensors: tuple[str, ...] = ('hdl64',),
    rolling: bool = False,
    scene: str = 'street',
    offset: int = 0,
) -> PairCache:
    """About ``num_pairs`` simulated pairs along several scenes.

    Street scenes alternate between generated trajectories (``drive``, ``turns``,
    ``straight``, at ``speed`` m/s) and the given KITTI pose files; building scenes are
    hand-held walks (``walk``), each through its own building. Each scene has
    ``frames_per_scene`` scans at ``hz``; scene ``k`` is scanned by
    ``sensors[k % len(sensors)]`` (names of ``SENSORS``), with rolling acquisition when
    ``rolling`` (truth: the poses at the scans' stamps), starting a random 0 to ``offset``
    frames into its trajectory.
    """
    from relato_lab.data.sensors import sensor_model
    from relato_lab.data.synth import SceneSimulator  # heavy; only when asked for

    models = [sensor_model(name) for name in sensors]
    if not models:
        raise DataError('synth: no sensor named')

    steps = sorted(set(int(s) for s in steps))
    per_scene = sum(max(0, frames_per_scene - s) for s in steps)
    scenes = max(1, int(np.ceil(num_pairs / max(1, per_scene))))
    kinds: list[str] = []
    files = list(pose_files or [])
    for k in range(scenes):
        if scene == 'building':
            kinds.append('walk')
        elif files and k % 2 == 1:
            kinds.append(str(files[(k // 2) % len(files)]))
        else:
            kinds.append(('drive', 'turns', 'straight')[k % 3])
    rng = np.random.default_rng(seed)
    tag = 'building.' if scene == 'building' else ''
    parts = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=scenes * frames_per_scene, unit='scan', desc='synth cache')
    for k, kind in enumerate(kinds):
        skip = int(np.random.default_rng([seed, k]).integers(0, offset + 1)) if offset else 0
        sim = SceneSimulator(
            seed=seed * 1000 + k,
            trajectory=kind,
            frames=frames_per_scene + skip,
            hz=hz,
            speed=speed,
            sensor=models[k % len(models)],
            rolling=rolling,
            scene=scene,
        )
        clouds = []
        for f in range(frames_per_scene):
            clouds.append(_prepare(sim.scan(skip + f), pre, variants, drop, rng))
            if bar is not None:
                bar.update(1)
        pairs = [(i, i + s) for s in steps for i in range(frames_per_scene - s)]
        parts.append(
            PairCache(
                np.stack(clouds),
                np.array(pairs, dtype=np.int64),
                np.stack([sim.relative(skip + i, skip + j) for i, j in pairs]),
                [
                    f'synth{seed}.{k}.{tag}{sensors[k % len(sensors)]}:{skip + f}'
                    for f in range(frames_per_scene)
                ],
            )
        )
    if bar is not None:
        bar.close()
    return PairCache.concat(parts)


def build_cache(
    specs: list[str],
    steps: Iterable[int],
    pre: PreprocessConfig,
    variants: int,
    drop: float,
    seed: int,
    pose_files: list[Path] | None = None,
) -> PairCache:
    """Caches for a mix of sequence folders and ``synth:N`` specs (or ``.npz`` caches)."""
    rng = np.random.default_rng(seed)
    parts = []
    for n_spec, spec in enumerate(specs):
        name, opts = parse_spec(spec)
        spec_steps = parse_steps(opts.pop('steps')) if 'steps' in opts else list(steps)
        try:
            max_m = float(opts.pop('max_m', 'inf'))
        except ValueError as err:
            raise DataError(f'bad data spec {spec!r}: max_m must be metres') from err
        start = len(parts)
        if name.startswith('synth:'):
            try:
                n = int(name.split(':', 1)[1])
                kw = {'speed': float(opts.pop('speed', 8.0)), 'hz': float(opts.pop('hz', 10.0))}
                frames = int(opts.pop('frames', 31))
                offset = int(opts.pop('offset', 0))
                rolling = {'0': False, '1': True}[opts.pop('rolling', '0')]
            except (ValueError, KeyError) as err:
                raise DataError(f'bad data spec {spec!r} (synth:N[:key=value...])') from err
            sensors = tuple(opts.pop('sensor', 'hdl64').split('+'))
            scene = opts.pop('scene', 'street')
            if scene not in ('street', 'building'):
                raise DataError(f'data spec {spec!r}: scene must be street or building')
            _no_options_left(spec, opts)
            # every synth spec gets its own scenes (seed offset by its position)
            parts.append(
                cache_synth(
                    n,
                    spec_steps,
                    pre,
                    variants,
                    drop,
                    seed + 101 * n_spec,
                    pose_files,
                    frames_per_scene=frames,
                    sensors=sensors,
                    rolling=rolling,
                    scene=scene,
                    offset=offset,
                    **kw,
                )
            )
        elif name.endswith('.npz'):
            _no_options_left(spec, opts)
            parts.append(PairCache.load(name))
        else:
            _no_options_left(spec, opts)
            parts.append(cache_sequence(name, spec_steps, pre, variants, drop, rng))
        if math.isfinite(max_m):
            parts[start:] = [p.within(max_m) for p in parts[start:]]
    return PairCache.concat(parts)


def parse_steps(text: str) -> list[int]:
    """``'1-4'`` -> ``[1, 2, 3, 4]``; ``'1+5+10'`` or ``'1,5,10'`` -> ``[1, 5, 10]``.

    Raises:
        DataError: not a list of positive integers.
    """
    out: set[int] = set()
    try:
        for part in str(text).replace(',', '+').split('+'):
            if not part:
                continue
            if '-' in part:
                a, b = (int(v) for v in part.split('-', 1))
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
    except ValueError as err:
        raise DataError(f'bad frame gaps {text!r} (e.g. 1-12 or 1+5+10)') from err
    if not out or min(out) < 1:
        raise DataError(f'bad frame gaps {text!r}: positive integers needed')
    return sorted(out)


def parse_spec(spec: str) -> tuple[str, dict[str, str]]:
    """``'synth:600:speed=12:steps=1-8'`` -> ``('synth:600', {'speed': '12', 'steps': '1-8'})``.

    Trailing ``:key=value`` parts are options; the rest is the source's name.
    """
    parts = spec.split(':')
    opts: dict[str, str] = {}
    while len(parts) > 1 and '=' in parts[-1]:
        key, value = parts.pop().split('=', 1)
        opts[key.strip()] = value.strip()
    return ':'.join(parts), opts


def _no_options_left(spec: str, opts: dict[str, str]) -> None:
    if opts:
        raise DataError(f'data spec {spec!r}: unknown option(s) {sorted(opts)}')


def sample_batch(
    cache: PairCache,
    batch: int,
    rng: np.random.Generator,
    yaw_deg: float,
    tilt_deg: float,
    noise: float,
    return_keys: bool = False,
    recentre_share: float = 0.0,
    recentre_range: tuple[float, float] = (0.3, 1.0),
) -> tuple[np.ndarray, ...]:
    """A random augmented batch ``src (B, N, 3)``, ``tgt (B, N, 3)``, ``T_tgt_src (B, 4, 4)``.

    Each item: a random pair, a random variant of each frame, source and target swapped half
    of the time, with ``recentre_share`` the source moved part of the way to the target
    (:func:`~relato_core.data.augment.recentre`; the share drawn uniformly from
    ``recentre_range``, past the target where it exceeds 1), then :func:`augment_pair`. With
    ``return_keys``, also ``(B, 2)`` flat indices
    ``frame * V + variant`` of the source and target clouds (their rigidly moved originals).
    """
    V = cache.clouds.shape[1]
    srcs, tgts, Ts, keys = [], [], [], []
    for p in rng.integers(0, len(cache.pairs), size=batch):
        a, b = cache.pairs[p]
        va, vb = rng.integers(V), rng.integers(V)
        tgt, src, T = cache.clouds[a, va], cache.clouds[b, vb], cache.transforms[p]
        key = (b * V + vb, a * V + va)
        if rng.random() < 0.5:
            src, tgt, T = swap(src, tgt, T)
            key = key[::-1]
        if recentre_share > 0.0 and rng.random() < recentre_share:
            # what later inference passes see: the source moved by an earlier estimate
            src, T = recentre(src, T, rng.uniform(*recentre_range))
        src, tgt, T = augment_pair(src, tgt, T, rng, yaw_deg, tilt_deg, noise)
        srcs.append(src)
        tgts.append(tgt)
        Ts.append(T)
        keys.append(key)
    out = (np.stack(srcs), np.stack(tgts), np.stack(Ts))
    return (*out, np.array(keys, dtype=np.int64)) if return_keys else out

"""``relato benchmark``: the relato pipeline against its peers, per rotation level.

Protocol (the paper's, on KITTI-format sequences): scan pairs ``(i, j)`` at steps 1, 5, 10; the
source (scan ``j``) rotated about z by ``theta`` in -180..180 by 45 deg; ground truth
``T_i_j @ inv(Rz(theta))``. ``T_i_j`` comes from ``reference_pairs_icp.txt`` where a sequence
has one (the real KITTI data: dense ICP, accurate to centimetres), else from its poses (the
simulated sequences). Every method registers the same rotated pair.

Per method and level: median and mean +- std of RE (deg) and TE (m), success rate (RE < 5 deg
and TE < 0.6 m), time per pair (median, p95; wall clock around the whole call, preprocessing
included; also the process CPU time, which a loaded host does not inflate) and peak memory
(the rise of the process's resident set during the call, sampled by psutil every 2 ms;
``ru_maxrss`` only grows, so it is reported once per run).

Methods: ``relato`` (the pipeline), the peers of :mod:`relato_lab.peers`, and the
ablations (``--ablations``): ``relato_k32/k64/k256`` (model.top_k), ``relato_paper``
(model.variant='paper'), ``relato_norefine`` (pipeline.refine='none'), ``relato_ground``
(preprocess.ground='keep': the network's input with its ground points, as before),
``relato_refine_1m`` (the refiner's schedule ending at 1.0 m, as before) and ``relato_refine_fine``
(a 0.3 m refiner grid). Each
relato run also yields ``<name>:network`` (the network's refined estimate, before classical
refinement) and ``<name>:coarse`` (its coarse estimate) at no extra cost.

Writes ``results.json`` (config, environment, summary, per-pair rows), ``summary.csv``,
``pairs.csv`` and ``figure.png`` (median RE and TE against rotation level, one line per
method, like the paper's Figure 1).

Example:
    relato benchmark --methods relato,fpfh_ransac,gicp --max-pairs 6 --out runs/bench
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import resource
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.config import PRESETS, RelatoConfig, load_config
from relato_core.errors import ConfigError, DataError, RelatoError
from relato_core.geometry import rot_z, transform_errors
from relato_lab.data.kitti import KittiSequence, read_reference_pairs
from relato_lab.data.real import REAL_SETS
from relato_lab.data.sim_datasets import (
    format_datasets,
    is_sim_dataset,
    sim_pairs,
    summarise_datasets,
)
from relato_lab.methods import PEERS
from relato_lab.scoring import RE_THRESHOLD_DEG, TE_THRESHOLD_M

__all__ = [
    'LEVELS',
    'STEPS',
    'PEERS',
    'ABLATIONS',
    'Pair',
    'Source',
    'resolve_sources',
    'summarise_sets',
    'format_sets',
    'configure',
    'run',
    'collect_pairs',
    'benchmark',
    'summarise',
    'summarise_bands',
    'format_bands',
    'write_outputs',
]

LEVELS = [-180, -135, -90, -45, 0, 45, 90, 135, 180]
STEPS = [1, 5, 10]
ABLATIONS: dict[str, dict[str, dict[str, Any]]] = {
    'relato_k32': {'model': {'top_k': 32}},
    'relato_k64': {'model': {'top_k': 64}},
    'relato_k256': {'model': {'top_k': 256}},
    'relato_paper': {'model': {'variant': 'paper'}},
    'relato_norefine': {'pipeline': {'refine': 'none'}},
    'relato_ground': {'preprocess': {'ground': 'keep'}},
    # the refiner's schedule before it ended at 0.5 m (docs/benchmarks-real.md, the ~8 m tier)
    'relato_refine_1m': {'refine': {'schedule': [2.0], 'max_correspondence': 1.0}},
    'relato_refine_fine': {'preprocess': {'refine_voxel_size': 0.3}},  # a finer refiner grid
}


@dataclass
class Pair:
    """One scan pair: scan ``j`` (source) onto scan ``i`` (target), ``T_i_j`` its truth;
    ``others``: the same pair's further references by name (``'chained'``: the product of the
    step-1 references along the way), each output scored against them too."""

    name: str
    seq: KittiSequence
    i: int
    j: int
    T_ij: np.ndarray
    others: dict[str, np.ndarray] = field(default_factory=dict)
    band: str = ''  # a simulated dataset's distance band
    # a building pair's aliases: (estimate, level) -> the alias it lands on, or None
    alias: Callable[[np.ndarray, float], str | None] | None = None

    @property
    def step(self) -> int:
        return self.j - self.i


@dataclass(frozen=True)
class Source:
    """A sequence folder or root to take pairs from: ``label`` names its pairs; ``references``:
    a folder that may hold further references (``reference_pairs_chained_*.txt``)."""

    path: Path
    label: str = ''
    references: Path | None = None


OTHER_REFERENCES = 'reference_pairs_chained_*.txt'  # a second reference of some pairs


def resolve_sources(entries: Iterable[str]) -> tuple[list[Source], list[str]]:
    """``--data`` entries -> sources and skip lines: a name of :data:`REAL_SETS` (its built
    sequence under the data root, ``RELATO_DATA``) or a folder. A named set that is not built
    is skipped with a line that says why (the Ouster frames hold no scan pairs: not a set for
    this benchmark).

    Raises:
        DataError: a folder that does not exist.
    """
    sources, skipped = [], []
    for entry in entries:
        if entry in REAL_SETS:
            real = REAL_SETS[entry]
            if entry == 'ouster':
                skipped.append('ouster: single frames of a static sensor, no pairs to register')
                continue
            try:
                sources.append(Source(real.sequence(), entry, real.references()))
            except DataError as err:
                skipped.append(f'{err} -- skipped')
            continue
        path = Path(entry)
        if not path.exists():
            raise DataError(f'--data {path}: no such folder and not one of {sorted(REAL_SETS)}')
        sources.append(Source(path))
    return sources, skipped


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato benchmark`` arguments."""
    parser.add_argument(
        '--data',
        nargs='+',
        default=[],
        help='KITTI-format sequence folders or roots, or real sets by name: kitti00, raw22 '
        '(choices are made on these), raw0005 (held out; skipped with a line where it is not '
        'built) under RELATO_DATA (default ../shared/data; raw0005 also RELATO_RAW0005), or '
        'simulated datasets sim-KIND-SENSOR (KIND building or street: pairs at 2-4 m and ~8 m, '
        'simulated once under OUT/sim); required unless --synth',
    )
    parser.add_argument(
        '--synth', type=int, default=0, help='also simulate a sequence of this many scans'
    )
    parser.add_argument(
        '--methods',
        default='relato,' + ','.join(PEERS),
        help=f'comma list of relato, {", ".join(PEERS)}, {", ".join(ABLATIONS)}',
    )
    parser.add_argument('--ablations', action='store_true', help='add every ablation method')
    parser.add_argument('--levels', default=','.join(str(v) for v in LEVELS), help='degrees')
    parser.add_argument('--steps', default=','.join(str(s) for s in STEPS))
    parser.add_argument('--max-pairs', type=int, default=0, help='pairs in all (0: every one)')
    parser.add_argument(
        '--per-group', type=int, default=0, help='at most N pairs per set and step (0: all)'
    )
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--config', type=Path, help='YAML config for the relato methods')
    parser.add_argument('--out', type=Path, default=Path('runs/benchmark'))
    parser.add_argument(
        '--warm',
        action='store_true',
        help='let relato reuse the prepared target (as in odometry); default: cold pairs',
    )
    parser.add_argument(
        '--bands',
        default='0,1.5,4.5,6.5,9.5,20',
        help='pair distance band edges (m) of the fallback/latency table',
    )
    parser.add_argument(
        '--set-bands',
        default='0,1.5,4.6,6.5,9.5,20',
        help='pair distance band edges (m) of the per-set, per-level table',
    )
    parser.add_argument('--no-progress', action='store_true')


def _sequence_folders(path: Path) -> list[Path]:
    if (path / 'velodyne').is_dir():
        return [path]
    seqs = path / 'sequences'
    if seqs.is_dir():
        return sorted(p for p in seqs.iterdir() if (p / 'velodyne').is_dir())
    raise DataError(f'{path}: neither a sequence folder (velodyne/) nor a root (sequences/)')


def _other_references(source: Source, folder: Path) -> dict[tuple[int, int], dict[str, Any]]:
    """``(i, j) -> {name: T_i_j}`` from the further reference files of ``source`` (the set's
    references folder, the sequence folder and its two parents); ``name``: what the file name
    says after ``reference_pairs_`` (``chained_step20`` -> ``chained``)."""
    folders = [source.references] if source.references else []
    folders += [folder, folder.parent, folder.parent.parent]
    out: dict[tuple[int, int], dict[str, Any]] = {}
    for place in dict.fromkeys(folders):
        for path in sorted(place.glob(OTHER_REFERENCES)):
            name = path.stem.removeprefix('reference_pairs_').split('_')[0]
            for i, j, T, *_ in read_reference_pairs(path):
                out.setdefault((i, j), {})[name] = T
        if out:
            break
    return out


def _source_pairs(source: Source, steps: list[int]) -> list[Pair]:
    """Every pair of one source at ``steps``: reference pairs where present, else from poses."""
    root = Path(source.path)
    pairs = []
    for folder in _sequence_folders(root):
        seq = KittiSequence(folder)
        name = source.label or (f'{root.name}/{folder.name}' if folder != root else folder.name)
        refs = seq.reference_pairs()
        if refs:
            items = [(i, j, T) for i, j, T, *_ in refs if j - i in steps]
        elif seq.has_poses:
            present = set(seq.frames)
            items = [
                (f, f + s, seq.relative(f, f + s))
                for f in seq.frames
                for s in steps
                if f + s in present
            ]
        else:
            raise DataError(f'{folder}: no reference pairs and no poses: no ground truth')
        others = _other_references(source, folder) if refs else {}
        pairs += [Pair(name, seq, i, j, T, others.get((i, j), {})) for i, j, T in items]
    return pairs


def collect_pairs(
    paths: Iterable[Path | Source],
    steps: list[int],
    max_pairs: int,
    seed: int,
    per_group: int = 0,
) -> list[Pair]:
    """The benchmark's pairs: reference pairs where present, else pairs from the poses.

    With ``max_pairs``, a seeded draw that keeps the steps (and sequences) balanced; with
    ``per_group``, at most that many of each (sequence, step), drawn with the same seed.
    """
    groups: dict[tuple[str, int], list[Pair]] = {}
    for entry in paths:
        source = entry if isinstance(entry, Source) else Source(Path(entry))
        for pair in _source_pairs(source, steps):
            groups.setdefault((pair.name, pair.step), []).append(pair)
    if not groups:
        raise DataError(f'no pairs at steps {steps}')
    rng = np.random.default_rng(seed)
    ordered = []
    for key in sorted(groups):
        items = groups[key]
        drawn = [items[k] for k in rng.permutation(len(items))]
        ordered.append(drawn[:per_group] if per_group > 0 else drawn)
    pairs: list[Pair] = []
    while any(ordered):
        for queue in ordered:
            if queue:
                pairs.append(queue.pop(0))
    return pairs[:max_pairs] if max_pairs > 0 else pairs


class _PeakRss:
    """The peak resident set size of one call, ``peak - start`` in MiB.

    Read from the kernel's high-water mark (``VmHWM``), reset before the call through
    ``/proc/self/clear_refs`` (Linux): nothing runs beside the measured call. Where that is not
    available, a thread samples the RSS every 2 ms (psutil); that thread takes the GIL 500
    times a second, which costs a Python-heavy method ~10 % of its time (measured:
    docs/notes/2026-12-16-every-scan-at-10hz.md), so it is only the fallback.
    """

    def __init__(self, period: float = 0.002) -> None:
        self._period = period
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.start = self.peak = _rss_bytes()

    def __enter__(self) -> _PeakRss:
        self.start = self.peak = _rss_bytes()
        if not _reset_peak():
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.wait(self._period):
            self.peak = max(self.peak, _rss_bytes())

    def __exit__(self, *exc: object) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self.peak = max(self.peak, _rss_bytes())
        else:
            self.peak = max(self.start, _status_kib('VmHWM') * 1024)

    @property
    def mib(self) -> float:
        return (self.peak - self.start) / 2**20


def _status_kib(field: str) -> int:
    """A ``kB`` field of ``/proc/self/status`` (0 where there is none)."""
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith(field + ':'):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _rss_bytes() -> int:
    kib = _status_kib('VmRSS')
    if kib:
        return kib * 1024
    import psutil

    return psutil.Process().memory_info().rss


def _reset_peak() -> bool:
    """Resets the kernel's peak-RSS mark of this process (Linux >= 4.0); False where it cannot."""
    try:
        with open('/proc/self/clear_refs', 'w') as f:
            f.write('5')
    except OSError:
        return False
    return _status_kib('VmHWM') > 0


Outputs = tuple[dict[str, np.ndarray | None], dict[str, Any]]
Runner = Callable[[np.ndarray, np.ndarray], Outputs]
STAGES = ('preprocess', 'network', 'refine', 'verify', 'fallback')


def _runners(methods: list[str], base: RelatoConfig, warm: bool) -> dict[str, Runner]:
    """Method name -> ``f(source, target) -> ({name[:network|:coarse]: T}, info)``.

    Every method is built from :data:`~relato_lab.methods.METHODS` (an ablation is ``relato``
    with its config overlay) and called the same way. ``info``: ``trusted`` (the method's own
    success flag) and, for relato, ``message`` and ``ms_<stage>``.
    """
    from relato_lab.methods import METHODS, make_method

    runners: dict[str, Runner] = {}
    networks: set[str] = set()  # the network configurations whose network-only rows are made
    for name in methods:
        if name not in METHODS and name not in ABLATIONS:
            raise ConfigError(
                f'unknown method {name!r}; choose from {list(METHODS)}, {list(ABLATIONS)}'
            )
        data = base.to_dict()
        for section, values in ABLATIONS.get(name, {}).items():
            data[section].update(values)
        if name == 'relato_paper':
            for section, values in PRESETS['paper'].items():
                data[section].update(values)
        if not warm:  # cold: both scans prepared inside the call
            data['pipeline']['cache_clouds'] = False
        method = make_method('relato' if name in ABLATIONS else name, RelatoConfig.from_dict(data))
        warm_up = getattr(method, 'warm_up', None)
        if callable(warm_up):  # as the node does at start: the first pair is not torch's first
            warm_up()
        # an ablation of the refiner alone has the same network answers as relato: made once
        net_key = _network_key(data) if name == 'relato' or name in ABLATIONS else name
        own_network = net_key not in networks
        networks.add(net_key)

        def run(
            s: np.ndarray, t: np.ndarray, m: Any = method, n: str = name, own: bool = own_network
        ) -> Outputs:
            c0, t0 = time.process_time(), time.perf_counter()
            res = m.register(s, t)
            info: dict[str, Any] = {'trusted': res.success}
            info['call_ms'] = (time.perf_counter() - t0) * 1e3
            info['call_cpu_ms'] = (time.process_time() - c0) * 1e3
            out: dict[str, Any] = {n: res.transform}
            if res.network_transform is not None and own:
                # network-only: all its passes (the pipeline may have stopped after the first,
                # hypotheses.lazy_passes), computed after every timed call (benchmark(): run
                # between two, it slowed the next one by ~25 %)
                out[f'{n}:network'] = _NetworkOnly(m, 'refined', res.network_transform)
                out[f'{n}:coarse'] = _NetworkOnly(m, 'coarse', res.coarse_transform)
            if 'preprocess' in res.timings:  # the staged pipeline
                info['message'] = res.message
                info.update({f'ms_{k}': res.timings.get(k, 0.0) for k in STAGES})
                info['helper_cpu_ms'] = res.timings.get('helper_cpu', 0.0)
            return out, info

        runners[name] = run
    return runners


def _network_key(data: dict[str, Any]) -> str:
    """What decides the network's answer: its sections, the preparation without the refiner's
    grid."""
    pre = {k: v for k, v in data['preprocess'].items() if k != 'refine_voxel_size'}
    return json.dumps([data['model'], data['architecture'], pre], sort_keys=True, default=str)


@dataclass
class _NetworkOnly:
    """A network-only output computed after the timed loop (``benchmark``): the network alone
    with all its passes (``Registrar.network_estimate``) on the same pair, its ``stage``
    (``'refined'`` or ``'coarse'``); ``fallback`` when the method has no such estimate."""

    method: Any
    stage: str
    fallback: np.ndarray | None

    def __call__(self, source: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        net = self.method.network_estimate(source, target)
        return self.fallback if net is None else getattr(net, self.stage)


def benchmark(
    pairs: list[Pair],
    levels: list[float],
    methods: list[str],
    config: RelatoConfig,
    progress: bool = True,
    warm: bool = False,
) -> list[dict[str, Any]]:
    """Runs every method on every pair at every level.

    Returns:
        One row per (pair, level, method output): ``sequence, i, j, step, level, method, re,
        te, success, ms, mem_mib`` (``ms`` and ``mem_mib`` belong to the call that produced
        the output; derived ``:network``/``:coarse`` rows repeat their call's).
    """
    from tqdm import tqdm

    runners = _runners(methods, config, warm)
    rows: list[dict[str, Any]] = []
    later: list[tuple[dict[str, Any], _NetworkOnly, Pair, float, dict[str, np.ndarray]]] = []
    bar = tqdm(total=len(pairs) * len(levels) * len(runners), disable=not progress, ncols=100)
    for pair in pairs:
        target = pair.seq.scan(pair.i)
        raw = pair.seq.scan(pair.j)
        for level in levels:
            source = _turned(raw, level)
            gt = _truths(pair, level)
            for name, runner in runners.items():
                bar.set_description(f'{pair.name} {pair.i}-{pair.j} {level:+.0f} {name}')
                with _PeakRss() as mem:
                    c0, t0 = time.process_time(), time.perf_counter()
                    outputs, info = runner(source, target)
                    ms = (time.perf_counter() - t0) * 1e3
                    cpu_ms = (time.process_time() - c0) * 1e3
                    # the registration alone (not the network-only figures computed after it),
                    # with the CPU time of relato's preparation helper (another process)
                    ms = info.pop('call_ms', ms)
                    cpu_ms = info.pop('call_cpu_ms', cpu_ms) + info.get('helper_cpu_ms', 0.0)
                for method, T in outputs.items():
                    if T is None:
                        continue
                    row = {
                        'sequence': pair.name,
                        'i': pair.i,
                        'j': pair.j,
                        'step': pair.step,
                        'dist': float(np.linalg.norm(pair.T_ij[:3, 3])),
                        'level': float(level),
                        'method': method,
                        'ms': ms,
                        'cpu_ms': cpu_ms,
                        'mem_mib': mem.mib,
                        **(info if ':' not in method else {}),
                    }
                    if isinstance(T, _NetworkOnly):  # after the timed loop
                        later.append((row, T, pair, float(level), gt))
                        continue
                    rows.append(_aliased(_scored(row, T, gt), pair, T))
                bar.update(1)
    bar.close()
    for row, net, pair, level, gt in later:
        T = net(_turned(pair.seq.scan(pair.j), level), pair.seq.scan(pair.i))
        if T is not None:
            rows.append(_aliased(_scored(row, T, gt), pair, T))
    return rows


def _aliased(row: dict[str, Any], pair: Pair, T: np.ndarray) -> dict[str, Any]:
    """A simulated pair's band; a building pair's aliasing: whether the world repeats
    there, and the alias a wrong answer landed on."""
    if pair.band:
        row['band'] = pair.band
    if pair.alias is not None:
        row['aliased'] = True
        row['at_alias'] = None if row['success'] else pair.alias(T, row['level'])
    return row


def _turned(raw: np.ndarray, level: float) -> np.ndarray:
    """A copy of the ``(N, 3+)`` scan ``raw`` rotated about z by ``level`` degrees (the
    benchmark's source; its truth is ``T_ij @ inv(Rz)``)."""
    R = rot_z(math.radians(level))[:3, :3].T.astype(raw.dtype)
    source = raw.copy()
    source[:, :3] = raw[:, :3] @ R
    return source


def _truths(pair: Pair, level: float) -> dict[str, np.ndarray]:
    """The truths of the pair's source turned by ``level``: ``''`` (its reference) and each
    further reference by name."""
    turn = np.linalg.inv(rot_z(math.radians(level)))
    return {'': pair.T_ij @ turn, **{k: T @ turn for k, T in pair.others.items()}}


def _scored(row: dict[str, Any], T: np.ndarray, gt: dict[str, np.ndarray]) -> dict[str, Any]:
    """``row`` with ``re``, ``te``, ``success`` against each truth of :func:`_truths` (a further
    reference's keys end in ``_NAME``)."""
    out = dict(row)
    for name, truth in gt.items():
        re, te = (float(v) for v in transform_errors(np.asarray(T), truth))
        tail = f'_{name}' if name else ''
        out[f're{tail}'] = re
        out[f'te{tail}'] = te
        out[f'success{tail}'] = bool(re < RE_THRESHOLD_DEG and te < TE_THRESHOLD_M)
    return out


def _stats(sel: list[dict[str, Any]]) -> dict[str, float]:
    re = np.array([r['re'] for r in sel])
    te = np.array([r['te'] for r in sel])
    ms = np.array([r['ms'] for r in sel])
    cpu = np.array([r['cpu_ms'] for r in sel])
    mem = np.array([r['mem_mib'] for r in sel])
    return {
        'pairs': len(sel),
        're_median': float(np.median(re)),
        're_mean': float(np.mean(re)),
        're_std': float(np.std(re)),
        'te_median': float(np.median(te)),
        'te_mean': float(np.mean(te)),
        'te_std': float(np.std(te)),
        'success': float(np.mean([r['success'] for r in sel])),
        'ms_median': float(np.median(ms)),
        'ms_p95': float(np.percentile(ms, 95)),
        'cpu_ms_median': float(np.median(cpu)),
        'mem_mib_median': float(np.median(mem)),
        'mem_mib_max': float(np.max(mem)),
        **_own_verdict(sel),
    }


def _own_verdict(sel: list[dict[str, Any]]) -> dict[str, float]:
    """How the method's own success flag relates to the truth, and relato's stage times."""
    flagged = [r for r in sel if 'trusted' in r]
    if not flagged:
        return {}
    out = {
        'trusted': float(np.mean([r['trusted'] for r in flagged])),
        'trusted_but_wrong': float(np.mean([r['trusted'] and not r['success'] for r in flagged])),
    }
    if 'ms_network' in flagged[0]:
        for k in STAGES:
            out[f'ms_{k}_median'] = float(np.median([r[f'ms_{k}'] for r in flagged]))
        out['fallback_rate'] = float(np.mean([r['ms_fallback'] > 0.0 for r in flagged]))
    return out


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (method, level) statistics, plus ``level='all'`` per method."""
    out = []
    methods = list(dict.fromkeys(r['method'] for r in rows))
    for method in methods:
        mine = [r for r in rows if r['method'] == method]
        for level in sorted({r['level'] for r in mine}):
            sel = [r for r in mine if r['level'] == level]
            out.append({'method': method, 'level': level, **_stats(sel)})
        out.append({'method': method, 'level': 'all', **_stats(mine)})
    return out


def format_table(summary: list[dict[str, Any]]) -> str:
    """A Markdown table of the summary."""
    lines = [
        '| method | level | pairs | RE med (deg) | RE mean±std | TE med (m) | TE mean±std '
        '| success | trusted but wrong | FPFH fallback | ms med | ms p95 | CPU ms med | mem MiB |',
        '|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|',
    ]
    for e in summary:
        level = e['level'] if e['level'] == 'all' else f'{e["level"]:+.0f}'
        wrong = f'{100 * e["trusted_but_wrong"]:.1f} %' if 'trusted_but_wrong' in e else '-'
        fallback = f'{100 * e["fallback_rate"]:.1f} %' if 'fallback_rate' in e else '-'
        lines.append(
            f'| {e["method"]} | {level} | {e["pairs"]} | {e["re_median"]:.2f} | '
            f'{e["re_mean"]:.2f}±{e["re_std"]:.2f} | {e["te_median"]:.3f} | '
            f'{e["te_mean"]:.2f}±{e["te_std"]:.2f} | {100 * e["success"]:.1f} % | {wrong} | '
            f'{fallback} | '
            f'{e["ms_median"]:.0f} | {e["ms_p95"]:.0f} | {e["cpu_ms_median"]:.0f} | '
            f'{e["mem_mib_max"]:.0f} |'
        )
    return '\n'.join(lines)


def speedups(summary: list[dict[str, Any]], reference: str = 'relato') -> list[dict[str, Any]]:
    """How many times slower each other method of this run is than ``reference``: medians over
    all levels (``level='all'``), by wall clock and by CPU time; empty without ``reference``.
    The stage rows of ``reference`` (``relato:network``, ...) are not methods of their own."""
    alls = {e['method']: e for e in summary if e['level'] == 'all'}
    ref = alls.get(reference)
    if ref is None:
        return []
    out = []
    for method, e in alls.items():
        if method == reference or method.startswith(f'{reference}:'):
            continue
        out.append(
            {
                'method': method,
                'reference': reference,
                'wall': e['ms_median'] / max(ref['ms_median'], 1e-9),
                'cpu': e['cpu_ms_median'] / max(ref['cpu_ms_median'], 1e-9),
                'success': e['success'],
                'reference_success': ref['success'],
            }
        )
    return out


def format_speedups(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of :func:`speedups`."""
    lines = [
        '| method | x slower by wall | x slower by CPU | its success | '
        f'{rows[0]["reference"]} success |',
        '|---|---:|---:|---:|---:|',
    ]
    for r in rows:
        lines.append(
            f'| {r["method"]} | {r["wall"]:.1f} | {r["cpu"]:.1f} | {100 * r["success"]:.1f} % '
            f'| {100 * r["reference_success"]:.1f} % |'
        )
    return '\n'.join(lines)


def summarise_bands(rows: list[dict[str, Any]], edges: list[float]) -> list[dict[str, Any]]:
    """Per (staged method, distance band ``[lo, hi)``): the FPFH fallback rate per level and
    over all levels, success, and wall time (median, p95), fallback or not."""
    out = []
    staged = [r for r in rows if 'ms_fallback' in r]
    for method in dict.fromkeys(r['method'] for r in staged):
        mine = [r for r in staged if r['method'] == method]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = [r for r in mine if lo <= r['dist'] < hi]
            if not sel:
                continue
            fell = np.array([r['ms_fallback'] > 0.0 for r in sel])
            ms = np.array([r['ms'] for r in sel])
            dist = [r['dist'] for r in sel]
            out.append(
                {
                    'method': method,
                    'band': f'{lo:g}-{hi:g} m',
                    'dist': [float(min(dist)), float(max(dist))],
                    'pairs': len(sel),
                    'fallback_rate': float(fell.mean()),
                    'fallback_by_level': {
                        f'{lv:+.0f}': float(
                            np.mean([r['ms_fallback'] > 0.0 for r in sel if r['level'] == lv])
                        )
                        for lv in sorted({r['level'] for r in sel})
                    },
                    'success': float(np.mean([r['success'] for r in sel])),
                    'ms_median': float(np.median(ms)),
                    'ms_p95': float(np.percentile(ms, 95)),
                    'ms_median_no_fallback': float(np.median(ms[~fell])) if (~fell).any() else 0.0,
                    'ms_median_fallback': float(np.median(ms[fell])) if fell.any() else 0.0,
                }
            )
    return out


def format_bands(bands: list[dict[str, Any]]) -> str:
    """A Markdown table: FPFH fallback per level and distance band, next to latency."""
    if not bands:
        return ''
    levels = list(bands[0]['fallback_by_level'])
    lines = [
        '| method | band | dist (m) | pairs x levels | fallback '
        + ' | '.join(levels)
        + ' | fallback all | success | ms med | ms p95 | ms med w/o / with fallback |',
        '|---|---|---|---:|' + '---:|' * (len(levels) + 6),
    ]
    for b in bands:
        per = ' | '.join(f'{100 * b["fallback_by_level"].get(lv, 0.0):.0f} %' for lv in levels)
        lines.append(
            f'| {b["method"]} | {b["band"]} | {b["dist"][0]:.1f}-{b["dist"][1]:.1f} | '
            f'{b["pairs"]} | {per} | {100 * b["fallback_rate"]:.1f} % | '
            f'{100 * b["success"]:.1f} % | {b["ms_median"]:.0f} | {b["ms_p95"]:.0f} | '
            f'{b["ms_median_no_fallback"]:.0f} / {b["ms_median_fallback"]:.0f} |'
        )
    return '\n'.join(lines)


def summarise_sets(rows: list[dict[str, Any]], edges: list[float]) -> list[dict[str, Any]]:
    """Per (sequence, distance band ``[lo, hi)``, method, reference): the median RE/TE and the
    success at each level, the mean of the level medians and the lowest success over the
    levels. ``reference``: ``'icp'`` (the pair's own) or a further one (``'chained'``)."""
    out = []
    for seq in dict.fromkeys(r['sequence'] for r in rows):
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            band = [r for r in rows if r['sequence'] == seq and lo <= r['dist'] < hi]
            for method in dict.fromkeys(r['method'] for r in band):
                mine = [r for r in band if r['method'] == method]
                refs = [''] + sorted({k[3:] for r in mine for k in r if k.startswith('re_')})
                for ref in refs:
                    entry = _set_entry(mine, f'_{ref}' if ref else '')
                    if entry:
                        dist = [r['dist'] for r in mine]
                        out.append({'sequence': seq, 'band': f'{lo:g}-{hi:g} m',
                                    'dist': [float(min(dist)), float(max(dist))],
                                    'method': method, 'reference': ref or 'icp',
                                    **entry})  # fmt: skip
    return out


def _set_entry(rows: list[dict[str, Any]], tail: str) -> dict[str, Any]:
    """Per-level medians and success of ``rows`` against the truth ``tail`` names."""
    levels = {}
    for level in sorted({r['level'] for r in rows}):
        sel = [r for r in rows if r['level'] == level and f're{tail}' in r]
        if sel:
            levels[f'{level:+.0f}'] = {
                'pairs': len(sel),
                're': float(np.median([r[f're{tail}'] for r in sel])),
                'te': float(np.median([r[f'te{tail}'] for r in sel])),
                'success': float(np.mean([r[f'success{tail}'] for r in sel])),
            }
    if not levels:
        return {}
    return {
        'pairs': max(v['pairs'] for v in levels.values()),
        'levels': levels,
        're_mean': float(np.mean([v['re'] for v in levels.values()])),
        'te_mean': float(np.mean([v['te'] for v in levels.values()])),
        'success_min': float(min(v['success'] for v in levels.values())),
    }


def format_sets(sets: list[dict[str, Any]]) -> str:
    """Markdown: an overview (per set and band, each method's mean of level medians and its
    lowest success), then per set and band the per-level cells ``RE deg / TE m · success %``."""
    if not sets:
        return ''
    lines = [
        '| set | band | dist (m) | pairs | method | reference | RE / TE (mean of level medians)'
        ' | success, worst level |',
        '|---|---|---|---:|---|---|---:|---:|',
    ]
    for e in sets:
        lines.append(
            f'| {e["sequence"]} | {e["band"]} | {e["dist"][0]:.1f}-{e["dist"][1]:.1f} | '
            f'{e["pairs"]} | {e["method"]} | {e["reference"]} | {e["re_mean"]:.2f}° / '
            f'{e["te_mean"]:.3f} m | {100 * e["success_min"]:.0f} % |'
        )
    for key in dict.fromkeys((e['sequence'], e['band']) for e in sets):
        mine = [e for e in sets if (e['sequence'], e['band']) == key]
        levels = list(mine[0]['levels'])
        lines += ['', f'{key[0]}, {key[1]}: RE deg / TE m · success per level', '',
                  '| method | reference | ' + ' | '.join(levels) + ' |',
                  '|---|---|' + '---:|' * len(levels)]  # fmt: skip
        for e in mine:
            cells = [e['levels'].get(lv) for lv in levels]
            lines.append(
                f'| {e["method"]} | {e["reference"]} | '
                + ' | '.join(
                    f'{c["re"]:.2f} / {c["te"]:.3f} · {100 * c["success"]:.0f}' if c else '-'
                    for c in cells
                )
                + ' |'
            )
    return '\n'.join(lines)


def _figure(path: Path, summary: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    methods = list(dict.fromkeys(e['method'] for e in summary))
    for method in methods:
        sel = [e for e in summary if e['method'] == method and e['level'] != 'all']
        x = [e['level'] for e in sel]
        style = '-' if ':' not in method else ':'
        axes[0].plot(x, [max(e['re_median'], 1e-3) for e in sel], style, marker='o', label=method)
        axes[1].plot(x, [max(e['te_median'], 1e-4) for e in sel], style, marker='o', label=method)
    for ax, name in ((axes[0], 'median RE (deg)'), (axes[1], 'median TE (m)')):
        ax.set_yscale('log')
        ax.set_xlabel('source yaw (deg)')
        ax.set_ylabel(name)
        ax.set_xticks(LEVELS)
        ax.grid(True, which='both', alpha=0.3)
    axes[0].axhline(RE_THRESHOLD_DEG, color='k', lw=0.8, ls='--')
    axes[1].axhline(TE_THRESHOLD_M, color='k', lw=0.8, ls='--')
    axes[1].legend(fontsize=7, loc='center left', bbox_to_anchor=(1.0, 0.5))
    fig.suptitle('Registration error against rotation level (dashed: success bounds)')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _sets_figure(path: Path, sets: list[dict[str, Any]]) -> None:
    """Per set and distance band (rows): median RE and TE against the level (columns), one line
    per method and reference (dotted: a further reference)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys((e['sequence'], e['band']) for e in sets))
    methods = list(dict.fromkeys(e['method'] for e in sets))
    colour = {m: f'C{k % 10}' for k, m in enumerate(methods)}  # one per method, any reference
    fig, axes = plt.subplots(len(keys), 2, figsize=(12, 2.6 * len(keys)), squeeze=False)
    for row, key in enumerate(keys):
        for e in (e for e in sets if (e['sequence'], e['band']) == key):
            x = [float(lv) for lv in e['levels']]
            style = ':' if e['reference'] != 'icp' else ('--' if ':' in e['method'] else '-')
            label = e['method'] + ('' if e['reference'] == 'icp' else f' vs {e["reference"]}')
            for col, m in enumerate(('re', 'te')):
                y = [max(v[m], 1e-4) for v in e['levels'].values()]
                axes[row][col].plot(
                    x, y, style, marker='o', ms=3, label=label, color=colour[e['method']]
                )
        for col, name in enumerate(('median RE (deg)', 'median TE (m)')):
            ax = axes[row][col]
            ax.set_yscale('log')
            ax.set_xticks(LEVELS)
            ax.grid(True, which='both', alpha=0.3)
            ax.set_title(f'{key[0]}, {key[1]}: {name}', fontsize=9)
        axes[row][1].legend(fontsize=6, loc='center left', bbox_to_anchor=(1.0, 0.5))
    axes[-1][0].set_xlabel('source yaw (deg)')
    axes[-1][1].set_xlabel('source yaw (deg)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(
    out: Path,
    rows: list[dict[str, Any]],
    summary: list[dict[str, Any]],
    meta: dict[str, Any],
    bands: list[dict[str, Any]] | None = None,
    sets: list[dict[str, Any]] | None = None,
) -> None:
    """``results.json``, ``summary.csv``, ``pairs.csv``, ``figure.png`` and (per set) ``sets.png``
    under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    results = {
        'meta': meta,
        'summary': summary,
        'speedups': speedups(summary),
        'bands': bands or [],
        'sets': sets or [],
        'pairs': rows,
    }
    (out / 'results.json').write_text(json.dumps(results, indent=1))
    for name, table in (('summary.csv', summary), ('pairs.csv', rows)):
        with open(out / name, 'w', newline='') as fh:
            fields = list(dict.fromkeys(k for row in table for k in row))
            writer = csv.DictWriter(fh, fieldnames=fields, restval='')
            writer.writeheader()
            writer.writerows(table)
    _figure(out / 'figure.png', summary)
    if sets:
        _sets_figure(out / 'sets.png', sets)


def _edges(text: str, flag: str) -> list[float]:
    try:
        return [float(v) for v in text.split(',') if v]
    except ValueError as err:
        raise DataError(f'{flag} {text!r}: comma-separated metres') from err


def run(args: argparse.Namespace) -> int:
    """Entry point of ``relato benchmark``."""
    try:
        config = load_config(args.config)
        methods = [m for m in args.methods.split(',') if m]
        if args.ablations:
            methods += [m for m in ABLATIONS if m not in methods]
        levels = [float(v) for v in args.levels.split(',') if v]
        steps = [int(s) for s in args.steps.split(',') if s]
        edges = _edges(args.bands, '--bands')
        set_edges = _edges(args.set_bands, '--set-bands')
        if not args.data and not args.synth:
            raise DataError('no data: give --data FOLDER|SET [...] (KITTI-format) or --synth N')
        sims = [p for p in args.data if is_sim_dataset(p)]
        data, skipped = resolve_sources([p for p in args.data if p not in sims])
        for line in skipped:
            print(f'relato benchmark: {line}', file=sys.stderr)
        if not data and not sims and not args.synth:
            raise DataError('none of the --data sets is available')
        if args.synth:
            from relato_lab.data.synth import simulate_sequence

            synth_root = args.out / 'synth'
            if not (synth_root / 'sequences' / '00' / 'poses.txt').is_file():
                simulate_sequence(synth_root, args.synth, seed=args.seed, progress=False)
            data.append(Source(synth_root))
        pairs = (
            collect_pairs(data, steps, args.max_pairs, args.seed, args.per_group) if data else []
        )
        simulated = sim_pairs(sims, args.out / 'sim', args.max_pairs, args.seed)
        pairs += [Pair(*p[:5], band=p[5], alias=p[6]) for p in simulated]
        maxrss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        start = time.time()
        rows = benchmark(
            pairs, levels, methods, config, progress=not args.no_progress, warm=args.warm
        )
    except RelatoError as err:
        print(f'relato benchmark: {err}', file=sys.stderr)
        return 2
    summary = summarise(rows)
    bands = summarise_bands(rows, edges)
    sets = summarise_sets(rows, set_edges)
    meta = {
        'command': 'relato benchmark ' + ' '.join(sys.argv[2:] if len(sys.argv) > 2 else []),
        'methods': methods,
        'levels': levels,
        'steps': steps,
        'pairs': [f'{p.name}:{p.i}-{p.j}' for p in pairs],
        'skipped': skipped,
        'seed': args.seed,
        'success': f'RE < {RE_THRESHOLD_DEG} deg and TE < {TE_THRESHOLD_M} m',
        'cpu_time': 'process CPU time of the call (all threads), ms: its cost on an idle host',
        'time': 'wall clock around each call (preprocessing included), ms; '
        + ('warm: relato reuses the prepared target' if args.warm else 'cold pairs'),
        'memory': 'rise of resident set size during the call, psutil sampled every 2 ms, MiB',
        'ru_maxrss_mib': {
            'before': maxrss0 / 1024,
            'after': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        },
        'seconds': time.time() - start,
        'host': {
            'cpus': os.cpu_count(),
            'omp_num_threads': os.environ.get('OMP_NUM_THREADS'),
            'python': platform.python_version(),
            'machine': platform.machine(),
        },
        'config': config.to_dict(),
    }
    write_outputs(args.out, rows, summary, meta, bands, sets)
    print(format_table(summary))
    versus = speedups(summary)
    if versus:
        print()
        print('Against relato in this run (medians over all levels):')
        print(format_speedups(versus))
    if bands:
        print()
        print('FPFH fallback per level and pair distance, next to latency (wall, ms):')
        print(format_bands(bands))
    if sets:
        print()
        print('Per set, distance band and level (network alone: METHOD:network):')
        print(format_sets(sets))
    if sims:
        print()
        print(
            'Simulated datasets: right (RE < 5 deg, TE < 0.6 m) per level; confident-wrong '
            '(trusted by relato, yet wrong); wrong at an alias (where the world repeats):'
        )
        print(format_datasets(summarise_datasets(rows)))
    print(f'wrote {args.out}/results.json, summary.csv, pairs.csv, figure.png')
    return 0

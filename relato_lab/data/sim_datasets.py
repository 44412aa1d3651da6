"""Simulated benchmark datasets by name: ``sim-KIND-SENSOR`` (``relato benchmark --data``).

``KIND``: ``building`` (a hand-held walk through ``relato_lab.data.building``'s building, 2 Hz)
or ``street`` (a smooth ``drive``, 10 Hz), the counterpart measured in the same run; ``SENSOR``:
any of ``relato_lab.data.sensors.SENSORS``. Every scan is taken at one instant (no rolling
acquisition): a pair's truth is then exact for every point, as a registration benchmark needs
(a hand-held sweep turning at up to 90 deg/s is bent by up to 9 deg; the odometry benchmark's
hand-held walks, replayed through the deskewing node, keep it).
Each is simulated once into a cache folder (``sim-KIND-SENSOR/sequences/00``, ``complete``
when done) and yields pairs in two distance bands, ``2-4 m`` and ``~8 m`` (7-9 m), drawn with a
seed, exact truth from the simulator's poses. A building pair also knows its aliases
(``alias_checker``): the places the world repeats around it, so that a wrong answer landing on
one is counted as the aliasing's.

Example:
    >>> parse('sim-building-os0-32')
    ('building', 'os0-32')
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.errors import DataError
from relato_core.geometry import rot_z

__all__ = [
    'BANDS',
    'KINDS',
    'alias_checker',
    'band_pairs',
    'format_datasets',
    'is_sim_dataset',
    'parse',
    'sim_pairs',
    'simulated',
    'summarise_datasets',
]

KINDS = {
    # kind -> simulate_sequence options (frames at hz: a 2 Hz walk of 2 min, a 10 Hz drive)
    'building': {'frames': 240, 'hz': 2.0, 'scene': 'building'},
    'street': {'frames': 120, 'hz': 10.0, 'scene': 'street', 'trajectory': 'drive'},
}
BANDS = {'2-4 m': (2.0, 4.0), '~8 m': (7.0, 9.0)}
SEED = 0


def parse(name: str) -> tuple[str, str] | None:
    """``'sim-building-vlp16'`` -> ``('building', 'vlp16')``; None for anything else."""
    from relato_lab.data.sensors import SENSORS

    parts = str(name).split('-', 2)
    if len(parts) != 3 or parts[0] != 'sim' or parts[1] not in KINDS:
        return None
    return (parts[1], parts[2]) if parts[2] in SENSORS else None


def is_sim_dataset(name: str) -> bool:
    """Whether ``name`` names a simulated dataset (a ``sim-`` name that does not parse is an
    error from :func:`simulated`, not a folder)."""
    return str(name).startswith('sim-') and not Path(name).exists()


def simulated(name: str, cache: Path, seed: int = SEED) -> Path:
    """The sequence folder of the dataset ``name``, simulated into ``cache`` once.

    Raises:
        DataError: not a ``sim-KIND-SENSOR`` name.
    """
    from relato_lab.data.sensors import SENSORS
    from relato_lab.data.synth import sensor_model, simulate_sequence

    parsed = parse(name)
    if parsed is None:
        raise DataError(
            f'{name!r}: simulated datasets are sim-KIND-SENSOR, KIND one of {sorted(KINDS)}, '
            f'SENSOR one of {", ".join(SENSORS)}'
        )
    kind, sensor = parsed
    folder = Path(cache) / f'{name}_seed{seed}'
    seq_dir = folder / 'sequences' / '00'
    if (folder / 'complete').is_file():
        return seq_dir
    options = KINDS[kind]
    simulate_sequence(folder, seed=seed, sensor=sensor_model(sensor), rolling=False,
                      progress=False, **options)  # fmt: skip
    (folder / 'complete').write_text(json.dumps({'name': name, 'seed': seed, **options}))
    return seq_dir


def band_pairs(
    poses: np.ndarray, per_band: int, seed: int, max_gap_s_frames: int = 40
) -> list[tuple[int, int, str]]:
    """``(i, j, band)`` pairs of the sequence's poses ``(F, 4, 4)``: for every scan ``i`` the
    first later scan ``j`` (within ``max_gap_s_frames``) whose distance lies in each band, then
    ``per_band`` of them per band drawn with ``seed`` (all of them with ``per_band <= 0``)."""
    rng = np.random.default_rng(seed)
    out = []
    centres = poses[:, :3, 3]
    for band, (lo, hi) in BANDS.items():
        found = []
        for i in range(len(poses) - 1):
            stop = min(len(poses), i + 1 + max_gap_s_frames)
            dist = np.linalg.norm(centres[i + 1 : stop] - centres[i], axis=1)
            inside = np.nonzero((dist >= lo) & (dist <= hi))[0]
            if len(inside):
                found.append((i, i + 1 + int(inside[0]), band))
        if per_band > 0 and len(found) > per_band:
            keep = np.sort(rng.choice(len(found), per_band, replace=False))
            found = [found[k] for k in keep]
        out += found
    return out


def alias_checker(
    seq_dir: Path, i: int, j: int, poses_velo: Callable[[int], np.ndarray]
) -> Callable[[np.ndarray, float], str | None] | None:
    """For a building sequence's pair ``(i, j)``: ``check(T, level_deg)`` gives the alias label
    an estimate ``T`` of the turned pair lands on (its source turned by ``level_deg`` about z),
    or None; None (no checker) for a pair where nothing repeats or another sequence."""
    from relato_lab.data.building import read_building

    building = read_building(seq_dir)
    if building is None:
        return None
    layout, first = building
    pose_i, pose_j = first @ poses_velo(i), first @ poses_velo(j)
    if not layout.pair_aliases(pose_i, pose_j):
        return None

    def check(T: np.ndarray, level_deg: float) -> str | None:
        unturned = np.asarray(T) @ rot_z(np.radians(level_deg))
        return layout.alias_of(unturned, pose_i, pose_j)

    return check


def sim_pairs(names: list[str], cache: Path, max_pairs: int, seed: int) -> list[tuple]:
    """The benchmark's pairs of simulated datasets, simulated into ``cache`` once:
    ``(name, KittiSequence, i, j, T_i_j, band, alias checker or None)``, ``max_pairs`` split
    over the datasets and their bands (0: 12 per band)."""
    from relato_lab.data.kitti import KittiSequence

    if not names:
        return []
    per_band = max(1, max_pairs // (len(names) * len(BANDS))) if max_pairs else 12
    pairs = []
    for name in names:
        folder = simulated(name, cache)
        seq = KittiSequence(folder)
        poses = np.stack([seq.pose_velo(f) for f in seq.frames])
        for i, j, band in band_pairs(poses, per_band, seed):
            alias = alias_checker(folder, i, j, seq.pose_velo)
            pairs.append((name, seq, i, j, seq.relative(i, j), band, alias))
    return pairs


def summarise_datasets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (simulated dataset, band, method): right / pairs per level and over all, the
    confident-wrong (``trusted`` and wrong; methods without a verdict: every wrong answer), the
    wrong answers that landed on an alias, and the aliased pairs."""
    out = []
    sim = [r for r in rows if 'band' in r]
    keys = dict.fromkeys((r['sequence'], r['band'], r['method']) for r in sim)
    for dataset, band, method in keys:
        sel = [
            r for r in sim if (r['sequence'], r['band'], r['method']) == (dataset, band, method)
        ]
        wrong = [r for r in sel if not r['success']]
        out.append(
            {
                'dataset': dataset,
                'band': band,
                'method': method,
                'right': {
                    f'{lv:+.0f}': [
                        sum(r['success'] for r in sel if r['level'] == lv),
                        sum(1 for r in sel if r['level'] == lv),
                    ]
                    for lv in sorted({r['level'] for r in sel})
                },  # fmt: skip
                'pairs': len(sel),
                'success': float(np.mean([r['success'] for r in sel])),
                'has_verdict': all('trusted' in r for r in sel),
                'confident_wrong': sum(r.get('trusted', True) for r in wrong),
                'wrong_at_alias': sum(bool(r.get('at_alias')) for r in wrong),
                'aliased_pairs': sum(bool(r.get('aliased')) for r in sel),
            }
        )
    return out


def format_datasets(entries: list[dict[str, Any]]) -> str:
    """A Markdown table of :func:`summarise_datasets`."""
    if not entries:
        return ''
    levels = list(entries[0]['right'])
    lines = [
        '| dataset | pairs at | method | ' + ' | '.join(levels) + ' | all | confident-wrong '
        '| wrong at an alias | aliased |',
        '|---|---|---|' + '---:|' * (len(levels) + 4),
    ]
    for e in entries:
        per = ' | '.join('{}/{}'.format(*e['right'].get(lv, (0, 0))) for lv in levels)
        cw = str(e['confident_wrong']) + ('' if e['has_verdict'] else ' (no verdict: wrong)')
        lines.append(
            f'| {e["dataset"]} | {e["band"]} | {e["method"]} | {per} | '
            f'{100 * e["success"]:.1f} % | {cw} | {e["wrong_at_alias"]} | '
            f'{e["aliased_pairs"]}/{e["pairs"]} |'
        )
    return '\n'.join(lines)

"""Simulated benchmark datasets: names, pairs per band, alias counts, hand-held odometry cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relato_core.errors import DataError
from relato_core.geometry import rot_z
from relato_lab.data import sim_datasets
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.synth import sensor_model, simulate_sequence
from relato_lab.odometry_benchmark import _link_without, _walk_parts, parse_cases


def test_names() -> None:
    assert sim_datasets.parse('sim-building-os0-32') == ('building', 'os0-32')
    assert sim_datasets.parse('sim-street-vlp16') == ('street', 'vlp16')
    assert sim_datasets.parse('sim-forest-vlp16') is None
    assert sim_datasets.parse('sim-building-nosuch') is None
    assert sim_datasets.is_sim_dataset('sim-building-vlp16')
    with pytest.raises(DataError, match='sim-KIND-SENSOR'):
        sim_datasets.simulated('sim-building-nosuch', Path('/nonexistent'))


def test_pairs_fall_in_their_bands() -> None:
    poses = np.tile(np.eye(4), (60, 1, 1))
    poses[:, 0, 3] = 0.7 * np.arange(60)  # 0.7 m per scan
    pairs = sim_datasets.band_pairs(poses, 0, seed=0)
    for i, j, band in pairs:
        lo, hi = sim_datasets.BANDS[band]
        assert lo <= np.linalg.norm(poses[j, :3, 3] - poses[i, :3, 3]) <= hi
    assert {band for *_, band in pairs} == set(sim_datasets.BANDS)
    few = sim_datasets.band_pairs(poses, 3, seed=0)
    assert len(few) == 3 * len(sim_datasets.BANDS)
    assert few == sim_datasets.band_pairs(poses, 3, seed=0)


def test_alias_checker_on_a_building_sequence(tmp_path: Path) -> None:
    pytest.importorskip('open3d')
    seq_dir = simulate_sequence(
        tmp_path,
        frames=2,
        seed=5,
        hz=2.0,
        progress=False,
        sensor=sensor_model('vlp16'),
        scene='building',
    )
    seq = KittiSequence(seq_dir)
    # the walk starts in the hall: scan 1 could be taken turned about the hall's centre
    check = sim_datasets.alias_checker(seq_dir, 0, 1, seq.pose_velo)
    assert check is not None
    from relato_lab.data.building import read_building

    layout, first = read_building(seq_dir)
    alias = layout.pair_aliases(first @ seq.pose_velo(0), first @ seq.pose_velo(1))[0]
    level = 90.0
    turned = alias.T_ij @ np.linalg.inv(rot_z(np.radians(level)))  # as the benchmark turns
    assert check(turned, level) == alias.label
    truth = seq.relative(0, 1) @ np.linalg.inv(rot_z(np.radians(level)))
    assert check(truth, level) is None


def test_summary_counts_confident_wrong_and_aliases() -> None:
    def row(level, success, trusted=None, at_alias=None, method='relato'):
        r = {
            'sequence': 'sim-building-vlp16',
            'band': '~8 m',
            'method': method,
            'level': level,
            'success': success,
            'aliased': True,
            'at_alias': at_alias,
        }
        if trusted is not None:
            r['trusted'] = trusted
        return r

    rows = [
        row(0.0, True, True),
        row(0.0, False, True, 'east corridor: shift +4.00 m'),
        row(90.0, False, False),
        row(90.0, True, True),
        row(0.0, False, method='relato:network'),
    ]
    out = {e['method']: e for e in sim_datasets.summarise_datasets(rows)}
    assert out['relato']['right'] == {'+0': [1, 2], '+90': [1, 2]}
    assert out['relato']['confident_wrong'] == 1 and out['relato']['wrong_at_alias'] == 1
    assert out['relato:network']['confident_wrong'] == 1  # no verdict: every wrong answer
    table = sim_datasets.format_datasets(list(out.values()))
    assert '| sim-building-vlp16 | ~8 m | relato | 1/2 | 1/2 | 50.0 % | 1 | 1 | 4/4 |' in table


def test_hand_held_odometry_cases(tmp_path: Path) -> None:
    cases = parse_cases('building-os0-32@5,building-vlp16-gaps@1')
    assert [c.hz for c in cases] == [2.0, 10.0]
    assert _walk_parts('building-vlp16-gaps') == ('vlp16', True)
    with pytest.raises(DataError, match='turns by itself'):
        parse_cases('building-os0-32@5+90')
    with pytest.raises(DataError, match='building-SENSOR'):
        parse_cases('building-nosuch@1')
    src = tmp_path / 'src'
    (src / 'velodyne').mkdir(parents=True)
    for k in range(6):
        np.zeros((3, 4), np.float32).tofile(src / 'velodyne' / f'{k:06d}.bin')
    (src / 'times.txt').write_text(''.join(f'{k / 10:.6e}\n' for k in range(6)))
    _link_without(src, tmp_path / 'gapped', ((2, 4),))
    assert KittiSequence(tmp_path / 'gapped').frames == [0, 1, 4, 5]

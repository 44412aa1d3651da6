"""The real data sets by name, the held-out drive's references, and the scores that rank it."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from relato_core.errors import DataError, RelatoError
from relato_core.geometry import rot_z
from relato_lab import benchmark as bench
from relato_lab import odometry_benchmark as odo
from relato_lab.data import real
from relato_lab.data.kitti import OXTS_VF, read_oxts
from relato_lab.evaluate import _params, _spread
from relato_lab.scoring import Trajectory, independent_scores, speed_path_m


def _sequence(folder: Path, scans: list[Path]) -> Path:
    """A KITTI-format raw drive of real scans (links to them) without poses."""
    (folder / 'velodyne').mkdir(parents=True)
    for k, scan in enumerate(scans):
        os.symlink(scan, folder / 'velodyne' / f'{k:06d}.bin')
    return folder


def _pair_line(i: int, j: int, T: np.ndarray) -> str:
    return f'{i} {j} ' + ' '.join(f'{v:.9f}' for v in T[:3].reshape(-1)) + '\n'


def test_the_data_root_is_relato_data_else_shared_data(monkeypatch, tmp_path):
    monkeypatch.delenv(real.DATA_ENV, raising=False)
    assert real.data_root().parts[-2:] == ('shared', 'data')
    monkeypatch.setenv(real.DATA_ENV, str(tmp_path))
    assert real.data_root() == tmp_path
    assert real.real_set('kitti00').references() == tmp_path / 'kitti_odometry_00'
    with pytest.raises(DataError, match='unknown data set'):
        real.real_set('kitti99')


def test_the_long_drive_is_found_where_it_is_built_and_says_how_to_build_it(monkeypatch, tmp_path):
    monkeypatch.setenv(real.DATA_ENV, str(tmp_path / 'data'))
    monkeypatch.setenv(real.RAW0005_ENV, str(tmp_path / 'nowhere'))
    drive = real.real_set('raw0005')
    assert drive.role == 'report' and not drive.available()
    with pytest.raises(DataError, match='kitti_raw_0005.py') as err:
        drive.sequence()
    assert real.RAW0005_ENV in str(err.value)
    built = tmp_path / 'built'
    (built / 'sequences' / '00' / 'velodyne').mkdir(parents=True)
    monkeypatch.setenv(real.RAW0005_ENV, str(built))
    assert drive.sequence() == built / 'sequences' / '00'
    # without the variable: built inside the data root
    monkeypatch.delenv(real.RAW0005_ENV)
    assert not drive.available()
    inside = tmp_path / 'data' / 'kitti_raw_0005' / 'sequences' / '00' / 'velodyne'
    inside.mkdir(parents=True)
    assert drive.sequence() == inside.parent


def test_the_benchmark_skips_a_set_that_is_not_built_with_a_line(monkeypatch, tmp_path):
    monkeypatch.setenv(real.DATA_ENV, str(tmp_path))
    monkeypatch.setenv(real.RAW0005_ENV, str(tmp_path / 'none'))
    sources, skipped = bench.resolve_sources(['raw0005', 'ouster'])
    assert sources == []
    assert len(skipped) == 2 and 'raw0005: not built' in skipped[0] and 'skipped' in skipped[0]
    with pytest.raises(DataError, match='no such folder'):
        bench.resolve_sources([str(tmp_path / 'missing')])


def test_a_pair_is_scored_against_its_chained_reference_too(kitti00_seq, tmp_path):
    scans = [kitti00_seq / 'velodyne' / f'{k:06d}.bin' for k in range(3)]
    seq = _sequence(tmp_path / 'drive', scans)
    steps = {(0, 1): rot_z(0.01), (1, 2): rot_z(0.02)}
    steps[(0, 1)][:3, 3] = [0.8, 0.0, 0.0]
    steps[(1, 2)][:3, 3] = [0.7, 0.1, 0.0]
    direct = steps[(0, 1)] @ steps[(1, 2)]
    direct[0, 3] += 0.05  # the direct reference differs from the chain by 5 cm
    (seq / 'reference_pairs_icp.txt').write_text(
        ''.join(_pair_line(i, j, T) for (i, j), T in steps.items()) + _pair_line(0, 2, direct)
    )
    refs = tmp_path / 'refs'
    refs.mkdir()
    chained = steps[(0, 1)] @ steps[(1, 2)]
    (refs / 'reference_pairs_chained_step2.txt').write_text(_pair_line(0, 2, chained))
    pairs = bench.collect_pairs([bench.Source(seq, 'drive', refs)], [1, 2], 0, 0)
    by = {(p.i, p.j): p for p in pairs}
    assert set(by) == {(0, 1), (1, 2), (0, 2)}
    assert set(by[(0, 2)].others) == {'chained'} and by[(0, 1)].others == {}
    answer = chained @ np.linalg.inv(rot_z(math.radians(90.0)))  # of the source turned 90 deg
    row = bench._scored({'x': 1}, answer, bench._truths(by[(0, 2)], 90.0))
    # the chained truth of the turned source is met exactly; the direct one is 5 cm off
    assert row['te_chained'] < 1e-6 and row['re_chained'] < 1e-4
    assert row['te'] == pytest.approx(0.05, abs=1e-6) and row['success']
    # at most one pair per (set, step)
    assert len(bench.collect_pairs([bench.Source(seq, 'drive', refs)], [1, 2], 0, 0, 1)) == 2


def test_the_per_set_table_has_each_level_and_reference():
    rows = []
    for level, re, te in ((-90.0, 0.2, 0.10), (0.0, 0.4, 0.30), (90.0, 0.3, 0.20)):
        for k in range(3):
            rows.append({'sequence': 'raw0005', 'method': 'relato:network', 'dist': 8.0,
                         'level': level, 're': re + k, 'te': te, 'success': k < 2,
                         're_chained': re, 'te_chained': te / 2,
                         'success_chained': True})  # fmt: skip
    sets = bench.summarise_sets(rows, [0.0, 4.6, 9.5])
    assert [(e['band'], e['reference']) for e in sets] == [('4.6-9.5 m', 'icp'),
                                                           ('4.6-9.5 m', 'chained')]  # fmt: skip
    icp, chained = sets
    assert icp['levels']['+0']['re'] == pytest.approx(1.4)
    assert icp['te_mean'] == pytest.approx(0.2) and chained['te_mean'] == pytest.approx(0.1)
    assert icp['success_min'] == pytest.approx(2 / 3) and chained['success_min'] == 1.0
    text = bench.format_sets(sets)
    assert '| relato:network | chained | 0.20 / 0.050 · 100 |' in text


def test_speed_integrates_to_the_path_and_an_estimate_is_ranked_by_it():
    seconds = np.arange(11) * 0.1
    assert speed_path_m(seconds, np.full(11, 5.0), 0, 10) == pytest.approx(5.0)
    assert speed_path_m(seconds, np.linspace(0, 10, 11), 0, 10) == pytest.approx(5.0)
    # a drive along a curve: 0.5 m and 1 deg of heading per scan
    stamps = (np.arange(11) * 1e8).astype(np.int64)
    truth, est = [np.eye(4)], [np.eye(4)]
    for _ in range(10):
        step = rot_z(math.radians(1.0))
        step[:3, 3] = [0.5, 0.0, 0.0]
        truth.append(truth[-1] @ step)
        wrong = rot_z(math.radians(1.2))  # 0.2 deg too much a scan, 1 % long
        wrong[:3, 3] = [0.505, 0.0, 0.0]
        est.append(est[-1] @ wrong)
    orient = Trajectory(stamps, np.stack(truth))
    speed = 0.5 * np.arange(11)  # the path by speed from the first stamp to each
    got = independent_scores(Trajectory(stamps, np.stack(est)), orient, speed)
    assert got['re_orient_median_deg'] == pytest.approx(0.2, abs=1e-6)
    assert got['path_vs_speed'] == pytest.approx(1.01, abs=1e-9)
    # a scan left out: its neighbour's step spans it, the path is the same chord sum
    keep = [k for k in range(11) if k != 4]
    part = independent_scores(Trajectory(stamps[keep], np.stack(est)[keep]), orient, speed)
    assert part['path_m'] < got['path_m'] and part['path_vs_speed'] == pytest.approx(1.01, 1e-4)
    # posed only over the first half: scored over that span, not the whole drive's
    half = independent_scores(Trajectory(stamps[:6], np.stack(est)[:6]), orient, speed)
    assert half['speed_path_m'] == pytest.approx(2.5) and half['path_vs_speed'] == pytest.approx(
        1.01, abs=1e-9
    )


def test_the_long_drive_speed_record_gives_its_path():
    refs = real.data_root() / 'kitti_raw_0005'
    if not (refs / 'oxts.txt').is_file():
        pytest.skip(f'the drive references are not at {refs} (set RELATO_DATA to ../shared/data)')
    records, seconds = read_oxts(refs)
    assert records.shape == (154, 30) and seconds[0] == 0.0
    assert speed_path_m(seconds, records[:, OXTS_VF], 0, 153) == pytest.approx(71.32, abs=0.01)


def test_benchmark_odometry_skips_the_long_drive_where_it_is_not_built(
    monkeypatch, tmp_path, capsys
):
    import argparse

    monkeypatch.setenv(real.RAW0005_ENV, str(tmp_path / 'none'))
    parser = argparse.ArgumentParser()
    odo.configure(parser)
    args = parser.parse_args(['--data', str(tmp_path), '--cases', 'raw0005@1',
                              '--out', str(tmp_path / 'out')])  # fmt: skip
    assert odo.run(args) == 1
    out = capsys.readouterr().out
    assert 'raw0005@1 skipped' in out and 'kitti_raw_0005.py' in out


def test_the_odometry_table_states_the_independent_references():
    method = {'scans_with_odometry': 3, 'scans': 3, 'success': 2, 'pairs': 2, 'ate_m': 0.1,
              're_median_deg': 0.1, 'te_median_m': 0.01, 'along_mean_mm': 1.0,
              'across_mean_mm': 0.0, 'path_ratio': 1.0, 'latency_median_ms': 30.0,
              'latency_p95_ms': 40.0, 're_orient_median_deg': 0.048, 'path_m': 71.27,
              'path_vs_speed': 0.9993, 'icp_chain_path_m': 71.39}  # fmt: skip
    rows = [{'case': 'raw0005@1', 'hz': 10.0, 'yaw_deg': 0.0, 'methods': {'relato': method}}]
    text = odo.format_markdown(rows)
    assert '| 0.048 | 71.27 / 0.9993 (ICP chain 71.39) |' in text
    assert 'heading accuracy ~0.1 deg' in text
    # a case without them says n/a and no note
    del method['re_orient_median_deg'], method['path_m']
    assert 'heading accuracy' not in odo.format_markdown(rows)


def test_evaluate_takes_any_config_value_and_spreads_pairs():
    assert _params(['preprocess.fps=exact', 'model.iterations=1']) == {
        'preprocess': {'fps': 'exact'},
        'model': {'iterations': 1},
    }
    with pytest.raises(RelatoError, match='SECTION.FIELD=VALUE'):
        _params(['iterations=1'])
    pairs = [(i, i + s, None) for s in (5, 20) for i in range(0, 40)]
    spread = _spread(pairs, 3)
    assert [(i, j) for i, j, _ in spread] == [(0, 5), (20, 25), (39, 44),
                                              (0, 20), (20, 40), (39, 59)]  # fmt: skip


def test_a_refiner_ablation_shares_relato_network_rows():
    from relato_core.config import RelatoConfig

    base = RelatoConfig().to_dict()

    def overlaid(name: str) -> dict:
        data = {k: dict(v) for k, v in base.items()}
        for section, values in bench.ABLATIONS[name].items():
            data[section].update(values)
        return data

    key = bench._network_key(base)
    assert bench._network_key(overlaid('relato_refine_fine')) == key
    assert bench._network_key(overlaid('relato_refine_1m')) == key
    assert bench._network_key(overlaid('relato_ground')) != key
    assert bench._network_key(overlaid('relato_k64')) != key


def test_a_small_rotation_error_reads_the_same_on_every_reference_pair(kitti00):
    from relato_core.geometry import transform_errors
    from relato_lab.data.kitti import read_reference_pairs

    pairs = read_reference_pairs(kitti00 / 'reference_pairs_icp.txt')
    read = []
    for _i, _j, T, *_ in pairs:
        assert abs(np.linalg.det(T[:3, :3]) - 1.0) < 1e-12
        read.append(transform_errors(T @ rot_z(math.radians(0.05)), T)[0])
    # the files' rounded rotations made a 0.05 deg error read anywhere from 0 up
    assert np.allclose(read, 0.05, atol=1e-6)

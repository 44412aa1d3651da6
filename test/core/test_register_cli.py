"""``relato register`` on real files in tmp_path."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from relato_core.geometry import rot_z, transform_errors
from relato_core.model.inference import default_weights_path
from relato_lab.cli import main
from relato_lab.data.kitti import KittiSequence


@pytest.fixture(scope='module')
def files(kitti00_seq, tmp_path_factory):
    """Scan 1 as ``.npy`` and scan 0 as ``.pcd``, with the reference ``T_0_1``."""
    seq = KittiSequence(kitti00_seq)
    ref = {(i, j): T for i, j, T, _f, _r in seq.reference_pairs()}
    out = tmp_path_factory.mktemp('clouds')
    np.save(out / 'src.npy', seq.scan(1))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(seq.scan(0)[:, :3].astype(float)))
    o3d.io.write_point_cloud(str(out / 'tgt.pcd'), cloud)
    return out / 'src.npy', out / 'tgt.pcd', ref[(0, 1)]


@pytest.mark.data
def test_register_json_with_yaw_and_png(files, tmp_path, capsys):
    src, tgt, gt = files
    png = tmp_path / 'view.png'
    if not default_weights_path('yaw').is_file():
        pytest.skip('no shipped network weights yet')
    argv = ['register', str(src), str(tgt), '--yaw', '90', '--json']
    rc = main([*argv, '--png', str(png)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out['success'] and out['message'] == 'ok'
    R = rot_z(np.deg2rad(90.0))
    re, te = transform_errors(np.array(out['transform']), gt @ np.linalg.inv(R))
    assert re < 0.5 and te < 0.15
    assert set(out['timings']) >= {'preprocess', 'network', 'refine', 'verify', 'total'}
    assert np.array(out['covariance']).shape == (6, 6)
    assert png.stat().st_size > 10_000


@pytest.mark.data
def test_register_with_a_peer_prints_text(files, capsys):
    src, tgt, gt = files
    rc = main(['register', str(src), str(tgt), '--method', 'gicp'])
    text = capsys.readouterr().out
    assert rc == 0
    assert 'T_target_source' in text and 'success: True' in text and 'timings (ms)' in text


def test_register_reports_bad_files(tmp_path, capsys):
    bad = tmp_path / 'cloud.xyz'
    bad.write_text('1 2 3\n')
    rc = main(['register', str(bad), str(bad), '--json'])
    assert rc == 2
    assert 'relato register:' in capsys.readouterr().err


def test_register_untrusted_exits_1(tmp_path, capsys):
    rng = np.random.default_rng(0)
    np.save(tmp_path / 'a.npy', rng.uniform(-20, 20, (5000, 3)))
    np.save(tmp_path / 'b.npy', rng.uniform(-20, 20, (5000, 3)))
    rc = main(['register', str(tmp_path / 'a.npy'), str(tmp_path / 'b.npy'), '--coarse', 'none'])
    assert rc == 1
    assert 'success: False' in capsys.readouterr().out


@pytest.mark.data
def test_benchmark_cli_writes_json_csv_png(kitti00, tmp_path, capsys):
    out = tmp_path / 'bench'
    argv = ['benchmark', '--data', str(kitti00), '--methods', 'gicp,kiss_icp']
    argv += ['--levels', '0,90', '--steps', '1', '--max-pairs', '1', '--out', str(out)]
    assert main([*argv, '--no-progress']) == 0
    assert '| gicp | +0 | 1 |' in capsys.readouterr().out
    data = json.loads((out / 'results.json').read_text())
    assert {r['method'] for r in data['pairs']} == {'gicp', 'kiss_icp'}
    by = {(e['method'], e['level']): e for e in data['summary']}
    assert by[('gicp', 0.0)]['success'] == 1.0 and by[('gicp', 90.0)]['success'] == 0.0
    assert by[('gicp', 'all')]['pairs'] == 2
    assert (out / 'summary.csv').read_text().startswith('method,level,pairs,')
    assert (out / 'pairs.csv').is_file() and (out / 'figure.png').stat().st_size > 10_000


def test_the_benchmark_states_each_peer_against_relato_as_a_ratio():
    from relato_lab.benchmark import format_speedups, speedups

    def row(method, level, ms, cpu, success=1.0):
        return {'method': method, 'level': level, 'ms_median': ms, 'cpu_ms_median': cpu,
                'success': success}  # fmt: skip

    summary = [
        row('relato', 0.0, 60.0, 100.0),
        row('relato', 'all', 70.0, 130.0),
        row('relato:network', 'all', 70.0, 130.0, 0.9),  # a stage of relato, not a peer
        row('fpfh_ransac', 'all', 840.0, 1560.0),
        row('kiss_matcher', 'all', 665.0, 1040.0, 0.5),
    ]
    got = {r['method']: r for r in speedups(summary)}
    assert set(got) == {'fpfh_ransac', 'kiss_matcher'}
    assert got['fpfh_ransac']['wall'] == pytest.approx(12.0)
    assert got['fpfh_ransac']['cpu'] == pytest.approx(12.0)
    assert got['kiss_matcher']['wall'] == pytest.approx(9.5) and got['kiss_matcher']['cpu'] == 8.0
    table = format_speedups(speedups(summary))
    assert '| fpfh_ransac | 12.0 | 12.0 | 100.0 % | 100.0 % |' in table
    assert '| kiss_matcher | 9.5 | 8.0 | 50.0 % | 100.0 % |' in table
    assert speedups([row('gicp', 'all', 50.0, 50.0)]) == []  # no relato in the run: no ratios

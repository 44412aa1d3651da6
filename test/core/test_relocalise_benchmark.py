"""``relato benchmark-relocalise`` as a user runs it, on a small simulated building: the table,
the JSON rows and the figure; relato claims no wrong pose; a bad ``--peer-limit`` is one line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_a_small_building_benchmark_writes_its_table(tmp_path):
    out = tmp_path / 'bench'
    cmd = [sys.executable, '-m', 'relato_lab', 'benchmark-relocalise', '--out', str(out),
           '--no-sim', '--building', '--walk-seconds', '60', '--queries', '4', '--outside', '2',
           '--peers', 'sc_icp', '--peer-queries', '2']  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = (out / 'relocalise.md').read_text()
    assert '| building' in table and '| relato |' in table and '| sc_icp |' in table
    rows = json.loads((out / 'relocalise.json').read_text())['rows']
    mine = [r for r in rows if r['method'] == 'relato']
    assert len(mine) == 6 and sum(r['inside'] for r in mine) == 4
    assert not any(r['wrong'] for r in mine)
    assert len([r for r in rows if r['method'] == 'sc_icp']) == 4  # 2 of each kind
    assert (out / 'relocalise.png').stat().st_size > 10_000


def test_a_bad_peer_limit_is_one_clear_error(tmp_path):
    cmd = [sys.executable, '-m', 'relato_lab', 'benchmark-relocalise', '--out', str(tmp_path),
           '--no-sim', '--peers', 'sc_icp', '--peer-limit', 'nobody=3']  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert '--peer-limit' in proc.stderr and 'Traceback' not in proc.stderr

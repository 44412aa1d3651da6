"""relato replay: real bags through the live registration node (its colcon install) over DDS.

Each test converts real KITTI scans (../shared/data) or a simulated drive to a bag, starts
``install/relato_ros/lib/relato_ros/registration_node`` in its own process on a private
ROS_DOMAIN_ID, replays, and asserts the score against the bag's ground truth.

Thresholds: a working system passes them; a broken one fails them (the identity, i.e. a node
that reports no motion, gives TE ~0.8 m per scan at 10 Hz, ~4 m at step 5, RE 90 deg with
+90 deg per scan, RE 15-45 deg in the simulated turn). Sequence 00's ground truth is good to
~0.2 m per frame only in frames 0-13 (see ../shared/data/README.md): the bags here carry the
dense-ICP reference pairs as ground truth instead (``--ground-truth reference``, accurate to a
few cm).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from relato_lab.cli import main as cli_main
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.kitti2bag import convert, read_summary
from relato_lab.replay import DONE_COUNTERS, find_node_executable, replay
from relato_lab.scoring import read_odometry, score_bags

pytestmark = [pytest.mark.ros, pytest.mark.data]

WEIGHTS = Path(__file__).resolve().parents[2] / 'relato_core' / 'weights'


@pytest.fixture
def node_params() -> list[str]:
    """The node's default pipeline once the network weights ship; the FPFH coarse before."""
    if any(WEIGHTS.glob('relato_*.pt')):
        return []
    return ['pipeline.coarse:=fpfh']


@pytest.fixture(autouse=True)
def private_domain(spare_domain: int) -> None:
    try:
        find_node_executable()
    except Exception as err:  # noqa: BLE001
        pytest.skip(f'registration_node not installed: {err}')


def _replay_and_score(bag: Path, out: Path, params: list[str], **kwargs):
    result = replay(bag, out, params=params, progress=False, **kwargs)
    (score,) = [s for s in score_bags(result.out_bag, bag)[0] if s.name == 'relato']
    return result, score


@pytest.mark.slow
def test_real_scans_at_10hz(kitti00_seq: Path, tmp_path: Path, node_params: list[str]) -> None:
    bag = tmp_path / 'seq00'
    convert(kitti00_seq, bag, end=10, ground_truth='reference', progress=False)
    result, s = _replay_and_score(bag, tmp_path / 'run', node_params)
    assert (result.published, result.odometry, result.timeouts) == (11, 11, 0)
    assert s.num_pairs == 10 and s.success_rate >= 0.9
    assert s.re_median_deg < 1.0 and s.te_median_m < 0.15
    assert s.latency_median_ms is not None and s.latency_median_ms > 0
    # the output bag alone re-scores: it carries the ground truth
    assert len(read_odometry(result.out_bag, '/ground_truth')) == 11


@pytest.mark.slow
def test_real_scans_at_step_5(kitti00_seq: Path, tmp_path: Path, node_params: list[str]) -> None:
    bag = tmp_path / 'step5'
    # a sensor mounted turned by 0.5 rad on the base: the node reports base_link's odometry
    # (node.sensor_extrinsic from the bag's mount), the scoring turns it back into the sensor's
    mount = [0.3, 0.0, 1.7, 0.0, 0.0, 0.5]
    convert(kitti00_seq, bag, every=5, ground_truth='reference', mount=mount, progress=False)
    assert read_summary(bag)['frames'] == [0, 5, 10, 15]
    result, s = _replay_and_score(bag, tmp_path / 'run', node_params)
    assert result.published == 4 and result.timeouts == 0
    assert result.mount == mount
    assert any(a.startswith('node.sensor_extrinsic:=[0.3') for a in result.node_command)
    base = read_odometry(result.out_bag, '/odom')
    assert base.child_frame_id == 'base_link'
    step = base.poses[1][:3, 3]  # ~3.6 m forward in the sensor's frame, turned 0.5 rad
    assert abs(np.degrees(np.arctan2(step[1], step[0])) - np.degrees(0.5)) < 3.0
    assert s.num_pairs == 3 and s.num_success == 3
    assert s.re_max_deg < 2.0 and s.te_max_m < 0.3


@pytest.mark.slow
def test_real_scans_with_90_deg_per_scan_through_the_cli(
    kitti00_seq: Path, tmp_path: Path, node_params: list[str], capsys: pytest.CaptureFixture
) -> None:
    """``relato replay`` as a user runs it, KISS-ICP alongside; then ``relato score``."""
    bag = tmp_path / 'spin'
    convert(kitti00_seq, bag, end=5, yaw_per_scan_deg=90.0, ground_truth='reference',
            progress=False)  # fmt: skip
    out = tmp_path / 'run'
    argv = ['replay', str(bag), '--out', str(out), '--compare-kiss', '--no-progress']
    for p in node_params:
        argv += ['--param', p]
    assert cli_main(argv) == 0
    printed = capsys.readouterr().out
    assert 'published 6 scans, odometry for 6' in printed and '0 timeouts' in printed
    data = json.loads((out / 'score.json').read_text())
    s = data['relato']
    assert s['num_pairs'] == 5 and s['success_rate'] >= 0.8
    assert s['re_median_deg'] < 2.0 and s['te_median_m'] < 0.2
    assert data['kiss-icp']['num_pairs'] == 5  # scored side by side (it fails at 90 deg/scan)
    assert (out / 'trajectory.png').stat().st_size > 10_000
    assert cli_main(['score', str(out / 'bag')]) == 0
    assert f'{s["num_success"]}/5' in capsys.readouterr().out


@pytest.mark.slow
def test_simulated_hard_turn_at_1hz(tmp_path: Path, node_params: list[str]) -> None:
    from relato_lab.data.synth import simulate_sequence

    seq_dir = simulate_sequence(tmp_path / 'sim', 9, seed=5, trajectory='turns', hz=1.0,
                                progress=False)  # fmt: skip
    seq = KittiSequence(seq_dir)
    yaw = [abs(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
           for T in (seq.relative(k - 1, k) for k in range(1, 9))]  # fmt: skip
    turn = int(np.argmax(yaw)) + 1  # the scan after the hardest turn
    assert yaw[turn - 1] >= 25.0, f'the simulated drive does not turn hard: {yaw}'
    start = max(0, turn - 3)
    bag = tmp_path / 'turn'
    convert(seq_dir, bag, start=start, end=min(8, start + 5), progress=False)
    result, s = _replay_and_score(bag, tmp_path / 'run', node_params)
    assert result.timeouts == 0
    assert s.success_rate >= 0.8 and s.re_median_deg < 2.0 and s.te_median_m < 0.3


@pytest.mark.slow
def test_recorded_rate_accounts_for_every_scan(
    kitti00_seq: Path, tmp_path: Path, node_params: list[str]
) -> None:
    """At the recorded pace the node may drop scans; each is answered or counted, none lost."""
    bag = tmp_path / 'rec'
    convert(kitti00_seq, bag, start=4, end=8, ground_truth='reference', progress=False)
    result, s = _replay_and_score(bag, tmp_path / 'run', node_params, rate='recorded')
    assert result.published == 5
    counters = result.node_counters
    consumed = sum(counters.get(k, 0) for k in DONE_COUNTERS)
    # what the node's DDS reader replaced while it was busy never reaches its counters
    assert counters.get('received') + result.not_received == 5
    assert consumed == counters.get('received')
    assert result.odometry + result.node_no_output + result.not_received == 5
    assert s.num_pairs == 4 and s.num_estimated == result.odometry - 1
    assert s.success_rate == s.num_success / 4


def test_replay_rejects_bad_input(kitti00_seq: Path, tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer

    from relato_core.errors import DataError
    from relato_lab.replay import ReplayError

    empty = tmp_path / 'empty'
    with Writer(empty, version=8):
        pass
    with pytest.raises(DataError, match='no sensor_msgs/PointCloud2'):
        replay(empty, tmp_path / 'a', progress=False)
    with pytest.raises(DataError, match='cannot open bag'):
        replay(tmp_path / 'missing', tmp_path / 'b', progress=False)
    bag = tmp_path / 'bag'
    convert(kitti00_seq, bag, end=1, progress=False)
    with pytest.raises(ReplayError, match='section.field:=value'):
        replay(bag, tmp_path / 'c', params=['pipeline.coarse=fpfh'], progress=False)
    with pytest.raises(ReplayError, match="--rate must be 'fast' or 'recorded'"):
        replay(bag, tmp_path / 'd', rate='slow', progress=False)
    with pytest.raises(ReplayError, match='--map-voxel must be >= 0'):
        replay(bag, tmp_path / 'g', map_voxel=-0.1, progress=False)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('ROS_DOMAIN_ID', '240')
        with pytest.raises(ReplayError, match='ROS_DOMAIN_ID'):
            replay(bag, tmp_path / 'f', progress=False)
    (tmp_path / 'e' / 'bag').mkdir(parents=True)
    with pytest.raises(ReplayError, match='exists already'):
        replay(bag, tmp_path / 'e', progress=False)

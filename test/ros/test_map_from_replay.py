"""``relato map build R`` of a replay's output folder (``relato replay BAG --out R``): real
KITTI scans as a bag with the sensor mounted turned and raised on the base, replayed through
the live node over DDS; the map is built from the replayed clouds placed by the node's
``/odom`` and the mounting, and a scan of the bag is then placed in it at another yaw. A replay
whose clouds are gone is one clear error."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from relato_core.geometry import rot_z, transform_errors
from relato_core.geometry.transforms import xyzrpy_to_transform
from relato_lab.cli import main as cli_main
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.kitti2bag import convert
from relato_lab.replay import find_node_executable, replay
from relato_lab.scoring import read_odometry

pytestmark = [pytest.mark.ros, pytest.mark.data]

WEIGHTS = Path(__file__).resolve().parents[2] / 'relato_core' / 'weights'
MOUNT = [0.3, 0.0, 1.2, 0.0, 0.0, 0.5]  # base_link -> velodyne: x y z (m), roll pitch yaw (rad)


@pytest.fixture(autouse=True)
def private_domain(spare_domain: int) -> None:
    try:
        find_node_executable()
    except Exception as err:  # noqa: BLE001
        pytest.skip(f'registration_node not installed: {err}')


@pytest.mark.slow
def test_a_map_from_a_replay_places_its_scans(
    kitti00_seq: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    bag = tmp_path / 'seq00'
    convert(kitti00_seq, bag, end=10, mount=MOUNT, progress=False)
    params = [] if any(WEIGHTS.glob('relato_*.pt')) else ['pipeline.coarse:=fpfh']
    run = tmp_path / 'run'
    result = replay(bag, run, params=params, progress=False)
    assert result.odometry == 11
    out = tmp_path / 'map.npz'
    assert cli_main(['map', 'build', str(run), '--out', str(out), '--distance', '2']) == 0
    from relato_core.localisation import Relocaliser, load_map

    data = load_map(out)
    assert len(data) >= 3 and str(run) in data.source
    # the keyframes are the odometry's base poses moved by the mounting (the sensor's poses)
    odom = read_odometry(run / 'bag', '/odom')
    T_base_sensor = np.asarray(xyzrpy_to_transform(np.asarray(MOUNT)), np.float64)
    first = data.kf_frames[0]
    assert np.allclose(data.kf_poses[0], odom.poses[first] @ T_base_sensor, atol=1e-6)
    # a scan of the bag that is not a keyframe, turned: placed where the odometry had it
    k = next(f for f in range(3, 10) if f not in set(data.kf_frames.tolist()))
    scan = KittiSequence(kitti00_seq).scan(sorted(KittiSequence(kitti00_seq).frames)[k])
    yaw = rot_z(np.radians(-110.0))
    turned = scan.copy()
    turned[:, :3] = scan[:, :3] @ yaw[:3, :3].T.astype(scan.dtype)
    res = Relocaliser(data).relocalise(turned)
    assert res.success, res.message
    truth = odom.poses[k] @ T_base_sensor @ np.linalg.inv(yaw)
    rot, trans = transform_errors(res.transform, truth)
    assert rot < 1.0 and trans < 0.3, (rot, trans)
    # the replay names its input bag for the clouds: gone, the build says so in one line
    shutil.rmtree(bag)
    capsys.readouterr()
    code = cli_main(['map', 'build', str(run), '--out', str(tmp_path / 'again.npz')])
    err = capsys.readouterr().err
    assert code != 0 and 'did not keep its clouds' in err and 'Traceback' not in err

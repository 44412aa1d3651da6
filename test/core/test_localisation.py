"""Saved maps and relocalisation: the descriptor, the map file's checks, placing scans at any
yaw in a simulated map and refusing scans from elsewhere (real KITTI when it is there)."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from relato_core.config import RelatoConfig
from relato_core.geometry import rot_z, transform_errors
from relato_core.localisation import MapBuilder, MapError, Relocaliser, load_map, save_map
from relato_core.localisation.descriptor import SECTORS, context_distance, ring_key, scan_context

RAW5 = Path('/work/data/kitti_raw_0005/sequences/00')


def _turned(points: np.ndarray, yaw: float) -> np.ndarray:
    out = np.array(points, copy=True)
    out[:, :3] = out[:, :3] @ rot_z(yaw)[:3, :3].T.astype(out.dtype)
    return out


@pytest.fixture(scope='module')
def sim():
    from relato_lab.data.synth import SceneSimulator

    return SceneSimulator(seed=4, trajectory='drive', frames=160, hz=10, speed=8.0)


@pytest.fixture(scope='module')
def sim_map(sim, tmp_path_factory):
    builder = MapBuilder(RelatoConfig(), source='sim')
    for k in range(len(sim)):
        if builder.wants(sim.poses[k]):
            builder.add(sim.scan(k), sim.poses[k], k)
        else:
            builder.add(np.zeros((0, 4), np.float32), sim.poses[k], k)
    path = save_map(tmp_path_factory.mktemp('map') / 'sim.npz', builder.finish())
    return path


def test_ring_key_is_yaw_invariant_and_the_shift_is_the_yaw(sim):
    scan = sim.scan(40)
    ctx = scan_context(scan)
    turned = scan_context(_turned(scan, np.radians(96.0)))  # the sensor turned by -96 deg
    assert np.allclose(ring_key(ctx), ring_key(turned), atol=0.02)
    dist, yaw = context_distance(turned, ctx[None])
    assert dist[0] < 0.1
    assert abs(np.degrees(yaw[0]) + 96.0) <= 360.0 / SECTORS
    other = scan_context(sim.scan(150))  # 80 m away
    assert context_distance(turned, other[None])[0][0] > dist[0] + 0.1


def test_map_file_round_trip(sim_map):
    data = load_map(sim_map)
    assert len(data) >= 20  # 4 m spacing over ~130 m
    assert data.path_length() > 100.0
    again = load_map(save_map(sim_map.with_name('again.npz'), data))
    assert np.array_equal(again.map_points, data.map_points)
    assert np.array_equal(again.kf_poses, data.kf_poses)
    assert np.array_equal(again.kf_prepared[3].net_points, data.kf_prepared[3].net_points)


@pytest.mark.parametrize('kind', ['missing', 'empty', 'garbage', 'foreign', 'version', 'cut'])
def test_a_bad_map_file_is_one_clear_error(sim_map, tmp_path, kind):
    bad = tmp_path / 'bad.npz'
    if kind == 'empty':
        bad.write_bytes(b'')
    elif kind == 'garbage':
        bad.write_bytes(np.random.default_rng(0).bytes(5000))
    elif kind == 'foreign':
        np.savez(bad, points=np.zeros((10, 3)))
    elif kind == 'version':
        with np.load(sim_map) as z:
            arrays = {k: z[k] for k in z.files}
        header = json.loads(str(arrays['header']))
        header['version'] = 99
        arrays['header'] = np.array(json.dumps(header))
        np.savez(bad, **arrays)
    elif kind == 'cut':
        bad.write_bytes(sim_map.read_bytes()[: sim_map.stat().st_size // 2])
    with pytest.raises(MapError) as err:
        load_map(bad)
    assert str(bad) in str(err.value) and '\n' not in str(err.value)
    if kind == 'version':
        assert 'version 99' in str(err.value)
    proc = subprocess.run(
        [sys.executable, '-m', 'relato_lab', 'relocalise', str(bad), str(bad)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert 'Traceback' not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_relocalises_at_any_yaw_from_another_sensor_and_refuses_elsewhere(sim, sim_map):
    from relato_lab.data.sensors import sensor_model
    from relato_lab.data.synth import SceneSimulator

    reloc = Relocaliser(load_map(sim_map))
    query_sim = copy.copy(sim)  # the same scene seen by another sensor, mounted elsewhere
    query_sim.sensor = sensor_model('os1-64')
    rng = np.random.default_rng(3)
    for k in (23, 71, 118):  # between keyframes, at any yaw, 0.5 m off the path
        pose = sim.poses[k] @ rot_z(rng.uniform(-np.pi, np.pi))
        pose[:3, 3] += [0.5, -0.4, query_sim.sensor.height - sim.sensor.height]
        res = reloc.relocalise(query_sim.scan_at(pose, key=(9, k)))
        assert res.success, res.message
        rot, trans = transform_errors(res.transform, pose)
        assert rot < 1.0 and trans < 0.2, (k, rot, trans)
        assert res.candidates >= 2
    elsewhere = SceneSimulator(seed=11, trajectory='drive', frames=60, hz=10, speed=8.0)
    for k in (10, 45):
        res = reloc.relocalise(_turned(elsewhere.scan(k), rng.uniform(-np.pi, np.pi)))
        assert not res.success
        assert 'not in the map' in res.message or 'ambiguous' in res.message


@pytest.mark.skipif(not RAW5.is_dir(), reason='the real KITTI raw drive 0005 is not built here')
def test_real_drive_cli(tmp_path):
    out = tmp_path / 'raw5.npz'
    cmd = [sys.executable, '-m', 'relato_lab']
    subprocess.run([*cmd, 'map', 'build', str(RAW5), '--out', str(out), '--distance', '3'],
                   check=True, capture_output=True)  # fmt: skip
    show = subprocess.run([*cmd, 'map', 'show', str(out)], check=True, capture_output=True,
                          text=True)  # fmt: skip
    assert 'keyframes' in show.stdout and out.with_suffix('.png').is_file()
    from relato_lab.data.kitti import KittiSequence

    seq = KittiSequence(RAW5)
    scan = tmp_path / 'q.npy'
    np.save(scan, seq.scan(77))
    proc = subprocess.run([*cmd, 'relocalise', str(out), str(scan), '--json', '--yaw', '135'],
                          capture_output=True, text=True, check=False)  # fmt: skip
    answer = json.loads(proc.stdout)
    assert proc.returncode == 0 and answer['success'], answer['message']
    gt = seq.pose_velo(77) @ np.linalg.inv(rot_z(np.radians(135.0)))
    rot, trans = transform_errors(np.array(answer['transform']), gt)
    assert rot < 1.0 and trans < 0.3
    assert {'message', 'candidates', 'ms'} <= set(answer)


def test_a_place_that_fits_twice_is_refused_as_ambiguous(sim):
    """Two copies of one place 150 m apart (a repeated street): the scan fits both equally."""
    scan = sim.scan(40)
    builder = MapBuilder(RelatoConfig(), source='twice')
    far = np.eye(4)
    far[:3, 3] = [150.0, 0.0, 0.0]
    builder.add(scan, np.eye(4), 0)
    builder.add(scan, far @ rot_z(np.radians(70.0)), 1)
    reloc = Relocaliser(builder.finish())
    res = reloc.relocalise(_turned(scan, np.radians(-120.0)))
    assert not res.success
    assert res.message.startswith('ambiguous'), res.message
    assert sum(a.verified for a in res.answers) >= 2


def test_a_decision_that_needs_more_refinements_than_its_budget_is_refused(sim):
    """The same two copies with a budget of one refinement: the rival's quick check says it
    could fit as well, so one refinement cannot decide: refused as undecided, not placed."""
    scan = sim.scan(40)
    far = np.eye(4)
    far[:3, 3] = [150.0, 0.0, 0.0]
    builder = MapBuilder(RelatoConfig(), source='twice')
    builder.add(scan, np.eye(4), 0)
    builder.add(scan, far @ rot_z(np.radians(70.0)), 1)
    config = RelatoConfig().replace('map', max_refinements=1)
    res = Relocaliser(builder.finish(), config).relocalise(_turned(scan, np.radians(-120.0)))
    assert not res.success
    assert res.message.startswith('undecided'), res.message
    assert sum(a.refined for a in res.answers) == 1


@pytest.fixture(scope='module')
def building():
    """A simulated building (aliased corridors, a symmetric hall) walked through for 150 s with
    an OS0-64 held in the hand, mapped; queries from an OS1-64."""
    from relato_lab.data.sensors import sensor_model
    from relato_lab.data.synth import SceneSimulator

    sim = SceneSimulator(seed=2, trajectory='walk', frames=151, hz=1.0, scene='building',
                         sensor=sensor_model('os0-64'))  # fmt: skip
    builder = MapBuilder(RelatoConfig(), source='building')
    for k in range(len(sim)):
        scan = sim.scan(k) if builder.wants(sim.poses[k]) else np.zeros((0, 3), np.float32)
        builder.add(scan, sim.poses[k], k)
    sim.sensor = sensor_model('os1-64')
    return sim, Relocaliser(builder.finish())


def test_in_a_building_a_scan_is_placed_right_or_refused_never_wrong(building):
    from relato_lab.data.synth import SceneSimulator

    sim, reloc = building
    rng = np.random.default_rng(8)
    right = 0
    for i, t in enumerate(rng.uniform(0, 150, 6)):
        pose = sim.poses_at(np.array([t]))[0] @ rot_z(rng.uniform(-np.pi, np.pi))
        res = reloc.relocalise(sim.scan_at(pose, key=(77, i)))
        if res.success:
            rot, trans = transform_errors(res.transform, pose)
            assert rot < 1.0 and trans < 0.2, (t, rot, trans, res.message)
            right += 1
    assert right >= 3  # the others refused: the corridors repeat, the hall is symmetric
    # another building of the same design (corridors with doors at a period, a hall), from its
    # floors: its stairwell is the same module as this one's (the same place, geometrically)
    other = SceneSimulator(seed=5, trajectory='walk', frames=60, hz=1.0, scene='building',
                           sensor=sim.sensor)  # fmt: skip
    floors = [k for k in range(len(other)) if abs(other.poses[k][2, 3] - 1.45) < 0.3]
    for k in floors[:: max(1, len(floors) // 3)][:3]:
        res = reloc.relocalise(other.scan_at(other.poses[k] @ rot_z(rng.uniform(-np.pi, np.pi)),
                                             key=(78, k)))  # fmt: skip
        assert not res.success, res.message

"""The simulator's building: determinism, exact truth, the hand-held walk and the aliases."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from relato_core.errors import DataError
from relato_core.geometry import rot_z, transform_errors
from relato_lab.data.building import BuildingLayout, read_building
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.synth import SceneSimulator, sensor_model, simulate_sequence

pytest.importorskip('open3d')


@pytest.fixture(scope='module')
def sim() -> SceneSimulator:
    """A short rolling walk at 2 Hz with the VLP-16 (the fewest rays)."""
    return SceneSimulator(
        5, scene='building', frames=40, hz=2.0, sensor=sensor_model('vlp16'), rolling=True
    )


def _world(sim: SceneSimulator, k: int) -> np.ndarray:
    """Scan ``k``'s points in the world, each moved with the truth at its own firing time."""
    points, times = sim.scan_with_times(k)
    poses = sim.poses_at(k / sim.hz + times.astype(np.float64))
    homogeneous = np.c_[points[:, :3], np.ones(len(points))]
    return np.einsum('nij,nj->ni', poses, homogeneous)[:, :3]


def test_same_seed_same_scene_and_scans(sim: SceneSimulator) -> None:
    again = SceneSimulator(
        5, scene='building', frames=40, hz=2.0, sensor=sensor_model('vlp16'), rolling=True
    )
    assert again.scene.layout == sim.scene.layout
    np.testing.assert_array_equal(again.scene.vertices, sim.scene.vertices)
    np.testing.assert_array_equal(again.poses, sim.poses)
    np.testing.assert_array_equal(again.scan(7), sim.scan(7))
    other = SceneSimulator(6, scene='building', frames=2, sensor=sensor_model('vlp16'))
    assert other.scene.layout != sim.scene.layout


def test_points_moved_with_the_truth_land_on_surfaces(sim: SceneSimulator) -> None:
    for k in (0, 15, 39):
        dist = sim.scene.surface_distance(_world(sim, k))
        assert len(dist) > 5000
        # range noise 2 cm (times the material's scale): on a surface within a few sigma
        assert np.median(dist) < 0.02 and np.percentile(dist, 99) < 0.08
    # the same points placed with the stamp's pose instead (no motion within the sweep) miss
    points, _ = sim.scan_with_times(15)
    frozen = points[:, :3] @ sim.poses[15][:3, :3].T + sim.poses[15][:3, 3]
    assert np.percentile(sim.scene.surface_distance(frozen), 99) > 0.1


def test_every_sensor_model_scans_it(sim: SceneSimulator) -> None:
    from relato_lab.data.sensors import SENSORS

    pose = sim.poses[3]
    for name in SENSORS:
        scan = sim.scene.scan(pose, sensor_model(name), np.random.default_rng(0))
        world = scan[:, :3] @ pose[:3, :3].T + pose[:3, 3]
        assert len(scan) > 5000, name
        assert np.percentile(sim.scene.surface_distance(world), 99) < 0.08, name


def test_glass_is_seen_through_except_head_on(sim: SceneSimulator) -> None:
    L = sim.scene.layout
    hy = L.hall[1] / 2
    origin = np.array([[0.0, hy - 3.0, 1.5]] * 2, dtype=np.float32)
    # towards the glazed side of the hall: obliquely through it, head on from it
    oblique = np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), -0.05])
    directions = np.stack([oblique / np.linalg.norm(oblique), [0.0, 1.0, 0.0]]).astype(np.float32)
    hit = sim.scene.cast(origin, directions)
    beyond = origin[0] + directions[0] * hit['t_hit'][0]
    assert beyond[1] > hy + 0.2 or not np.isfinite(hit['t_hit'][0])  # outside, or nothing
    assert abs(origin[1, 1] + hit['t_hit'][1] - (hy + 0.075)) < 0.02  # the pane itself


def test_walk_like_a_person(sim: SceneSimulator) -> None:
    rates = sim._vehicle_at.rates()
    assert np.abs(rates['yaw_rate']).max() <= 90.0 + 1e-6
    assert np.abs(rates['yaw_rate']).max() > 60.0  # it does swing fast
    assert np.abs(rates['pitch']).max() <= 15.0 and np.abs(rates['roll']).max() <= 15.0
    assert np.abs(rates['pitch']).max() > 8.0
    walking = rates['walking_speed']
    assert 1.0 <= np.median(walking) <= 1.5 and walking.max() <= 1.5 + 1e-9
    heights = sim.poses[:, 2, 3]
    assert np.all(np.abs(heights - 1.45) < 0.1)  # the first 20 s stay on the ground floor


def test_a_long_walk_climbs_and_revisits(sim: SceneSimulator) -> None:
    layout = BuildingLayout.random(5)
    from relato_lab.data.building import HandheldWalk

    walk = HandheldWalk(layout, 600.0, 5)
    clearance = sim.scene.surface_distance(walk.states[::10, :3])
    assert clearance.min() > 0.25  # never through a wall, a door or a step
    z = walk.states[:, 2]
    assert z.max() > layout.floor_height + 1.0  # upstairs
    xy = walk.states[:, :2]
    start = xy[0]
    back = np.linalg.norm(xy - start, axis=1) < 1.0
    later = np.nonzero(back & (walk.times > 60.0))[0]
    assert len(later) > 0  # the loop comes back to where it started


def _corridor_pose(layout: BuildingLayout, door: int, yaw_deg: float = 0.0) -> np.ndarray:
    pose = rot_z(np.radians(yaw_deg))
    pose[:3, 3] = (layout.door_x()[door], 0.1, 1.45)
    return pose


def test_aliases_of_the_repeating_corridor(sim: SceneSimulator) -> None:
    L = sim.scene.layout
    pose_i, pose_j = _corridor_pose(L, 4, 10.0), _corridor_pose(L, 5, -5.0)
    aliases = L.pair_aliases(pose_i, pose_j)
    shift = [a for a in aliases if 'shift -' in a.label and f'{L.period:.2f}' in a.label]
    assert len(shift) == 1
    truth = np.linalg.inv(pose_i) @ pose_j
    # a scan from where the alias puts scan j is the same scan: the corridor repeats exactly
    moved = pose_i @ shift[0].T_ij
    a = sim.scan_at(pose_j, key=(1,))
    b = sim.scan_at(moved, key=(1,))
    from scipy.spatial import cKDTree

    near = cKDTree(a[:, :3]).query(b[:, :3])[0]
    assert np.median(near) < 0.05
    # the helper names the alias an estimate lands on, not the truth
    assert L.alias_of(shift[0].T_ij, pose_i, pose_j) == shift[0].label
    assert L.alias_of(truth, pose_i, pose_j) is None
    re, te = transform_errors(shift[0].T_ij, truth)
    assert re < 1e-6 and abs(te - L.period) < 1e-6
    # half turns about the doors and pilasters too, and the hall turned about its centre
    assert any('half turn' in a.label for a in aliases)
    hall_i, hall_j = rot_z(0.3), rot_z(1.0)
    hall_i[:3, 3], hall_j[:3, 3] = (1.0, -1.0, 1.45), (2.5, 1.0, 1.45)
    assert [a.label for a in L.pair_aliases(hall_i, hall_j)] == [
        'ground floor (hall centre): half turn about x=0.00 m'
    ]


def test_upstairs_only_the_structure_repeats(sim: SceneSimulator) -> None:
    L = sim.scene.layout
    pose_i, pose_j = _corridor_pose(L, 4), _corridor_pose(L, 5)
    pose_i[2, 3] = pose_j[2, 3] = L.floor_height + 1.45
    assert L.pair_aliases(pose_i, pose_j, exact_only=True) == []
    # its walls and door openings repeat (not the doors, the clutter, the people)
    labels = {a.label.split(':')[0] for a in L.pair_aliases(pose_i, pose_j)}
    assert labels == {'upper corridor (approximate)'}
    pose_j[:3, 3] = (L.xs + 3.0, -1.0, 1.45)  # on the stairs nothing repeats
    assert L.pair_aliases(pose_i, pose_j) == []


def test_sequence_on_disk_tells_its_building(tmp_path: Path) -> None:
    seq_dir = simulate_sequence(
        tmp_path,
        frames=3,
        seed=5,
        hz=2.0,
        progress=False,
        sensor=sensor_model('vlp16'),
        scene='building',
    )
    layout, first = read_building(seq_dir)
    assert layout == BuildingLayout.random(5)
    seq = KittiSequence(seq_dir)
    world = first @ seq.pose_velo(2)
    sim = SceneSimulator(5, scene='building', frames=3, hz=2.0, sensor=sensor_model('vlp16'))
    np.testing.assert_allclose(world, sim.poses[2], atol=1e-5)
    assert json.loads((seq_dir / 'building.json').read_text())['layout']['seed'] == 5
    assert read_building(tmp_path) is None


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from relato_lab.cli import main as relato_main

    args = ['synth', str(tmp_path), '--scene', 'building', '--sensor', 'vlp16', '--frames', '2']
    assert relato_main([*args, '--seed', '5', '--hz', '2', '--quiet']) == 0
    assert 'a building, hand-held' in capsys.readouterr().out
    assert read_building(tmp_path / 'sequences' / '00')[0] == BuildingLayout.random(5)
    assert relato_main([*args, '--trajectory', 'drive', '--quiet']) != 0
    assert 'walked through' in capsys.readouterr().err


def test_bad_options() -> None:
    with pytest.raises(DataError, match='walked'):
        SceneSimulator(0, 'drive', frames=2, scene='building')
    with pytest.raises(DataError, match='scene'):
        SceneSimulator(0, frames=2, scene='forest')

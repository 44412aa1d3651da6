"""Verification that knows when the world repeats: the alias check (relato_core/ambiguity.py).

Deterministic aliased scenes (relato_lab/data/aliased.py, ray cast with an OS0-32 model): a
corridor whose door recesses repeat exactly every 3.5 m and a hall symmetric under a half turn,
each with an unaliased twin. A pair whose true offset is small is registered at its alias (one
door period along; the half turn): the answer fits as well as the truth, and the check must
refuse it; the unaliased twin's true answer and real KITTI pairs must pass.
"""

from __future__ import annotations

import numpy as np
import pytest
import small_gicp

from relato_core.ambiguity import AmbiguitySettings, ambiguity, support, target_from_points
from relato_core.config import RelatoConfig
from relato_core.errors import ConfigError
from relato_core.geometry import rot_z, transform_errors
from relato_core.registrar import Registrar
from relato_lab.data.aliased import PERIOD, AliasedScene


def local(**verify: object) -> RelatoConfig:
    """GICP from the guess only (no global stage, no fallback): the answer is the start's."""
    cfg = RelatoConfig().replace('pipeline', coarse='none', fallback='none', threads=1)
    return cfg.replace('verify', ambiguity_guess_radius=0.0, **verify)


@pytest.fixture(scope='module')
def corridor():
    """A pair 2-4 m apart along the exactly repeating corridor, and its truth."""
    scene = AliasedScene('corridor', azimuth_steps=512)
    src, tgt, T, T_w_t = scene.pair(np.random.default_rng([2, 38]), (2.0, 4.0))
    return src, tgt, T, T_w_t


@pytest.fixture(scope='module')
def hall():
    scene = AliasedScene('hall', azimuth_steps=512)
    return scene.pair(np.random.default_rng([0, 38]), (2.0, 4.0))


@pytest.fixture(scope='module')
def asymmetric_hall():
    scene = AliasedScene('hall_asymmetric', azimuth_steps=512)
    return scene.pair(np.random.default_rng([0, 38]), (2.0, 4.0))


def voxels(points: np.ndarray) -> np.ndarray:
    """The cloud on a 0.25 m grid (what a map or the pipeline's refiner holds)."""
    cloud = small_gicp.voxelgrid_sampling(np.ascontiguousarray(points, np.float64), 0.25)
    return cloud.points()[:, :3]


def door_along(T: np.ndarray, T_w_t: np.ndarray, k: int = 1) -> np.ndarray:
    """``T`` (target <- source) moved ``k`` door periods along the corridor (world x)."""
    step = np.eye(4)
    step[:3, 3] = np.linalg.inv(T_w_t)[:3, :3] @ np.array([k * PERIOD, 0.0, 0.0])
    return step @ T


def half_turn(T: np.ndarray, T_w_t: np.ndarray) -> np.ndarray:
    """``T`` turned by the hall's own symmetry (a half turn about the world's vertical axis
    through the hall's centre), in the target frame."""
    return np.linalg.inv(T_w_t) @ rot_z(np.pi) @ T_w_t @ T


class TestThePlainFunction:
    """``ambiguity(source, target, pose)`` on arrays: what a relocalisation reuses."""

    def test_a_corridor_pose_and_its_next_door_are_aliases(self, corridor):
        src, tgt, T, T_w_t = corridor
        target = target_from_points(voxels(tgt))
        s = AmbiguitySettings()
        for pose in (T, door_along(T, T_w_t)):
            found = ambiguity(voxels(src), target, pose, s)
            assert found.ambiguous and found.ratio >= s.max_ratio, found.message()
            assert 'aliased' in found.message()
        # the alias it names is a door period (or a half turn) away, not a slip of the pose
        a = found.alias
        assert a.translation > 2.0 or a.rotation_deg > 90.0

    def test_the_support_of_a_true_alias_is_about_the_poses(self, corridor):
        src, tgt, T, T_w_t = corridor
        target = target_from_points(voxels(tgt))
        at_T, at_alias = support(voxels(src), target, T, door_along(T, T_w_t), 0.3)
        assert at_T > 50 and 0.8 * at_T <= at_alias <= 1.25 * at_T, (at_T, at_alias)

    def test_a_hall_and_its_half_turn_are_aliases(self, hall):
        """From the half-turned answer the search finds the truth, with more support: the
        truth's viewpoint is nearer the target's (measured 1.77)."""
        src, tgt, T, T_w_t = hall
        target, points = target_from_points(voxels(tgt)), voxels(src)
        found = ambiguity(points, target, half_turn(T, T_w_t), AmbiguitySettings())
        assert found.ambiguous, found.message()
        re, te = transform_errors(found.alias.transform, T)
        assert re < 2.0 and te < 0.3  # the alias it found is the truth
        # without the half turn in the search, nothing else fits as well
        off = ambiguity(points, target, half_turn(T, T_w_t), AmbiguitySettings(half_turn=False))
        assert off.ratio < found.ratio

    def test_the_unaliased_hall_is_unique(self, asymmetric_hall):
        src, tgt, T, _ = asymmetric_hall
        found = ambiguity(voxels(src), target_from_points(voxels(tgt)), T, AmbiguitySettings())
        assert not found.ambiguous and found.ratio < 0.7, found.message()  # measured 0.45

    def test_a_featureless_tube_is_its_own_alias(self):
        """Nothing moves off its surface under a shift along a tube: no evidence either way
        is an alias (ratio 1), not uniqueness."""
        rng = np.random.default_rng(4)

        def tube(n: int) -> np.ndarray:
            x, a = rng.uniform(-40.0, 40.0, n), rng.uniform(0.0, 2 * np.pi, n)
            return np.stack([x, 2.0 * np.cos(a), 2.0 * np.sin(a)], axis=1)

        found = ambiguity(voxels(tube(40000)), target_from_points(voxels(tube(40000))),
                          np.eye(4), AmbiguitySettings(half_turn=False))  # fmt: skip
        assert found.ambiguous and found.alias.translation >= 1.0, found.message()

    def test_a_pose_with_no_overlap_has_no_alias(self, hall):
        src, tgt, _, _ = hall
        far = np.eye(4)
        far[0, 3] = 500.0
        found = ambiguity(voxels(src), target_from_points(voxels(tgt)), far, AmbiguitySettings())
        assert found.ratio == 0.0 and found.alias is None and not found.ambiguous


class TestThePipeline:
    def test_an_answer_one_door_along_is_refused_with_a_reason(self, corridor):
        src, tgt, T, T_w_t = corridor
        alias = door_along(T, T_w_t)
        res = Registrar(local()).register(src, tgt, initial_guess=alias)
        re, te = transform_errors(res.transform, T)
        assert te > 2.0  # GICP stayed on the alias: it fits as well as the truth
        assert not res.success, res.message
        assert 'aliased' in res.message or 'degenerate' in res.message, res.message

    def test_a_half_turned_hall_is_refused_and_its_covariance_says_so(self, hall):
        src, tgt, T, T_w_t = hall
        reg = Registrar(local())
        res = reg.register(src, tgt, initial_guess=half_turn(T, T_w_t))
        re, _ = transform_errors(res.transform, T)
        assert re > 170.0
        assert not res.success and 'aliased' in res.message, res.message
        # the covariance holds the alias: yaw may be off by pi
        assert res.covariance[5, 5] > 1.0
        off = Registrar(local(ambiguity=False))
        res = off.register(src, tgt, initial_guess=half_turn(T, T_w_t))
        assert res.success, 'without the check the half turn passes: the test tests nothing'

    def test_the_unaliased_hall_passes(self, asymmetric_hall):
        src, tgt, T, _ = asymmetric_hall
        res = Registrar(local()).register(src, tgt, initial_guess=T)
        assert res.success, res.message
        re, te = transform_errors(res.transform, T)
        assert re < 1.0 and te < 0.2

    def test_a_guess_that_tells_the_aliases_apart_keeps_the_answer(self, corridor):
        """Tracking: the prediction is near the truth and the aliases are far from it. In the
        exactly repeating corridor the truth itself is aliased without one."""
        src, tgt, T, _ = corridor
        guess = T.copy()
        guess[:3, 3] += [0.3, -0.2, 0.0]
        res = Registrar(local()).register(src, tgt, initial_guess=guess)
        assert not res.success and 'aliased' in res.message, res.message
        cfg = local().replace('verify', ambiguity_guess_radius=1.0)
        res = Registrar(cfg).register(src, tgt, initial_guess=guess)
        assert res.success, res.message
        re, te = transform_errors(res.transform, T)
        assert re < 1.0 and te < 0.2

    def test_the_callers_radius_of_its_guess_is_the_prior(self, corridor):
        """The odometry says how far its prediction may be off (its recent errors): a
        hand-held sensor's prediction errs by more than the fixed radius, and none after a gap
        (the full check)."""
        src, tgt, T, _ = corridor
        guess = T.copy()
        guess[:3, 3] += [0.6, -0.3, 0.0]  # 0.67 m off: beyond a fixed 0.5 m radius
        cfg = local().replace('verify', ambiguity_guess_radius=0.5)
        reg = Registrar(cfg)
        res = reg.register(src, tgt, initial_guess=guess)
        re, te = transform_errors(res.transform, T)
        assert re < 1.0 and te < 0.2, 'GICP must reach the truth: the test tests nothing'
        assert not res.success and 'aliased' in res.message, res.message
        # within 0.8 m: aliases beyond 1.6 m of the guess (the doors, 3.5 m) are no contenders
        res = reg.register(src, tgt, initial_guess=guess, guess_radius=(5.0, 0.8))
        assert res.success, res.message
        near = T.copy()
        near[:3, 3] += [0.2, -0.2, 0.0]  # within the fixed radius, which a gap turns off
        assert reg.register(src, tgt, initial_guess=near).success
        res = reg.register(src, tgt, initial_guess=near, guess_radius=(0.0, 0.0))
        assert not res.success and 'aliased' in res.message, res.message

    def test_a_room_turned_upside_down_is_no_answer(self, asymmetric_hall):
        """The hall flipped about a horizontal axis fits its walls and pillars (found by the
        network and FPFH at 7-9 m in the benchmark, fitness 0.57): no sensor moves so between
        two scans."""
        src, tgt, T, _ = asymmetric_hall
        flip = np.diag([1.0, -1.0, -1.0, 1.0])  # a half turn about x
        res = Registrar(local()).register(src, tgt, initial_guess=T @ flip)
        assert not res.success and 'tilted' in res.message, res.message
        cfg = local().replace('verify', max_tilt_deg=180.0)
        assert 'tilted' not in Registrar(cfg).register(src, tgt, initial_guess=T @ flip).message

    def test_the_check_is_configurable(self):
        cfg = RelatoConfig.from_dict({'verify': {'ambiguity_ratio': 0.9, 'ambiguity': False}})
        assert cfg.verify.ambiguity_ratio == 0.9 and not cfg.verify.ambiguity
        with pytest.raises(ConfigError, match='ambiguity_ratio'):
            RelatoConfig.from_dict({'verify': {'ambiguity_ratio': 0.0}})
        with pytest.raises(ConfigError, match='ambiguity_range'):
            RelatoConfig.from_dict({'verify': {'ambiguity_range': 0.5}})


def test_a_wrong_pose_in_the_building_meets_its_truth():
    """A 32-beam pair 3 m apart in the simulated building (the benchmark's
    sim-building-os0-32 scans 199 and 204) at a pose 3.6 m off along the corridor, a local
    minimum that the network and the fallback both returned. The alias that refuses it must be
    the truth, not a chance half turn that scored just past the threshold: the walls that fit
    the truth are outliers at the wrong pose, so the plan view of the inliers alone misses it
    (it compared only poses farther off, at ratios 0.58-0.69 in the pipeline)."""
    from relato_lab.data.synth import SceneSimulator, sensor_model

    sensor = sensor_model('os0-32')
    sim = SceneSimulator(0, scene='building', frames=240, hz=2.0, sensor=sensor, rolling=False)
    src, tgt = voxels(sim.scan(204)[:, :3]), voxels(sim.scan(199)[:, :3])
    truth = np.linalg.inv(sim.poses[199]) @ sim.poses[204]
    target = target_from_points(tgt)
    start = truth.copy()
    start[0, 3] -= 3.0
    res = small_gicp.align(
        target.cloud, small_gicp.PointCloud(src), target.tree, start, 'PLANE_ICP',
        max_correspondence_distance=1.0,
    )  # fmt: skip
    wrong = np.asarray(res.T_target_source)
    assert transform_errors(wrong, truth)[1] > 2.0  # the local minimum, metres off
    found = ambiguity(src, target, wrong, AmbiguitySettings())
    re, te = transform_errors(found.alias.transform, truth)
    assert found.ambiguous and found.ratio > 1.5, found.message()
    assert re < 2.0 and te < 0.3, found.message()  # the alias is the truth
    inliers_only = ambiguity(src, target, wrong, AmbiguitySettings(all_walls=False))
    assert all(transform_errors(a.transform, truth)[1] > 1.0 for a in inliers_only.aliases)


@pytest.mark.data
def test_real_streets_are_unique(kitti00_seq):
    """KITTI 00 pairs at their reference and turned by 150 deg: alias ratios measured
    0.07-0.17 (docs/verification.md), far below the default 0.55."""
    from relato_lab.data.kitti import KittiSequence

    seq = KittiSequence(kitti00_seq)
    cfg = RelatoConfig().replace('pipeline', coarse='none', fallback='none', threads=1)
    reg = Registrar(cfg)
    for i, j, T, _f, _r in list(seq.reference_pairs())[::4]:
        R = rot_z(np.deg2rad(150.0))
        src = seq.scan(j)[:, :3].astype(np.float64) @ R[:3, :3].T
        res = reg.register(src, seq.scan(i), initial_guess=T @ R.T)
        assert res.success, res.message
        s, t = reg.prepare(src), reg.prepare(seq.scan(i))
        found = reg.verify.search_aliases(_hyp(res.transform), [], s, t)
        assert found is not None and found.ratio < 0.4, found.message()


def _hyp(T: np.ndarray):
    from relato_core.stages.hypotheses import Hypothesis

    return Hypothesis('refined', T, T)

"""Reliability of the pipeline and the odometry core on degenerate scenes and faulty streams.

Faults and degenerate scenes, below ROS: the registrar must say it is unsure
(``success=False``) rather than return a confident wrong pose, and the odometry must never
integrate a scan it does not trust (gaps, duplicate and out-of-order stamps, a silent sensor, a
reset, a tunnel in the middle of a drive). The pipeline runs with ``pipeline.coarse='none'``
(GICP from identity / the constant-velocity guess) and ``'fpfh'`` (a global stage), which need
no network weights.
"""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import NodeConfig, RelatoConfig, TrackingConfig
from relato_core.geometry.metrics import transform_errors
from relato_core.geometry.transforms import apply_transform, inverse_transform, rot_z
from relato_core.odometry import Status, TrackingOdometry
from relato_core.registrar import Registrar
from relato_lab.data.kitti import KittiSequence

# A pose error above these, reported with success=True, is a wrong pose published as good.
MAX_RE_DEG = 2.0
MAX_TE_M = 0.5
NS = 10**9 // 10  # 10 Hz


def local_config(**pipeline: object) -> RelatoConfig:
    """GICP only (no global stage): fast, no weights."""
    values = {'coarse': 'none', 'threads': 1, **pipeline}
    cfg = RelatoConfig().replace('pipeline', **values)
    return cfg.replace('preprocess', refine_voxel_size=0.8)


def fpfh_config() -> RelatoConfig:
    return local_config(coarse='fpfh').replace('fpfh', ransac_max_iterations=20000)


# --- degenerate scenes (numpy geometry, sensor at the origin, z up) --------------------------


def tunnel(rng: np.random.Generator, n: int = 20000, radius: float = 5.0) -> np.ndarray:
    """A straight featureless tube along x with a flat floor: x translation is unobservable.

    Returns:
        ``(n + n // 3, 3)`` points within 80 m along x (beyond the 60 m range crop).
    """
    x = rng.uniform(-80.0, 80.0, n)
    a = rng.uniform(np.deg2rad(-200.0), np.deg2rad(20.0), n)
    wall = np.stack([x, radius * np.cos(a), radius * np.sin(a)], axis=1)
    m = n // 3
    floor = np.stack(
        [rng.uniform(-80.0, 80.0, m), rng.uniform(-4.5, 4.5, m), np.full(m, -1.7)], axis=1
    )
    return np.concatenate([wall, floor]) + rng.normal(0.0, 0.02, (n + m, 3))


def empty_field(rng: np.random.Generator, n: int = 20000, radius: float = 50.0) -> np.ndarray:
    """Flat ground only (an empty car park): x, y and yaw are unobservable. ``(n, 3)``."""
    r = radius * np.sqrt(rng.uniform(0.01, 1.0, n))
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    return np.stack([r * np.cos(a), r * np.sin(a), -1.73 + rng.normal(0.0, 0.02, n)], axis=1)


def moved(scene, T_tgt_src: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(source, target): two independent samplings of ``scene``, the source seen from T."""
    target = scene(np.random.default_rng([seed, 0]))
    source = apply_transform(scene(np.random.default_rng([seed, 1])), inverse_transform(T_tgt_src))
    return source, target


def motion(x: float, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = rot_z(np.deg2rad(yaw_deg))
    T[:3, 3] = [x, y, 0.0]
    return T


def never_confidently_wrong(result, T_true: np.ndarray) -> None:
    re, te = transform_errors(result.transform, T_true)
    assert not (result.success and (re > MAX_RE_DEG or te > MAX_TE_M)), (
        f'success=True with a wrong pose: {re:.2f} deg, {te:.2f} m ({result.message})'
    )
    assert result.message


@pytest.mark.parametrize('seed', [0])
@pytest.mark.parametrize('T_true', [motion(1.0, 0.1, 3.0), motion(6.0, 0.0, 30.0)],
                         ids=['1m_3deg', '6m_30deg'])  # fmt: skip
def test_empty_field_is_reported_unsure(seed, T_true):
    result = Registrar(local_config()).register(*moved(empty_field, T_true, seed))
    assert not result.success
    assert 'degenerate' in result.message or 'fitness' in result.message
    never_confidently_wrong(result, T_true)


def test_empty_field_with_a_global_stage_is_reported_unsure():
    T_true = motion(2.0, 0.5, 20.0)
    result = Registrar(fpfh_config()).register(*moved(empty_field, T_true, 0))
    assert not result.success
    never_confidently_wrong(result, T_true)


@pytest.mark.parametrize('T_true', [motion(1.0, 0.2, 5.0), motion(1.5)], ids=['1m_5deg', '1.5m'])
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_tunnel_is_reported_unsure(seed, T_true):
    """Found here: with max_degeneracy 2e-3 (first version) a noisy tunnel (ratio ~2.4e-3)
    came back off by 0.4-1.5 m along the tube with success=True; now 1e-2."""
    result = Registrar(local_config()).register(*moved(tunnel, T_true, seed))
    assert not result.success and 'degenerate' in result.message, result.message
    never_confidently_wrong(result, T_true)


def test_tunnel_with_a_global_stage_is_reported_unsure():
    T_true = motion(1.0, 0.2, 5.0)
    result = Registrar(fpfh_config()).register(*moved(tunnel, T_true, 0))
    assert not result.success, result.message
    never_confidently_wrong(result, T_true)


@pytest.mark.data
def test_a_real_street_passes_the_same_checks(kitti):
    """The control: KITTI 00 pairs score a degeneracy ratio of ~0.1, 10x the threshold."""
    scans, ref = kitti
    for i in (0, 5):
        result = Registrar(local_config()).register(scans[i + 1], scans[i])
        assert result.success, result.message
        re, te = transform_errors(result.transform, ref[(i, i + 1)])
        assert re < 1.0 and te < 0.2


def test_structureless_noise_and_disjoint_scenes_are_rejected():
    rng = np.random.default_rng(7)
    blob_a, blob_b = rng.uniform(-20, 20, (3000, 3)), rng.uniform(-20, 20, (3000, 3))
    cfg = local_config()
    result = Registrar(cfg).register(blob_a, blob_b)
    assert not result.success, result.message
    field = empty_field(rng) + [200.0, 0.0, 0.0]  # no overlap with the tunnel at all
    result = Registrar(cfg).register(field, tunnel(rng))
    assert not result.success, result.message


@pytest.mark.parametrize(
    'points',
    [np.zeros((0, 3)), np.full((5000, 3), np.nan), np.ones((50, 3)), np.zeros((5000, 3))],
    ids=['empty', 'all_nan', 'too_few', 'all_zero'],
)
def test_unusable_clouds_fail_with_a_reason(points):
    rng = np.random.default_rng(3)
    result = Registrar(local_config()).register(points, empty_field(rng))
    assert not result.success and result.message


# --- scan-to-scan odometry on faulty streams (real KITTI scans) ---------------------------


@pytest.fixture(scope='module')
def kitti(kitti00_seq) -> tuple[list[np.ndarray], dict[tuple[int, int], np.ndarray]]:
    seq = KittiSequence(kitti00_seq)
    scans = [seq.scan(i)[::2, :3].astype(np.float64) for i in range(11)]
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    return scans, ref


def chain(ref: dict, i: int, j: int) -> np.ndarray:
    """T_i_j from the consecutive reference pairs."""
    T = np.eye(4)
    for k in range(i, j):
        T = T @ ref[(k, k + 1)]
    return T


def _scan_to_scan(registrar: Registrar, node_cfg: NodeConfig) -> TrackingOdometry:
    """The node's odometry with tracking off: every scan registered onto the previous one."""
    return TrackingOdometry(registrar, node_cfg, config=TrackingConfig(enabled=False))


def make_odometry(**node: object) -> TrackingOdometry:
    cfg = local_config()
    return _scan_to_scan(Registrar(cfg), cfg.replace('node', **node).node)


@pytest.mark.data
def test_odometry_rejects_duplicates_out_of_order_and_frame_changes(kitti):
    scans, ref = kitti
    odom = make_odometry()
    assert odom.process(scans[0], 10 * NS, 'velodyne').status is Status.FIRST
    assert odom.process(scans[1], 11 * NS, 'velodyne').status is Status.OK
    bad = [(scans[2], 11 * NS, 'velodyne'), (scans[2], 9 * NS, 'velodyne'),
           (scans[2], 12 * NS, 'other')]  # fmt: skip
    for points, stamp, frame in bad:
        update = odom.process(points, stamp, frame)
        assert update.status is Status.SKIPPED and not update.publishable, update.reason
    # a gap (frame 2 and the wrong-frame stamp never integrated): 3 is registered onto 1
    update = odom.process(scans[3], 13 * NS, 'velodyne')
    assert update.status is Status.OK, update.reason
    re, te = transform_errors(update.pose, chain(ref, 0, 3))
    assert re < 1.0 and te < 0.3


@pytest.mark.data
def test_odometry_after_a_silent_sensor_and_a_reset(kitti):
    scans, ref = kitti
    odom = make_odometry()
    for k in range(3):
        assert odom.process(scans[k], (10 + k) * NS, 'velodyne').publishable
    # silent for 3 s while the vehicle stood still: the constant-velocity guess (2.4 m ahead)
    # is wrong; whatever the answer, a wrong pose must not be integrated as OK
    update = odom.process(scans[3], 43 * NS, 'velodyne')
    if update.status is Status.OK:
        re, te = transform_errors(update.pose, chain(ref, 0, 3))
        assert re < MAX_RE_DEG and te < MAX_TE_M
    # and it recovers: the scan after that is registered, and right (measured: both scans ok,
    # 0.14 deg / 0.03 m off)
    update = odom.process(scans[4], 44 * NS, 'velodyne')
    assert update.status is Status.OK, update.reason
    re, te = transform_errors(update.pose, chain(ref, 0, 4))
    assert re < 1.0 and te < 0.3
    odom.reset()
    update = odom.process(scans[5], 50 * NS, 'velodyne')
    assert update.status is Status.FIRST and np.allclose(update.pose, np.eye(4))
    update = odom.process(scans[6], 51 * NS, 'velodyne')
    assert update.status is Status.OK
    re, te = transform_errors(update.pose, ref[(5, 6)])
    assert re < 1.0 and te < 0.2


@pytest.mark.data
@pytest.mark.parametrize('on_failure', ['skip', 'constant_velocity'])
def test_odometry_never_integrates_an_empty_field(kitti, on_failure):
    """A drive, then flat ground only (the sensor is blinded to a plane), then the drive again."""
    scans, ref = kitti
    odom = make_odometry(on_failure=on_failure, max_consecutive_failures=5)
    rng = np.random.default_rng(0)
    for k in range(3):
        assert odom.process(scans[k], (10 + k) * NS, 'velodyne').publishable
    pose_before = odom.pose
    for k in range(3):
        update = odom.process(empty_field(rng), (13 + k) * NS, 'velodyne')
        assert update.status is not Status.OK, 'a pose on an empty field was integrated'
        if on_failure == 'skip':
            assert not update.publishable
        else:
            assert update.status is Status.HELD
            assert np.all(np.diag(update.covariance) >= 10.0 * np.diag(ref_cov(odom)))
    assert np.allclose(odom.pose, pose_before)
    # the real scene comes back: registered onto the last trusted scan (frame 2)
    update = odom.process(scans[3], 16 * NS, 'velodyne')
    assert update.status is Status.OK, update.reason
    re, te = transform_errors(update.pose, chain(ref, 0, 3))
    assert re < 1.0 and te < 0.3


def ref_cov(odom: TrackingOdometry) -> np.ndarray:
    return odom._reference.covariance  # noqa: SLF001 - the trusted covariance, for comparison


@pytest.mark.data
def test_local_odometry_after_a_long_silence_never_publishes_a_wrong_ok_pose(kitti):
    """Found here (fixed in 1f6560b): the guess was extrapolated over the whole 3 s gap (~21 m),
    the reference re-anchored at it after 5 failures and the next poses published as ok."""
    scans, ref = kitti
    odom = make_odometry()
    for k in range(3):
        odom.process(scans[k], (10 + k) * NS, 'velodyne')
    for k in range(3, 10):  # 3 s of silence, then the scans of a vehicle that stopped
        update = odom.process(scans[k], (40 + k) * NS, 'velodyne')
        if update.status is Status.OK:
            re, te = transform_errors(update.pose, chain(ref, 0, k))
            assert re < MAX_RE_DEG and te < MAX_TE_M, f'scan {k}: ok but {te:.1f} m off'
        elif k >= 4:  # the first scan after the gap may be refused; from the next on it tracks
            raise AssertionError(f'scan {k}: not recovered ({update.status}: {update.reason})')


@pytest.fixture(scope='module')
def street():
    """Scans 6 and 7 of ``relato synth --seed 0 --trajectory drive-step`` (the street where
    the bug was found, before the simulator steered smoothly) and their relative pose."""
    from relato_lab.data.synth import SceneSimulator

    sim = SceneSimulator(seed=0, trajectory='drive-step', frames=12, hz=10.0)
    return sim.scan(7)[:, :3].astype(np.float64), sim.scan(6)[:, :3].astype(np.float64), (
        sim.relative(6, 7))  # fmt: skip


@pytest.mark.slow  # ~10 s: builds a simulated street
@pytest.mark.parametrize('offset', [12.0, -12.0])
def test_local_registration_from_a_far_guess_is_never_confidently_wrong(street, offset):
    """Was a bug: with pipeline.coarse=none, GICP from a guess 12 m off along a simulated
    street slid 7 m to a wrong minimum 4.1 m off (fitness 0.33 > min_fitness) and said
    success=True. A guess refinement moves beyond max_correction now needs confident_fitness.
    """
    source, target, T_true = street
    guess = T_true.copy()
    guess[0, 3] += offset
    cfg = RelatoConfig().replace('pipeline', coarse='none', threads=1)  # preprocess defaults
    registrar = Registrar(cfg)
    result = registrar.register(source, target, initial_guess=guess)
    never_confidently_wrong(result, T_true)
    re, te = transform_errors(result.transform, T_true)
    if te > MAX_TE_M:  # GICP slid to a wrong minimum (which one depends on float rounding)
        assert not result.success and 'unconfirmed' in result.message, result.message
    # a guess 8 m off that refinement brings home (fitness 0.69) is still trusted
    guess[0, 3] = T_true[0, 3] + 8.0
    result = registrar.register(source, target, initial_guess=guess)
    re, te = transform_errors(result.transform, T_true)
    assert result.success and re < 1.0 and te < 0.2, (re, te, result.message)

"""The registration pipeline on real KITTI scans: a large yaw recovered, bad inputs refused."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest
import torch

from relato_core.config import RelatoConfig
from relato_core.errors import DataError
from relato_core.geometry import rot_z, transform_errors
from relato_core.model.inference import default_weights_path
from relato_core.registrar import Registrar, RegistrationResult
from relato_lab.data.kitti import KittiSequence, load_cloud

FPFH = {'pipeline': {'coarse': 'fpfh'}, 'fpfh': {'ransac_max_iterations': 30_000}}


def _need_weights() -> None:
    path = default_weights_path(RelatoConfig().model.variant)
    if not path.is_file():
        pytest.skip(f'no shipped network weights at {path} yet')


@pytest.fixture(scope='module')
def seq(kitti00_seq):
    return KittiSequence(kitti00_seq)


@pytest.fixture(scope='module')
def refs(seq):
    return {(i, j): T for i, j, T, _f, _r in seq.reference_pairs()}


def _rotated(points: np.ndarray, yaw_deg: float) -> tuple[np.ndarray, np.ndarray]:
    R = rot_z(np.deg2rad(yaw_deg))
    out = points.copy()
    out[:, :3] = points[:, :3] @ R[:3, :3].T
    return out, R


def _check_result(res: RegistrationResult) -> None:
    assert res.transform.shape == (4, 4) and res.transform.dtype == np.float64
    assert res.covariance.shape == (6, 6)
    assert np.all(np.isfinite(res.covariance))
    assert np.allclose(res.covariance, res.covariance.T)
    assert set(res.timings) >= {'preprocess', 'network', 'refine', 'verify', 'total'}


@pytest.mark.data
@pytest.mark.parametrize('coarse', ['network', 'fpfh'])
def test_recovers_a_large_yaw_on_a_real_pair(coarse, seq, refs):
    if coarse == 'network':
        _need_weights()
        reg = Registrar()
    else:
        reg = Registrar(RelatoConfig.from_dict(FPFH))
    source, R = _rotated(seq.scan(5), 135.0)
    res = reg.register(source, seq.scan(0))
    _check_result(res)
    re, te = transform_errors(res.transform, refs[(0, 5)] @ np.linalg.inv(R))
    assert res.success, res.message
    assert res.message == 'ok'
    assert re < 0.5 and te < 0.15, (re, te)
    assert res.fitness > 0.5 and res.inlier_rmse < 0.25
    assert res.hypotheses and res.hypotheses[0][1] == pytest.approx(res.fitness)
    sigma = np.sqrt(np.diag(res.covariance))
    assert np.all(sigma > 0) and sigma[:3].max() < 0.1 and sigma[3:].max() < 0.01
    if coarse == 'network':
        assert res.network_transform is not None and res.coarse_transform is not None
    else:
        assert res.network_transform is None


@pytest.mark.data
def test_fallback_rescues_a_wrong_network(seq, refs):
    """An untrained network answers nonsense; the FPFH fallback must find the real pose.

    The untrained *paper* variant is used: an untrained yaw-invariant network with the robust
    consistency solve was measured to land within ~3 deg here, which is no wrong network.
    """
    cfg = RelatoConfig.from_dict({'model': {'variant': 'paper', 'weights': 'none'}})
    source, R = _rotated(seq.scan(5), -135.0)
    # The untrained weights come from torch's global RNG (built on first use): seeded here,
    # and the global stream restored, so the outcome depends on no test that ran before.
    with torch.random.fork_rng():
        torch.manual_seed(0)
        res = Registrar(cfg).register(source, seq.scan(0))
    _check_result(res)
    gt = refs[(0, 5)] @ np.linalg.inv(R)
    assert 'fallback' in res.timings
    re, te = transform_errors(res.transform, gt)
    assert res.success and re < 0.5 and te < 0.15, (res.message, re, te)
    net_re, _ = transform_errors(res.network_transform, gt)
    assert net_re > 5.0  # the network really was wrong


@pytest.mark.data
def test_initial_guess_alone_is_refined(seq, refs):
    cfg = RelatoConfig.from_dict({'pipeline': {'coarse': 'none'}})
    guess = refs[(0, 1)].copy()
    guess[:3, 3] += [1.0, -0.5, 0.0]
    res = Registrar(cfg).register(seq.scan(1), seq.scan(0), initial_guess=guess)
    re, te = transform_errors(res.transform, refs[(0, 1)])
    assert res.success and re < 0.3 and te < 0.1
    assert res.network_transform is None and res.coarse_transform is None


@pytest.mark.data
def test_a_close_start_skips_the_coarse_refinement_steps(seq, refs, monkeypatch):
    """``refine.fine_start_prescore``: a start that already overlaps the target is refined by
    the schedule's last (finest) step only; a poor start runs the whole coarse-to-fine schedule.
    Both end at the reference."""
    import relato_core.stages.refine as refine

    distances: list[float] = []
    align = refine.small_gicp.align

    def spy(*args, **kwargs):
        if args[4] == 'GICP':  # the refiner's (the alias check runs point-to-plane ICP)
            distances.append(kwargs['max_correspondence_distance'])
        return align(*args, **kwargs)

    monkeypatch.setattr(refine.small_gicp, 'align', spy)
    cfg = RelatoConfig.from_dict(
        {'pipeline': {'coarse': 'none'}, 'hypotheses': {'alternatives': False}}
    )
    reg = Registrar(cfg)
    truth = refs[(0, 1)]
    poor = truth.copy()
    poor[:3, 3] += [1.5, -1.0, 0.0]
    steps = {}
    for name, guess in (('close', truth), ('poor', poor)):
        distances.clear()
        res = reg.register(seq.scan(1), seq.scan(0), initial_guess=guess)
        re, te = transform_errors(res.transform, truth)
        assert res.success and re < 0.3 and te < 0.1, name
        steps[name] = list(distances)
    schedule = [*cfg.refine.schedule, cfg.refine.max_correspondence]
    assert steps == {'close': schedule[-1:], 'poor': schedule}


@pytest.mark.data
def test_too_few_points_is_refused(seq):
    res = Registrar(RelatoConfig.from_dict(FPFH)).register(seq.scan(0)[:10], seq.scan(1))
    _check_result(res)
    assert not res.success and res.message.startswith('too few points')
    assert np.array_equal(res.transform, np.eye(4))


def test_flat_plane_is_degenerate():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-30, 30, (8000, 2)), np.full(8000, -1.7)]
    cfg = RelatoConfig.from_dict({'pipeline': {'coarse': 'none'}})
    res = Registrar(cfg).register(plane + [0.4, 0.2, 0.0], plane)
    _check_result(res)
    assert not res.success and 'degenerate' in res.message


@pytest.mark.data
def test_unrelated_scans_are_refused(seq, raw22):
    _need_weights()
    other = load_cloud(raw22 / 'velodyne' / '0000000010.bin')
    res = Registrar().register(other, seq.scan(0))  # network, hypotheses and FPFH fallback
    _check_result(res)
    assert not res.success and 'low fitness' in res.message
    assert 'fallback' in res.timings


@pytest.mark.data
def test_random_cloud_is_refused(seq):
    """Noise is no scan: refused for its fitness (how fast is a benchmark's question, not this)."""
    rng = np.random.default_rng(1)
    noise = rng.uniform(-30.0, 30.0, (20000, 3))
    cfg = RelatoConfig.from_dict({'pipeline': {'coarse': 'none'}})
    res = Registrar(cfg).register(noise, seq.scan(0))
    assert not res.success and 'low fitness' in res.message


@pytest.mark.data
def test_two_threads_share_one_registrar(seq, refs):
    cfg = RelatoConfig.from_dict({'pipeline': {'coarse': 'none'}})
    reg = Registrar(cfg)
    results: list[RegistrationResult] = []

    def work() -> None:
        results.append(reg.register(seq.scan(1), seq.scan(0), initial_guess=refs[(0, 1)]))

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 2 and all(r.success for r in results)
    assert np.allclose(results[0].transform, results[1].transform, atol=1e-6)


@pytest.mark.data
def test_a_cold_pair_prepared_with_the_helper_process_gives_the_same_answer(seq, refs):
    _need_weights()
    par = Registrar()
    seq_reg = Registrar(RelatoConfig().replace('pipeline', parallel_prepare=False))
    scan0, scan1, scan2 = seq.scan(0), seq.scan(1), seq.scan(2)  # one array each (the cache key)
    try:
        assert par.start_helper(wait=True), 'the preparation process did not start'
        assert not seq_reg.start_helper(wait=True)  # parallel_prepare off: no process
        a = par.register(scan1, scan0)
        b = seq_reg.register(scan1, scan0)
        assert a.success and b.success
        # the same computation, but refined on two threads (another summation order)
        np.testing.assert_allclose(a.transform, b.transform, atol=1e-6)
        assert a.timings['helper_cpu'] > 0.0 and 'helper_cpu' not in b.timings  # it was used
        # a warm target (odometry: the previous source) is not prepared in the helper
        assert par.prepare.cached(scan0) and par.prepare.cached(scan1)
        c = par.register(scan2, scan1)
        assert 'helper_cpu' not in c.timings
        re, te = transform_errors(c.transform, refs[(1, 2)])
        assert c.success and re < 0.5 and te < 0.2
    finally:
        par.close()


class _Counted:
    """A refine or verify stage that counts its calls."""

    def __init__(self, stage) -> None:
        self.stage, self.calls = stage, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.stage(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.stage, name)


@pytest.mark.data
@pytest.mark.skipif(not hasattr(os, 'sched_setaffinity'), reason='needs sched_setaffinity')
def test_a_cold_pair_refines_on_one_thread_when_another_process_has_its_core(seq, monkeypatch):
    """Refine and verify of a helper-prepared pair run on ``cold_pair_threads`` only when the
    calling thread had its core while it prepared the target: here a CPU-bound process is put
    on that thread's core (by construction: the thread gets about half of it)."""
    import subprocess
    import sys

    import relato_core.prepare_helper as prepare_helper

    _need_weights()
    reg = Registrar()
    wide = tuple(_Counted(stage) for stage in reg._wide)
    reg._wide = wide
    scan0, scan1 = seq.scan(0), seq.scan(1)
    before = os.sched_getaffinity(0)
    try:
        assert reg.start_helper(wait=True), 'the preparation process did not start'
        monkeypatch.setattr(prepare_helper, '_QUIET_CPU_SHARE', 0.0)  # any share is quiet
        assert reg.register(scan1, scan0).success and wide[0].calls == 1
        monkeypatch.undo()
        core = min(before)
        os.sched_setaffinity(0, {core})  # this thread only; the helper keeps its cores
        burner = subprocess.Popen([sys.executable, '-c', 'while True: pass'])
        try:
            os.sched_setaffinity(burner.pid, {core})
            reg.clear_cache()
            reg.network().clear_cache()
            res = reg.register(scan1, scan0)
        finally:
            burner.kill()
            burner.wait()
        assert res.success and 'helper_cpu' in res.timings  # the helper prepared the source
        assert wide[0].calls == 1 and wide[1].calls == 1  # not again: the narrow stages ran
    finally:
        os.sched_setaffinity(0, before)
        reg.close()


def _near(T: np.ndarray, dx: float, yaw_deg: float) -> np.ndarray:
    """``T`` off by ``dx`` metres along x and ``yaw_deg`` about z (an imperfect prediction)."""
    out = T @ rot_z(np.deg2rad(yaw_deg))
    out[0, 3] += dx
    return out


@pytest.mark.data
def test_a_start_near_the_answer_saves_the_network_its_extra_passes(seq, refs):
    """``NetworkEstimator.estimate(..., start=)``: an 8 m pair from a prediction 0.6 m / 3 deg
    off is matched as a near pair in fewer passes (from no start: re-centred passes); a start
    that moves the source less than ``model.iterate_min_translation`` is not used."""
    _need_weights()
    est = Registrar().network()
    truth = refs[(5, 15)]  # 8.1 m
    src, tgt = est.prepare(seq.scan(15)), est.prepare(seq.scan(5))
    alone = est.estimate(src, tgt)
    seeded = est.estimate(src, tgt, start=_near(truth, 0.6, 3.0))
    # the seeded first pass lands within ~0.3 m; whether its coarse step is under
    # iterate_min_translation (1 m) here depends on the random subset of the voxel grid
    assert alone.passes >= 2 and seeded.passes < alone.passes
    assert seeded.timings['seeded'] == 1.0 and alone.timings['seeded'] == 0.0
    for out in (alone, seeded):
        re, te = transform_errors(out.refined, truth)
        assert re < 1.0 and te < 0.4
    small = np.eye(4)
    small[0, 3] = 0.5 * est.model_cfg.iterate_min_translation
    assert est.seed(small) is None and est.seed(None) is None
    assert est.estimate(src, tgt, start=small).timings['seeded'] == 0.0


@pytest.mark.data
def test_lazy_passes_stop_at_the_first_pass_when_its_answer_is_clearly_right(seq, refs):
    """``hypotheses.lazy_passes``: a 4 m pair whose first pass, refined, is clearly right costs
    one network pass; the network alone (``network_estimate``) still runs all of its passes;
    the pipeline's answer is the same either way."""
    _need_weights()
    truth = refs[(0, 5)]
    src, tgt = seq.scan(5), seq.scan(0)
    assert np.linalg.norm(truth[:3, 3]) > 3.0
    lazy = Registrar()
    eager = Registrar(RelatoConfig().replace('hypotheses', lazy_passes=False))
    first = lazy.register(src, tgt)
    full = eager.register(src, tgt)
    assert 'passes' not in first.timings and 'passes' not in full.timings
    for res in (first, full):
        re, te = transform_errors(res.transform, truth)
        assert res.success and re < 0.5 and te < 0.2
    re, te = transform_errors(first.transform, full.transform)
    assert re < 0.05 and te < 0.02
    net = lazy.network()
    one = net.estimate(net.prepare(src), net.prepare(tgt), passes=1)
    assert one.passes == 1 and one.unfinished  # the network wanted another pass here
    alone = lazy.network_estimate(src, tgt)
    assert alone is not None and alone.passes >= 2 and not alone.unfinished
    assert np.allclose(first.network_transform, one.refined, atol=1e-9)
    assert np.allclose(full.network_transform, alone.refined, atol=1e-9)


@pytest.mark.data
def test_lazy_passes_run_the_rest_when_the_first_answer_is_not_clearly_right(seq, refs):
    """A first-pass answer below ``verify.confident_fitness`` (here: nothing is clearly right)
    gets the network's remaining passes, refined and verified with it (``timings['passes']``)."""
    _need_weights()
    truth = refs[(5, 15)]  # 8.1 m: the first pass under-estimates it
    cfg = (
        RelatoConfig()
        .replace('verify', confident_fitness=1.0)
        .replace('pipeline', fallback='none')
    )
    reg = Registrar(cfg)
    res = reg.register(seq.scan(15), seq.scan(5))
    assert 'passes' in res.timings and 'fallback' not in res.timings
    re, te = transform_errors(res.transform, truth)
    assert re < 0.5 and te < 0.3
    alone = reg.network_estimate(seq.scan(15), seq.scan(5))
    assert alone is not None and alone.passes >= 2
    assert np.allclose(res.network_transform, alone.refined, atol=1e-9)
    assert (
        Registrar(RelatoConfig().replace('pipeline', coarse='fpfh')).network_estimate(
            seq.scan(15), seq.scan(5)
        )
        is None
    )


@pytest.mark.data
def test_a_seeded_pair_is_right_through_the_helper_and_here_and_without_seeding(seq, refs):
    """The initial guess is the network's first start (``hypotheses.seed_network``) in both
    paths: the source encoded at the guess in the helper process or here; and a seeded pair
    whose target is prepared but not encoded as it is (odometry: the last pair was seeded too)
    sends its source to the helper. With ``seed_network: false`` the guess is a hypothesis
    only."""
    _need_weights()
    truth = refs[(5, 15)]
    guess = _near(truth, 0.6, 3.0)
    par = Registrar()
    here = Registrar(RelatoConfig().replace('pipeline', parallel_prepare=False))
    unseeded = Registrar(RelatoConfig().replace('hypotheses', seed_network=False))
    scan5, scan10, scan15 = seq.scan(5), seq.scan(10), seq.scan(15)
    try:
        assert par.start_helper(wait=True), 'the preparation process did not start'
        results = [r.register(scan15, scan5, initial_guess=guess) for r in (par, here, unseeded)]
        for res in results:
            re, te = transform_errors(res.transform, truth)
            assert res.success and re < 0.3 and te < 0.1
        assert 'helper_cpu' in results[0].timings and 'helper_cpu' not in results[1].timings
        # scan15 is prepared here now, but its own encoding was never made (it was encoded
        # at the guess, in the helper): the next pair has work on both sides
        assert par.prepare.cached(scan15) and not par._target_ready(scan15, guess)
        assert par._target_ready(scan15, None)  # unseeded: encoded here, as before
        truth = np.linalg.inv(refs[(10, 15)])  # 4.2 m, source scan 10 onto scan 15
        nxt = par.register(scan10, scan15, initial_guess=_near(truth, 0.6, 3.0))
        assert 'helper_cpu' in nxt.timings
        re, te = transform_errors(nxt.transform, truth)
        assert nxt.success and re < 0.3 and te < 0.1
    finally:
        par.close()
        unseeded.close()


@pytest.mark.data
def test_a_guess_within_the_seeding_bounds_is_a_hypothesis_for_the_classical_stage(seq, refs):
    """``pipeline.coarse: fpfh`` has no network to seed: a guess that would seed it (3.6 m,
    3 deg) is one more hypothesis there (FpfhCoarse's own ``seed`` is RANSAC's, not a start)."""
    truth = refs[(0, 5)]
    reg = Registrar(RelatoConfig.from_dict(FPFH))
    assert reg._seed(_near(truth, 0.6, 3.0)) is None
    res = reg.register(seq.scan(5), seq.scan(0), initial_guess=_near(truth, 0.6, 3.0))
    re, te = transform_errors(res.transform, truth)
    assert res.success and re < 0.3 and te < 0.1


@pytest.mark.data
def test_two_threads_on_one_registrar_share_its_helper_without_mixing_their_pairs(seq, refs):
    _need_weights()
    reg = Registrar()
    pairs = [(seq.scan(1), seq.scan(0), (0, 1)), (seq.scan(2), seq.scan(1), (1, 2))]
    results: dict[int, list] = {0: [], 1: []}

    def work(k: int) -> None:
        source, target, _ = pairs[k]
        for _ in range(3):
            reg.clear_cache()
            results[k].append(reg.register(source.copy(), target.copy()))

    try:
        assert reg.start_helper(wait=True)
        threads = [threading.Thread(target=work, args=(k,)) for k in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for k, (_, _, ref) in enumerate(pairs):
            for res in results[k]:
                re, te = transform_errors(res.transform, refs[ref])
                assert res.success and re < 0.5 and te < 0.2, (k, re, te)
    finally:
        reg.close()


@pytest.mark.data
def test_a_helper_that_dies_costs_one_pair_its_parallelism_not_its_answer(seq):
    _need_weights()
    reg = Registrar()
    scan0, scan1 = seq.scan(0), seq.scan(1)
    try:
        assert reg.start_helper(wait=True)
        os.kill(reg.helper.process.pid, signal.SIGKILL)
        reg.helper.process._proc.wait()
        reg.clear_cache()
        res = reg.register(scan1, scan0)  # prepared here; the helper is started again
        assert res.success and 'helper_cpu' not in res.timings
        assert reg.start_helper(wait=True) and reg.helper.process.restarts == 1
        reg.clear_cache()
        assert 'helper_cpu' in reg.register(scan1, scan0).timings
    finally:
        reg.close()


def test_a_malformed_initial_guess_is_refused_clearly():
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-20, 20, (3000, 3))
    reg = Registrar(RelatoConfig.from_dict({'pipeline': {'coarse': 'none'}}))
    with pytest.raises(DataError, match=r'initial_guess must be a \(4, 4\) matrix'):
        reg.register(cloud, cloud, initial_guess=np.eye(3))
    assert not reg.helper.busy  # the refused call left nothing claimed
    assert reg.register(cloud, cloud, initial_guess=np.eye(4)).success


def test_stages_switch_off():
    rng = np.random.default_rng(2)
    cloud = rng.uniform(-20, 20, (3000, 3))
    cfg = RelatoConfig.from_dict(
        {
            'pipeline': {'coarse': 'none', 'refine': 'none'},
            'verify': {'enabled': False},
            'hypotheses': {'alternatives': False},
        }
    )
    res = Registrar(cfg).register(cloud, cloud)
    assert res.success and np.allclose(res.transform, np.eye(4))
    assert len(res.hypotheses) == 1

"""The ReLaTo network: shapes, invariances, gradients, overfitting, weights I/O."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from relato_core.config import PRESETS, RelatoConfig
from relato_core.errors import WeightsError
from relato_core.geometry import rot_z, transform_errors
from relato_core.model.inference import NetworkEstimator, load_network
from relato_core.model.network import ReLaTo, Structure
from relato_core.model.serialization import save_checkpoint
from relato_lab.losses import total_loss
from relato_lab.train_config import TRAINING_PRESETS, TrainingConfig

N = 256


def tiny(variant: str = 'yaw', **kw) -> RelatoConfig:
    """A tiny network's config (``model`` and ``architecture``; ``kw``: fields of either)."""
    base = dict(
        variant=variant,
        fps_points=[128, 64],
        middle_points=32,
        widths=[16, 16, 24],
        radii=[0.3, 0.6, 1.0],
        middle_radius=1.5,
        max_neighbours=8,
        top_k=32,
        denoise_neighbours=6,
        decoder_dim=16,
    )
    data = {'model': base, 'architecture': {}}
    if variant == 'paper':
        for section, values in PRESETS['paper'].items():
            data.setdefault(section, {}).update(values)
    base.update(kw)
    return RelatoConfig.from_dict(data)


def net_of(cfg: RelatoConfig) -> ReLaTo:
    return ReLaTo(cfg.architecture, cfg.model)


def training(variant: str = 'yaw', **kw) -> TrainingConfig:
    values = dict(TRAINING_PRESETS['paper']) if variant == 'paper' else {}
    return TrainingConfig.from_dict({**values, **kw})


def scene(n: int = N, seed: int = 0) -> np.ndarray:
    """A small street: ground, two facades and some poles, ``(n, 3)`` float32 metres."""
    rng = np.random.default_rng(seed)
    k = n // 4
    ground = np.c_[rng.uniform(-25, 25, (k, 2)), rng.normal(-1.7, 0.02, k)]
    left = np.c_[rng.uniform(-25, 25, k), np.full(k, 8.0), rng.uniform(-1.7, 4, k)]
    right = np.c_[rng.uniform(-25, 10, k), np.full(k, -6.0), rng.uniform(-1.7, 6, k)]
    m = n - 3 * k
    poles = np.c_[rng.choice([-12.0, 3.0, 15.0], m), rng.choice([-4.0, 5.0], m)]
    poles = np.c_[poles + rng.normal(0, 0.1, (m, 2)), rng.uniform(-1.7, 3, m)]
    return np.concatenate([ground, left, right, poles]).astype(np.float32)


def pair(yaw_deg: float = 30.0, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    tgt = scene(seed=seed)
    T = rot_z(math.radians(yaw_deg))
    T[:3, 3] = [1.0, 0.5, 0.0]
    # source = inv(T) applied to target, so that T_tgt_src = T
    Ti = np.linalg.inv(T)
    src = (tgt @ Ti[:3, :3].T + Ti[:3, 3]).astype(np.float32)
    src = src[np.random.default_rng(seed + 1).permutation(len(src))]
    return torch.from_numpy(src)[None], torch.from_numpy(tgt)[None], torch.from_numpy(T)[None]


@pytest.fixture(autouse=True)
def _threads(torch_threads: int):
    torch.set_num_threads(torch_threads)  # 1, or the --cpu-matrix leg's (test/conftest.py)
    torch.manual_seed(0)


class TestForward:
    @pytest.mark.parametrize('variant', ['yaw', 'paper'])
    @pytest.mark.parametrize('batch', [1, 2])
    def test_shapes_and_finite(self, variant: str, batch: int) -> None:
        cfg = tiny(variant)
        net = net_of(cfg).eval()
        src, tgt, _ = pair()
        src, tgt = src.expand(batch, -1, -1), tgt.expand(batch, -1, -1)
        out = net(src, tgt)
        assert out['coarse'].shape == (batch, 4, 4)
        assert out['refined'].shape == (batch, 4, 4)
        assert out['consensus'].shape == (batch, 64, 64)
        assert out['weights'].shape == (batch, 32)
        assert out['src_idx'].shape == out['tgt_idx'].shape == (batch, 32)
        assert out['relocated'].shape == (batch, 32, 3)
        assert out['candidates'].shape[0] == batch and out['candidates'].shape[2:] == (4, 4)
        for key in ('coarse', 'refined', 'consensus', 'weights', 'candidates'):
            assert torch.isfinite(out[key]).all(), key
        R = out['refined'][:, :3, :3].double()
        assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype), atol=1e-4)

    @pytest.mark.parametrize('variant', ['yaw', 'paper'])
    def test_permutation_invariance(self, variant: str) -> None:
        net = net_of(tiny(variant)).eval()
        src, tgt, _ = pair()
        g = torch.Generator().manual_seed(3)
        ps, pt = torch.randperm(N, generator=g), torch.randperm(N, generator=g)
        a = net(src, tgt)
        b = net(src[:, ps], tgt[:, pt])
        for key in ('coarse', 'refined'):
            assert torch.allclose(a[key], b[key], atol=1e-4), key
        assert torch.allclose(a['weights'], b['weights'], atol=1e-5)

    def test_identical_clouds_give_identity_and_diagonal_consensus(self) -> None:
        # Untrained features of nearby points are nearly parallel, so the consensus has ties
        # off the diagonal; a few training steps (on other clouds) make it peak on the
        # diagonal. Honest: this needs the training, it is not true of random weights. Only
        # the yaw variant (cosine similarity): with the paper's raw dot product, 25 steps
        # leave a few large-norm "hub" features winning every row.
        net, train = net_of(tiny('yaw')).train(), training(lr=3e-3)
        opt = torch.optim.Adam(net.parameters(), lr=train.lr)
        for step in range(25):
            src, tgt, T = pair(yaw_deg=20.0 * step, seed=10 + step % 3)
            loss, _ = total_loss(net(src, tgt), T, train)
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        src, _, _ = pair(seed=0)
        out = net(src, src.clone())
        C = out['consensus'][0]
        assert (C.argmax(dim=1) == torch.arange(C.shape[0])).float().mean() > 0.9
        assert (out['src_idx'] == out['tgt_idx']).float().mean() > 0.9
        eye = torch.eye(4).expand(1, 4, 4).double()
        re, te = transform_errors(out['coarse'].double(), eye)
        assert float(re) < 0.5 and float(te) < 0.2
        re, te = transform_errors(out['refined'].double(), eye)
        assert float(re) < 3.0 and float(te) < 1.0  # denoising moves points within P-NN

    @pytest.mark.parametrize('variant', ['yaw', 'paper'])
    def test_structure_reused_under_rigid_motion(self, variant: str) -> None:
        # Training computes FPS/neighbourhoods once per cached cloud and reuses them under
        # every rigid augmentation: the result must equal a fresh pass.
        net = net_of(tiny(variant)).eval()
        src, tgt, _ = pair()
        parts = net.structure(torch.cat([src, tgt])).split()
        A = torch.from_numpy(rot_z(0.7)[:3, :3] @ rot_z(0.0)[:3, :3]).float()
        A = A @ torch.tensor([[1, 0, 0], [0, 0.99939, -0.0349], [0, 0.0349, 0.99939]])
        moved = src @ A.T + torch.tensor([0.3, -0.2, 0.05])
        fresh = net(moved, tgt)
        reused = net(moved, tgt, structure=Structure.cat(parts))
        for key in ('coarse', 'refined'):
            assert torch.allclose(fresh[key], reused[key], atol=1e-4), key


class TestStructure:
    """One cloud on the CPU takes the encoder's numpy path (one KD-tree per level, re-used by
    the decoder); a batch the tensor path. They must agree exactly: the weights were trained
    on the batched one."""

    @pytest.mark.parametrize('variant', ['yaw', 'paper'])
    @pytest.mark.parametrize('n', [N, 40, 9])
    def test_one_cloud_path_equals_the_batched_one(self, variant: str, n: int) -> None:
        net = net_of(tiny(variant)).eval()
        pts = scene(n, seed=4)
        pts[1::7] = pts[::7][: len(pts[1::7])]  # exact duplicates, as padded clouds have
        one = net.structure(torch.from_numpy(pts)[None])
        both = net.structure(torch.from_numpy(np.stack([pts, pts])))  # the batched path
        assert torch.equal(one.perm, both.perm[:1])
        for (i, m), (j, k) in zip(one.hoods, both.hoods, strict=True):
            assert torch.equal(i, j[:1]) and torch.equal(m, k[:1])
        for a, b in zip(one.sels, both.sels, strict=True):
            assert torch.equal(a, b[:1])
        for (i, w), (j, v) in zip(one.interp, both.interp, strict=True):
            assert torch.equal(i, j[:1]) and torch.equal(w, v[:1])


class TestYawInvariance:
    def test_features_unchanged_under_z_rotation(self) -> None:
        """A quarter turn ((x, y) -> (-y, x)) is exact in float32: every distance is the same
        number, so FPS picks the same points bit for bit and the features must agree."""
        net = net_of(tiny('yaw')).eval()
        src, _, _ = pair()
        quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        with torch.no_grad():
            scale = 30.0
            a_levels, a_dec = net.embed(src / scale)
            b_levels, b_dec = net.embed((src @ quarter.T) / scale)
        for la, lb in zip(a_levels, b_levels, strict=True):
            assert torch.equal(la.idx, lb.idx)
            assert torch.allclose(la.feats, lb.feats, atol=1e-4)
        assert torch.allclose(a_dec, b_dec, atol=1e-4)

    def test_features_unchanged_under_any_yaw_on_the_same_sampling(self) -> None:
        """Any other yaw rounds the coordinates, so FPS may break a near-tie differently (it
        depends on the CPU's kernels); on the same sampling (the structure of the unrotated
        cloud, valid under a rigid motion) the features must agree."""
        net = net_of(tiny('yaw')).eval()
        src, _, _ = pair()
        R = torch.from_numpy(rot_z(1.234)[:3, :3]).float()
        with torch.no_grad():
            a = net.encode(src)
            b = net.encode(src @ R.T, structure=net.structure(src))
        # float32 features of unit scale: 1e-4 is ~1000 ulps
        assert torch.allclose(a.dec, b.dec, atol=1e-4)
        for la, lb in zip(a.levels, b.levels, strict=True):
            assert torch.allclose(la.feats, lb.feats, atol=1e-4)

    def test_output_follows_the_rotation(self) -> None:
        net = net_of(tiny('yaw')).eval()
        src, tgt, _ = pair()
        A = rot_z(2.5)
        a = net(src, tgt)
        b = net(src @ torch.from_numpy(A[:3, :3]).float().T, tgt)
        expected = a['refined'].double() @ torch.from_numpy(np.linalg.inv(A))[None]
        re, te = transform_errors(b['refined'].double(), expected)
        assert float(re) < 1e-2 and float(te) < 1e-3


class TestTraining:
    def test_gradients_reach_the_encoder_through_the_top_k_weights(self) -> None:
        # Pose loss on the coarse estimate only: the selected points are fixed coordinates, so
        # the only path from the encoder to the loss is the consensus weights.
        net, train = net_of(tiny('paper')).train(), training('paper', loss_lambda=1.0)
        src, tgt, T = pair()
        out = net(src, tgt)
        assert not out['src_selected'].requires_grad
        assert out['weights'].requires_grad
        loss, _ = total_loss(out, T, train)
        loss.backward()
        grad = net.encoder.stem[0].weight.grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
        dgrad = net.denoiser.mlp[0].weight.grad
        assert dgrad is None or dgrad.abs().sum() == 0  # lambda = 1: refinement not in the loss

    def test_tiny_model_overfits_one_pair(self) -> None:
        # "Loss" here is the paper's pose loss; the total (with our correspondence terms) is
        # checked to fall too, by 5x: its cross-entropy keeps a floor over similar neighbours.
        net, train = net_of(tiny('yaw')).train(), training(lr=5e-3)
        opt = torch.optim.Adam(net.parameters(), lr=train.lr, betas=tuple(train.adam_betas))
        src, tgt, T = pair(yaw_deg=100.0)
        lam = train.loss_lambda
        pose, total = [], []
        while len(pose) < 200:  # bounded by steps (about 10 s on one free core), never by time
            loss, terms = total_loss(net(src, tgt), T, train)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total.append(terms['loss'])
            pose.append(
                lam * (terms['rot_coarse'] + terms['trans_coarse'])
                + (1 - lam) * (terms['rot_refined'] + terms['trans_refined'])
            )
            if len(pose) > 20 and max(pose[-3:]) < pose[0] / 10 and min(total) < total[0] / 5:
                break
        assert max(pose[-3:]) < pose[0] / 10, (pose[0], pose[-3:], len(pose))
        assert min(total) < total[0] / 5, (total[0], min(total))


class TestWeights:
    def test_save_load_round_trip(self, tmp_path) -> None:
        cfg = tiny('yaw')
        net = net_of(cfg).eval()
        path = save_checkpoint(tmp_path / 'w.pt', net, cfg.model, RelatoConfig().preprocess, 7)
        loaded, arch = load_network(dataclasses.replace(cfg.model, weights=str(path)))
        assert arch == cfg.architecture == loaded.architecture
        src, tgt, _ = pair()
        a, b = net(src, tgt), loaded(src, tgt)
        assert torch.equal(a['refined'], b['refined'])

    def test_estimator_numpy_in_numpy_out(self, tmp_path) -> None:
        cfg = tiny('yaw')
        pre = {'num_random': 600, 'num_points': 256, 'voxel_size': 0.2}
        trained_pre = RelatoConfig.from_dict({'preprocess': pre}).preprocess
        path = save_checkpoint(tmp_path / 'w.pt', net_of(cfg), cfg.model, trained_pre)
        full = RelatoConfig.from_dict(
            {'model': {**dataclasses.asdict(cfg.model), 'weights': str(path)}, 'preprocess': pre}
        )
        est = NetworkEstimator(full)
        src, tgt, _ = pair()
        out = est.estimate(src[0].numpy(), tgt[0].numpy())
        assert out.coarse.shape == out.refined.shape == (4, 4)
        assert out.refined.dtype == np.float64 and np.isfinite(out.refined).all()
        assert all(c.shape == (4, 4) for c in out.candidates)
        assert {'preprocess', 'network', 'encode', 'match', 'total'} <= set(out.timings)
        assert out.timings['cached'] == 0.0
        again = est.estimate(out.source, out.target)  # prepared clouds pass through
        np.testing.assert_allclose(again.refined, out.refined, atol=1e-6)
        assert again.timings['cached'] == 2.0  # both encodings reused

    def test_encode_once_equals_the_siamese_pass(self) -> None:
        """In odometry a scan is encoded once; matching cached encodings changes nothing."""
        for variant in ('yaw', 'paper'):
            net = net_of(tiny(variant)).eval()
            src, tgt, _ = pair()
            with torch.inference_mode():
                whole = net(src, tgt)
                split = net.match(net.encode(src), net.encode(tgt))
            for key, value in whole.items():
                torch.testing.assert_close(split[key], value, msg=key)

    def test_estimator_cache_follows_the_odometry_chain(self, tmp_path) -> None:
        cfg = tiny('yaw')
        pre = {'num_random': 600, 'num_points': 256, 'voxel_size': 0.2}
        trained_pre = RelatoConfig.from_dict({'preprocess': pre}).preprocess
        path = save_checkpoint(tmp_path / 'w.pt', net_of(cfg), cfg.model, trained_pre)
        full = RelatoConfig.from_dict(
            {'model': {**dataclasses.asdict(cfg.model), 'weights': str(path)}, 'preprocess': pre}
        )
        est = NetworkEstimator(full, cache_size=2)
        clouds = [est.prepare(scene(seed=s)) for s in range(3)]
        first = est.estimate(clouds[1], clouds[0])
        second = est.estimate(clouds[2], clouds[1])  # scan 1 was the source: now the target
        assert first.timings['cached'] == 0.0 and second.timings['cached'] == 1.0
        est.clear_cache()
        cold = est.estimate(clouds[2], clouds[1])
        assert cold.timings['cached'] == 0.0
        np.testing.assert_allclose(cold.refined, second.refined, atol=1e-6)

    def test_iterations_re_run_on_the_moved_source_and_compose(self, tmp_path) -> None:
        cfg = tiny('yaw')
        pre = {'num_random': 600, 'num_points': 256, 'voxel_size': 0.2}
        trained_pre = RelatoConfig.from_dict({'preprocess': pre}).preprocess
        path = save_checkpoint(tmp_path / 'w.pt', net_of(cfg), cfg.model, trained_pre)

        def estimator(**model) -> NetworkEstimator:
            full = {**dataclasses.asdict(cfg.model), 'weights': str(path), **model}
            return NetworkEstimator(RelatoConfig.from_dict({'model': full, 'preprocess': pre}))

        src, tgt, _ = pair()
        one = estimator(iterations=1).estimate(src[0].numpy(), tgt[0].numpy())
        three = estimator(iterations=3, iterate_min_translation=0.0)
        out = three.estimate(one.source, one.target)
        assert one.passes == 1 and out.passes == 3
        # by hand: pass 2 runs on the source moved by pass 1's coarse estimate, and so on
        moved = one.coarse
        for _ in range(2):
            pts = (one.source.net_points @ moved[:3, :3].T + moved[:3, 3]).astype(np.float32)
            with torch.inference_mode():
                res = three.net(
                    torch.from_numpy(pts)[None], torch.from_numpy(one.target.net_points)[None]
                )
            last = res['refined'][0].double().numpy() @ moved
            moved = res['coarse'][0].double().numpy() @ moved
        np.testing.assert_allclose(out.coarse, moved, atol=1e-5)
        np.testing.assert_allclose(out.refined, last, atol=1e-5)
        # a pass that moved the source less than the threshold ends the iteration
        lazy = estimator(iterations=3, iterate_min_translation=1e6).estimate(
            one.source, one.target
        )
        assert lazy.passes == 1
        np.testing.assert_allclose(lazy.refined, one.refined, atol=1e-6)

    def test_missing_weights(self, tmp_path) -> None:
        cfg = dataclasses.replace(tiny('yaw').model, weights=str(tmp_path / 'none.pt'))
        with pytest.raises(WeightsError, match='no weights'):
            load_network(cfg)

    def test_variant_mismatch(self, tmp_path) -> None:
        cfg = tiny('yaw')
        path = save_checkpoint(
            tmp_path / 'w.pt', net_of(cfg), cfg.model, RelatoConfig().preprocess
        )
        with pytest.raises(WeightsError, match="holds a 'yaw' network"):
            load_network(dataclasses.replace(tiny('paper').model, weights=str(path)))

    def test_preprocess_other_than_the_checkpoints_is_refused(self, tmp_path) -> None:
        cfg = tiny('yaw')
        path = save_checkpoint(
            tmp_path / 'w.pt', net_of(cfg), cfg.model, RelatoConfig().preprocess
        )
        full = RelatoConfig.from_dict(
            {
                'model': {**dataclasses.asdict(cfg.model), 'weights': str(path)},
                'preprocess': {'num_points': 512},
            }
        )
        with pytest.raises(WeightsError, match=r'preprocess.num_points = 512 \(trained with 1024'):
            NetworkEstimator(full)

    def test_not_a_checkpoint(self, tmp_path) -> None:
        bad = tmp_path / 'bad.pt'
        torch.save({'hello': 1}, bad)
        with pytest.raises(WeightsError, match='not a relato checkpoint'):
            load_network(dataclasses.replace(tiny('yaw').model, weights=str(bad)))

    def test_state_dict_mismatch(self, tmp_path) -> None:
        cfg = tiny('yaw')
        path = save_checkpoint(
            tmp_path / 'w.pt', net_of(cfg), cfg.model, RelatoConfig().preprocess
        )
        data = torch.load(path, weights_only=False)
        data['state_dict'].pop(next(iter(data['state_dict'])))
        torch.save(data, path)
        with pytest.raises(WeightsError, match='does not fit'):
            load_network(dataclasses.replace(cfg.model, weights=str(path)))

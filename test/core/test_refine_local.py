"""``model.refinement: 'local'``: target-side re-matching after the coarse alignment.

And ``relato train --freeze-encoder``: the encoder (hence the coarse estimate) stays as loaded
while the decoder and the refinement head train.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from relato_core.config import PRESETS, ModelConfig, RelatoConfig
from relato_core.geometry import rot_z, transform_errors
from relato_core.model.inference import load_network
from relato_core.model.refinement import Denoiser, LocalRematcher
from relato_core.model.serialization import load_checkpoint, save_checkpoint
from relato_lab.losses import rematch_loss, total_loss

sys.path.insert(0, str(Path(__file__).parent))
from test_model import net_of, pair, tiny, training  # noqa: E402
from test_train_ddp import TINY, _toy_cache  # noqa: E402


@pytest.fixture(autouse=True)
def _threads(torch_threads: int):
    torch.set_num_threads(torch_threads)  # 1, or the --cpu-matrix leg's (test/conftest.py)
    torch.manual_seed(0)


@pytest.mark.parametrize('source', ['selected', 'dense'])
def test_shapes_and_coarse_untouched(source: str) -> None:
    """Same encoder weights: the coarse estimate is the paper head's; the outputs have shapes."""
    paper = net_of(tiny()).eval()
    local = net_of(tiny(refinement='local', refine_source=source, refine_neighbours=5)).eval()
    state = {k: v for k, v in paper.state_dict().items() if not k.startswith('denoiser.')}
    missing = local.load_state_dict(state, strict=False).missing_keys
    assert missing and all(k.startswith('rematcher.') for k in missing)
    assert not hasattr(local, 'denoiser') and not hasattr(paper, 'rematcher')
    src, tgt, _ = pair(30.0)
    with torch.no_grad():
        a, b = paper(src, tgt), local(src, tgt)
    assert torch.equal(a['coarse'], b['coarse'])
    assert not torch.allclose(a['refined'], b['refined'])
    S = 32 if source == 'selected' else src.shape[1]
    assert b['rematch_points'].shape == (1, S, 3)
    assert b['rematch_src'].shape == (1, S, 3)
    assert b['rematch_weights'].shape == (1, S)
    assert b['theta'].shape == (1, S, 5)
    assert torch.allclose(b['theta'].sum(-1), torch.ones(1, S))
    assert torch.isfinite(b['refined']).all()


def test_perfect_coarse_and_exact_correspondences_give_the_transform() -> None:
    """Target points = the source moved by T, coarse = T: a head that picks the neighbour at
    zero offset re-matches every point exactly, so the weighted solve returns T."""
    torch.manual_seed(1)
    head = LocalRematcher(dim=4, neighbours=6, metres_per_unit=1.0, bearing_frame=True)
    with torch.no_grad():  # score = -20 * distance (the last input), confidence logit 0
        for layer in head.mlp:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
                layer.bias.zero_()
        head.mlp[0].weight[0, -1] = 1.0  # hidden 0 = distance (>= 0, passes the ReLU)
        head.mlp[2].weight[0, 0] = 1.0
        head.mlp[4].weight[0, 0] = -20.0
    rng = np.random.default_rng(0)
    src = torch.from_numpy(rng.uniform(-20, 20, (1, 200, 3))).float()
    T = torch.from_numpy(rot_z(math.radians(70.0))).float()[None]
    T[0, :3, 3] = torch.tensor([3.0, -1.0, 0.2])
    tgt = src @ T[0, :3, :3].T + T[0, :3, 3]
    tgt = tgt[:, torch.from_numpy(rng.permutation(200))]
    feats = torch.from_numpy(rng.normal(size=(1, 200, 4))).float()
    y_star, conf, theta, idx = head(src[:, :50], feats[:, :50], T, tgt, feats)
    goal = src[:, :50] @ T[0, :3, :3].T + T[0, :3, 3]
    assert torch.allclose(y_star, goal, atol=1e-3)
    assert torch.allclose(conf, torch.full_like(conf, 0.5))
    from relato_core.model.pooling import solve

    est = solve(src[:, :50], y_star, conf)
    re, te = transform_errors(est.detach().double(), T.double())
    assert float(re[0]) < 0.01 and float(te[0]) < 0.01
    # a coarse estimate 0.4 m off still finds the same points (they are the nearest)
    off = T.clone()
    off[0, 0, 3] += 0.4
    y2, *_ = head(src[:, :50], feats[:, :50], off, tgt, feats)
    assert torch.allclose(y2, goal, atol=1e-2)


def test_bearing_frame_offsets_are_invariant_to_yaw_about_the_sensor() -> None:
    """Rotating both clouds about z leaves scores and confidence unchanged (yaw variant)."""
    head = LocalRematcher(dim=4, neighbours=6, metres_per_unit=30.0, bearing_frame=True)
    rng = np.random.default_rng(2)
    src = torch.from_numpy(rng.uniform(-1, 1, (1, 40, 3))).float()
    tgt = torch.from_numpy(rng.uniform(-1, 1, (1, 300, 3))).float()
    fs = torch.from_numpy(rng.normal(size=(1, 40, 4))).float()
    ft = torch.from_numpy(rng.normal(size=(1, 300, 4))).float()
    T = torch.eye(4)[None]
    R = torch.from_numpy(rot_z(1.1)).float()[:3, :3]
    with torch.no_grad():
        y1, c1, t1, _ = head(src, fs, T, tgt, ft)
        y2, c2, t2, _ = head(src @ R.T, fs, T, tgt @ R.T, ft)
    assert torch.allclose(t1, t2, atol=1e-5) and torch.allclose(c1, c2, atol=1e-5)
    assert torch.allclose(y1 @ R.T, y2, atol=1e-5)


def test_rematch_loss_is_zero_at_the_truth_and_masks_unseen_points() -> None:
    src = torch.tensor([[[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]])
    T = torch.eye(4)[None]
    T[0, 0, 3] = 1.0
    tgt_points = torch.tensor([[[1.0, 0.0, 0.0], [1.0, 0.5, 0.0]]])  # nothing near (6, 0, 0)
    exact = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    assert float(rematch_loss(exact, src, tgt_points, T, 1.0)) == pytest.approx(0.0)
    off = torch.tensor([[[1.0, 0.3, 0.0], [0.0, 0.0, 0.0]]])
    assert float(rematch_loss(off, src, tgt_points, T, 1.0)) == pytest.approx(0.3)


def test_total_loss_uses_the_rematch_term_and_trains_the_head() -> None:
    net = net_of(tiny(refinement='local')).train()
    src, tgt, T = pair(20.0)
    out = net(src, tgt)
    loss, terms = total_loss(out, T, training())
    assert 'denoise' in terms and math.isfinite(terms['denoise'])
    loss.backward()
    assert net.rematcher.mlp[0].weight.grad.abs().sum() > 0


def test_checkpoint_without_the_field_loads_as_the_paper_denoiser(tmp_path: Path) -> None:
    """Weights saved before the field existed: ``refinement`` missing -> the paper's head,
    with the same refined estimate as before."""
    cfg = tiny()
    net = net_of(cfg).eval()
    path = save_checkpoint(tmp_path / 'old.pt', net, cfg.model, cfg.preprocess)
    data = load_checkpoint(path)  # as written then: one flat model config, no such fields
    flat = {**data['model_config'], **data.pop('architecture_config')}
    for key in ('refinement', 'refine_neighbours', 'refine_source'):
        del flat[key]
    data['model_config'] = flat
    torch.save(data, path)
    loaded, arch = load_network(dataclasses.replace(cfg.model, weights=str(path)))
    assert arch.refinement == 'paper'
    assert isinstance(loaded.denoiser, Denoiser)
    src, tgt, _ = pair(10.0)
    with torch.no_grad():
        assert torch.allclose(loaded(src, tgt)['refined'], net(src, tgt)['refined'])


def test_shipped_yaw_weights_load() -> None:
    net, arch = load_network(ModelConfig(variant='yaw'))
    assert arch.refinement in ('paper', 'local')
    assert hasattr(net, 'rematcher' if arch.refinement == 'local' else 'denoiser')


def test_paper_preset_keeps_the_paper_denoiser() -> None:
    assert PRESETS['paper']['architecture']['refinement'] == 'paper'
    assert isinstance(net_of(tiny('paper')).denoiser, Denoiser)


def test_freeze_encoder_trains_decoder_and_head_only(tmp_path: Path) -> None:
    from relato_lab.train import Trainer, configure

    data = tmp_path / 'toy.npz'
    _toy_cache(data)
    shape = {k: v for k, v in TINY.items() if k not in ('lr', 'adam_eps', 'top_k')}
    cfg = RelatoConfig.from_dict({'architecture': shape, 'model': {'top_k': TINY['top_k']}})
    init = save_checkpoint(
        tmp_path / 'init.pt', net_of(cfg), cfg.model, cfg.preprocess
    )  # a 'paper'-head checkpoint; training adds the local head
    parser = argparse.ArgumentParser()
    configure(parser)
    args = parser.parse_args(
        ['--data', str(data), '--val-data', str(data), '--init', str(init),
         '--refinement', 'local', '--freeze-encoder', '--iters', '2', '--batch', '2',
         '--threads', '1', '--device', 'cpu', '--no-progress', '--out', str(tmp_path / 'run')]
    )  # fmt: skip
    trainer = Trainer(args)
    before = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    for _ in range(2):
        trainer.step()
    after = trainer.net.state_dict()
    enc = [k for k in before if k.startswith('encoder.')]
    rest = [k for k in before if k.startswith(('decoder.', 'rematcher.'))]
    assert enc and rest
    assert all(torch.equal(before[k], after[k]) for k in enc)
    assert any(not torch.equal(before[k], after[k]) for k in rest if k.startswith('decoder.'))
    assert any(not torch.equal(before[k], after[k]) for k in rest if k.startswith('rematcher.'))
    assert trainer.arch.refinement == 'local'


def test_freeze_encoder_needs_weights(tmp_path: Path) -> None:
    from relato_core.errors import ConfigError
    from relato_lab.train import Trainer, configure

    data = tmp_path / 'toy.npz'
    _toy_cache(data)
    parser = argparse.ArgumentParser()
    configure(parser)
    args = parser.parse_args(
        ['--data', str(data), '--val-data', str(data), '--freeze-encoder', '--iters', '1',
         '--out', str(tmp_path / 'run')]
    )  # fmt: skip
    with pytest.raises(ConfigError, match='freeze-encoder'):
        Trainer(args)

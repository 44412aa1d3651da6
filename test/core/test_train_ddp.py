"""``relato train`` under ``torchrun``: 2 CPU processes (gloo) train like one at the same batch.

A tiny network on a toy pair cache trains 3 steps of a global batch of 4 pairs, once in one
process and once as 2 DDP ranks of 2 pairs each. Both runs must log the same losses and end
with the same parameters (the ranks draw the same seeded pair stream, take their halves, and
DDP averages their gradients); training must have moved the parameters far more than the two
runs differ. The model config uses ``adam_eps = 1e-6``: a few biases in front of softmaxes have
an exactly zero gradient, and with the paper's ``1e-9`` Adam blows the float rounding noise of
those zeros up into full-size steps that differ between any two summation orders.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from relato_core.geometry import rot_z
from relato_core.model.network import ReLaTo
from relato_core.model.serialization import configs_of, load_checkpoint
from relato_lab.data.pairs import PairCache

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).parent))
from test_model import scene  # noqa: E402

TINY = dict(
    fps_points=[128, 64],
    middle_points=32,
    widths=[16, 16, 24],
    radii=[0.3, 0.6, 1.0],
    middle_radius=1.5,
    max_neighbours=8,
    top_k=32,
    denoise_neighbours=6,
    decoder_dim=16,
    lr=1e-3,
    adam_eps=1e-6,
)


def _toy_cache(path: Path) -> None:
    """4 noisy views of one small street, 5 pairs between them."""
    base = scene(256, seed=0)
    rng = np.random.default_rng(0)
    poses, clouds = [], []
    for f in range(4):
        P = rot_z(0.1 * f)
        P[:3, 3] = [1.0 * f, 0.2 * f, 0.0]
        Pi = np.linalg.inv(P)
        noise = rng.normal(0.0, 0.02, base.shape)
        clouds.append((base @ Pi[:3, :3].T + Pi[:3, 3] + noise).astype(np.float32)[None])
        poses.append(P)
    pairs = [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3)]
    T = np.stack([np.linalg.inv(poses[a]) @ poses[b] for a, b in pairs])
    PairCache(np.stack(clouds), np.array(pairs), T, [f'toy:{f}' for f in range(4)]).save(path)


def _train(prefix: list[str], out: Path, data: Path, config: Path) -> None:
    cmd = prefix + [
        '-m', 'relato_lab', 'train',
        '--data', str(data), '--val-data', str(data), '--config', str(config),
        '--iters', '3', '--batch', '4', '--threads', '1', '--device', 'cpu',
        '--no-progress', '--val-every', '1000', '--out', str(out),
        '--trajectories', str(data.parent),  # a Path argument, recorded in config.yaml
    ]  # fmt: skip
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'CUDA_VISIBLE_DEVICES': ''}
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]


def _losses(run: Path) -> np.ndarray:
    rows = list(csv.DictReader((run / 'log.csv').open()))
    return np.array([float(r['loss']) for r in rows])


def test_two_processes_train_like_one(tmp_path: Path) -> None:
    pytest.importorskip('torch.distributed.run')
    if not torch.distributed.is_gloo_available():
        pytest.skip('this torch build has no gloo backend')
    data, config = tmp_path / 'cache.npz', tmp_path / 'tiny.yaml'
    _toy_cache(data)
    config.write_text(yaml.safe_dump({'model': TINY}))
    one, two = tmp_path / 'one', tmp_path / 'two'
    _train([sys.executable], one, data, config)
    torchrun = [sys.executable, '-m', 'torch.distributed.run', '--standalone']
    _train(torchrun + ['--nproc_per_node', '2'], two, data, config)

    a, b = load_checkpoint(one / 'last.pt'), load_checkpoint(two / 'last.pt')
    assert a['iteration'] == b['iteration'] == 3
    assert b['meta']['world_size'] == 2
    np.testing.assert_allclose(_losses(two), _losses(one), rtol=1e-4)
    cfg, _ = configs_of(a)
    torch.manual_seed(0)  # the runs' seed: the same initial parameters
    start = ReLaTo(cfg).state_dict()
    diff = max((a['state_dict'][k] - b['state_dict'][k]).abs().max().item() for k in start)
    moved = max((a['state_dict'][k] - start[k]).abs().max().item() for k in start)
    assert diff < 5e-4, diff
    assert moved > 20 * diff, (moved, diff)
    assert (two / 'curves.png').is_file() and (one / 'curves.png').is_file()

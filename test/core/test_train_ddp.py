"""``relato train`` under ``torchrun``: 2 CPU processes (gloo) train like one at the same batch.

A tiny network on a toy pair cache trains 3 steps of a global batch of 4 pairs, once in one
process and once as 2 DDP ranks of 2 pairs each. Both runs must log the same losses and end
with the same parameters (the ranks draw the same seeded pair stream, take their halves, and
DDP averages their gradients).

Both runs train in float64 (``--dtype float64``). In float32 the comparison depended on the
CPU: a few biases in front of softmaxes have a gradient that is zero in exact arithmetic, so
what the two summation orders leave there is rounding noise, and Adam (which divides by the
gradient's own size) turns that noise into steps of ~lr whose sign differs between kernels
(AVX2 vs AVX-512: 3e-3 apart after 3 steps, as large as the training's own motion). In float64
that noise is ~1e-16, far below ``adam_eps`` (1e-6), so those steps are ~1e-13 and the two runs
agree to rounding whatever the vector units. A DDP that did not average the ranks' gradients
(or ranks that took the same half) would differ by ~lr, 1e-3, six orders above the bound.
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
)
TRAINING = dict(lr=1e-3, adam_eps=1e-6)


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
        '--iters', '3', '--batch', '4', '--threads', '1', '--device', 'cpu', '--dtype', 'float64',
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
    config.write_text(yaml.safe_dump({'model': TINY, 'training': TRAINING}))
    one, two = tmp_path / 'one', tmp_path / 'two'
    _train([sys.executable], one, data, config)
    torchrun = [sys.executable, '-m', 'torch.distributed.run', '--standalone']
    _train(torchrun + ['--nproc_per_node', '2'], two, data, config)

    a, b = load_checkpoint(one / 'last.pt'), load_checkpoint(two / 'last.pt')
    assert a['iteration'] == b['iteration'] == 3
    assert b['meta']['world_size'] == 2
    # The logged losses are rank means of float64 sums: equal to rounding (measured ~1e-16).
    np.testing.assert_allclose(_losses(two), _losses(one), rtol=1e-9)
    stored = configs_of(a)
    torch.manual_seed(0)  # the runs' seed: the same initial parameters
    start = ReLaTo(stored.architecture, stored.model).double().state_dict()
    diff = max((a['state_dict'][k] - b['state_dict'][k]).abs().max().item() for k in start)
    moved = max((a['state_dict'][k] - start[k]).abs().max().item() for k in start)
    # 3 Adam steps move the most-moved parameter by ~3 * lr = 3e-3; the two runs' parameters
    # differ by float64 rounding only (measured 4e-14 under ATEN_CPU_CAPABILITY=avx2, 4e-13
    # under default: Adam scales the ~1e-16 noise of the zero-gradient biases by lr / eps):
    # 1e-9 has >= 2500x headroom over that and is 1e6 below a real mismatch (~lr).
    assert moved > 1e-3, moved
    assert diff < 1e-9, diff
    assert (two / 'curves.png').is_file() and (one / 'curves.png').is_file()

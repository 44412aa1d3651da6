"""``relato train``: train the ReLaTo network on cached, augmented pairs.

Data: any mix of KITTI-format sequence folders, ``synth:N`` (about N simulated pairs) and
``.npz`` pair caches. Each frame is pre-processed a few times once (the cache); every step then
draws pairs and augments them (source yaw, roll/pitch jitter, noise, swapped roles). Validation
runs on held-out simulated pairs. A run folder gets ``config.yaml`` (resolved), ``log.csv``
(iteration, loss terms, lr, validation RE/TE), ``curves.png``, ``last.pt`` (resumable) and
``best.pt`` (lowest validation refined RE + TE).

Example:
    relato train --data ../shared/data/kitti_raw_drive_22frames synth:600 --minutes 60 \\
        --trajectories ../shared/data/kitti_odometry_00/poses --threads 1 --out runs/yaw
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import yaml

from relato_core.config import PRESETS, RelatoConfig
from relato_core.errors import ConfigError, DataError, RelatoError, WeightsError
from relato_core.geometry import transform_errors
from relato_core.model.network import ReLaTo, Structure
from relato_core.model.serialization import configs_of
from relato_lab.checkpoints import load_checkpoint, save_checkpoint
from relato_lab.data.pairs import PairCache, build_cache, parse_steps, sample_batch
from relato_lab.losses import total_loss
from relato_lab.train_config import (
    TRAINING_PRESETS,
    RunConfigs,
    TrainingConfig,
    read_training_yaml,
)

__all__ = [
    'configure', 'run', 'resolve_model_config', 'validate', 'freeze_encoder', 'Trainer',
    'Distributed',
]  # fmt: skip

LOG_FIELDS = [
    'iter',
    'minutes',
    'lr',
    'yaw',
    'skipped',
    'loss',
    'rot_coarse',
    'trans_coarse',
    'rot_refined',
    'trans_refined',
    'corr',
    'corr_share',
    'denoise',
    'val_re_coarse',
    'val_te_coarse',
    'val_re_refined',
    'val_te_refined',
]


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato train`` arguments."""
    parser.add_argument(
        '--data',
        nargs='+',
        required=True,
        help='sequence folders, synth:N and/or .npz pair caches',
    )
    parser.add_argument(
        '--trajectories',
        type=Path,
        help='folder of KITTI poses files the simulated drives follow (synth:N), e.g. '
        '../shared/data/kitti_odometry_00/poses (00.txt is skipped: the evaluation sequence)',
    )
    parser.add_argument(
        '--val-data',
        default='synth:40',
        help='held-out validation pairs (synth:N, a folder or a .npz)',
    )
    parser.add_argument(
        '--steps', default='1,5,10', help='frame gaps: 1,5,10 or 1-12 (a spec :steps= wins)'
    )
    parser.add_argument('--variant', choices=('yaw', 'paper'), default='yaw')
    parser.add_argument('--config', help='YAML with model/preprocess sections')
    parser.add_argument('--yaw-range', type=float, help='source yaw augmentation, ± degrees')
    parser.add_argument('--minutes', type=float, default=0.0, help='time budget (0: none)')
    parser.add_argument('--iters', type=int, default=0, help='iteration budget (0: none)')
    parser.add_argument('--batch', type=int, default=4)
    parser.add_argument('--lr', type=float, help='Adam learning rate (paper: 1e-4)')
    parser.add_argument('--widths', type=lambda s: [int(v) for v in s.split(',')])
    parser.add_argument(
        '--corr-loss',
        action=argparse.BooleanOptionalAction,
        default=None,
        help='per-point correspondence terms (default: on for yaw, off paper)',
    )
    parser.add_argument('--denoise-weight', type=float, help='weight of the denoising term')
    parser.add_argument(
        '--lr-final',
        type=float,
        help='decay the rate geometrically to this by the end of the budget (default: constant)',
    )
    parser.add_argument(
        '--warmup',
        type=int,
        default=0,
        help='iterations of linear learning-rate warm-up from lr/100 (0: none)',
    )
    parser.add_argument(
        '--yaw-start',
        type=float,
        help='curriculum: source yaw range (deg) at the start, widened linearly to --yaw-range '
        "(or the variant's) over the first --yaw-ramp share of the budget",
    )
    parser.add_argument('--yaw-ramp', type=float, default=0.5, help='share of the budget')
    parser.add_argument(
        '--recentre',
        type=float,
        help='share of pairs whose source is first moved part of the way to the target',
    )
    parser.add_argument(
        '--recentre-range',
        type=float,
        nargs=2,
        metavar=('LOW', 'HIGH'),
        help='how far a re-centred source is moved, a share of the way drawn from [LOW, HIGH] '
        '(default 0.3 1.0; 0.4 2.0 leaves no prior on the remaining motion)',
    )
    parser.add_argument(
        '--refine-corr-distance', type=float, help='m; denoising targets counted within this'
    )
    parser.add_argument(
        '--loss-lambda', type=float, help='pose loss: coarse weight (refined: 1 - this)'
    )
    parser.add_argument(
        '--refinement',
        choices=('paper', 'local'),
        help="refinement head (architecture): 'paper' denoiser or 'local' target-side "
        're-matching after the coarse alignment; with --init, a new head starts untrained',
    )
    parser.add_argument(
        '--refine-source', choices=('selected', 'dense'), help="'local': points re-matched"
    )
    parser.add_argument('--refine-neighbours', type=int, help="'local': target points per point")
    parser.add_argument(
        '--freeze-encoder',
        action='store_true',
        help='train the decoder and refinement head only: the encoder, hence the coarse '
        'estimate, stays as loaded (--init/--resume)',
    )
    parser.add_argument(
        '--init',
        help='start from these weights (.pt): their architecture, a fresh optimizer; '
        'training fields (lr, loss weights, yaw range) from the flags',
    )
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument(
        '--dtype',
        choices=('float32', 'float64'),
        default='float32',
        help='float64: parameters and inputs in double precision (slow; for checks of the '
        "training loop's arithmetic that must not depend on the CPU's float rounding)",
    )
    parser.add_argument(
        '--device',
        choices=('auto', 'cpu', 'cuda'),
        default='auto',
        help='auto: CUDA when there is one (under torchrun: cuda:LOCAL_RANK, nccl)',
    )
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--variants', type=int, default=4, help='pre-processings per frame')
    parser.add_argument('--cache', help='save the training pair cache here (or load it)')
    parser.add_argument('--val-every', type=float, default=5.0, help='minutes')
    parser.add_argument('--ckpt-every', type=float, default=3.0, help='minutes')
    parser.add_argument('--clip', type=float, default=10.0, help='gradient norm clip')
    parser.add_argument('--out', required=True, help='run folder')
    parser.add_argument('--resume', action='store_true', help='continue from OUT/last.pt')
    parser.add_argument('--no-progress', action='store_true')


def resolve_model_config(args: argparse.Namespace) -> RunConfigs:
    """The run's configs from defaults, the variant preset, ``--config`` and flags."""
    base, training = read_training_yaml(args.config) if args.config else (RelatoConfig(), None)
    data = base.to_dict()
    train = (training or TrainingConfig()).to_dict()
    if args.variant == 'paper':
        for section, values in PRESETS['paper'].items():
            data[section].update(values)
        train.update(TRAINING_PRESETS['paper'])
    data['model']['variant'] = args.variant
    train.update(_training_overrides(args))
    if args.widths is not None:
        data['architecture']['widths'] = args.widths
    data['architecture'].update(_refinement_overrides(args))
    cfg = RelatoConfig.from_dict({k: data[k] for k in ('model', 'architecture', 'preprocess')})
    return RunConfigs(cfg.architecture, cfg.model, TrainingConfig.from_dict(train), cfg.preprocess)


def _training_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The training fields set by the flags."""
    out = {
        'train_yaw_range': args.yaw_range,
        'lr': args.lr,
        'corr_loss': args.corr_loss,
        'denoise_weight': args.denoise_weight,
        'loss_lambda': getattr(args, 'loss_lambda', None),
        'refine_corr_distance': getattr(args, 'refine_corr_distance', None),
        'train_recentre': getattr(args, 'recentre', None),
        'train_recentre_range': (
            list(args.recentre_range) if getattr(args, 'recentre_range', None) else None
        ),
    }
    return {k: v for k, v in out.items() if v is not None}


def _refinement_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The refinement-head architecture fields set by the flags."""
    out = {
        'refinement': getattr(args, 'refinement', None),
        'refine_source': getattr(args, 'refine_source', None),
        'refine_neighbours': getattr(args, 'refine_neighbours', None),
    }
    return {k: v for k, v in out.items() if v is not None}


def _load_init_state(net: ReLaTo, state: dict[str, torch.Tensor]) -> list[str]:
    """Loads ``--init`` weights; only the refinement head may be missing (a new head).

    Returns:
        The parameters left at their fresh initialisation.

    Raises:
        WeightsError: any other key missing, or shapes that do not fit.
    """
    head = 'rematcher.' if net.local else 'denoiser.'
    other = 'denoiser.' if net.local else 'rematcher.'
    state = {k: v for k, v in state.items() if not k.startswith(other)}
    try:
        res = net.load_state_dict(state, strict=False)
    except RuntimeError as err:
        raise WeightsError(f'--init weights do not fit: {err}') from err
    bad = [k for k in res.missing_keys if not k.startswith(head)] + list(res.unexpected_keys)
    if bad:
        raise WeightsError(f'--init weights do not fit: {bad[:5]}')
    return list(res.missing_keys)


def _init_configs(data: dict[str, Any], args: argparse.Namespace) -> RunConfigs:
    """The architecture of ``--init`` weights with this run's training fields."""
    stored = configs_of(data)
    if stored.model.variant != args.variant:
        raise ConfigError(
            f'--init holds a {stored.model.variant!r} network, --variant is {args.variant!r}'
        )
    training = {**stored.training, **_training_overrides(args)}
    return RunConfigs(
        dataclasses.replace(stored.architecture, **_refinement_overrides(args)),
        dataclasses.replace(stored.model, weights='default'),
        TrainingConfig.from_dict(training),
        stored.preprocess,
    )


def freeze_encoder(net: ReLaTo) -> None:
    """Stops the encoder's training (its parameters get no gradient; Adam skips them).

    The coarse estimate depends on the encoder only (pooled features, softmax pooling,
    Procrustes), so it stays exactly as loaded; the decoder and the refinement head train.
    """
    for p in net.encoder.parameters():
        p.requires_grad_(False)


def _median_errors(
    net: ReLaTo,
    src: np.ndarray,
    tgt: np.ndarray,
    T: np.ndarray,
    batch: int,
    device: torch.device | str = 'cpu',
    dtype: torch.dtype = torch.float32,
) -> dict[str, float]:
    errs: dict[str, list[np.ndarray]] = {'coarse': [], 'refined': []}
    net.eval()
    with torch.inference_mode():
        for s in range(0, len(src), batch):
            out = net(
                torch.from_numpy(src[s : s + batch]).to(device, dtype),
                torch.from_numpy(tgt[s : s + batch]).to(device, dtype),
            )
            gt = torch.from_numpy(T[s : s + batch])
            for key in errs:
                re, te = transform_errors(out[key].double().cpu(), gt)
                errs[key].append(np.stack([np.asarray(re), np.asarray(te)], axis=1))
    res = {}
    for key, parts in errs.items():
        arr = np.concatenate(parts)
        res[f'val_re_{key}'] = float(np.median(arr[:, 0]))
        res[f'val_te_{key}'] = float(np.median(arr[:, 1]))
    return res


def validate(
    net: ReLaTo,
    val: tuple[np.ndarray, np.ndarray, np.ndarray],
    batch: int = 8,
    device: torch.device | str = 'cpu',
) -> dict[str, float]:
    """Median RE (deg) / TE (m), coarse and refined, over a fixed validation set."""
    was = net.training
    dtype = next(net.parameters()).dtype
    try:
        return _median_errors(net, *val, batch, device, dtype)
    finally:
        net.train(was)


def _plot(log_path: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(log_path.open()))
    if not rows:
        return
    it = np.array([float(r['iter']) for r in rows])
    loss = np.array([float(r['loss']) for r in rows])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    k = max(1, len(loss) // 50)
    smooth = np.convolve(loss, np.ones(k) / k, mode='valid')
    axes[0].plot(it, loss, alpha=0.3, label='loss')
    axes[0].plot(it[k - 1 :], smooth, label=f'loss (mean of {k})')
    axes[0].set_yscale('log')
    axes[0].set_xlabel('iteration')
    axes[0].legend()
    val = [r for r in rows if r.get('val_re_refined')]
    if val:
        vi = [float(r['iter']) for r in val]
        for key, ax, unit in (('re', axes[1], 'deg'), ('te', axes[2], 'm')):
            for stage in ('coarse', 'refined'):
                ax.plot(vi, [float(r[f'val_{key}_{stage}']) for r in val], 'o-', label=stage)
            ax.set_yscale('log')
            ax.set_xlabel('iteration')
            ax.set_ylabel(f'validation median {key.upper()} ({unit})')
            ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


@dataclass
class Distributed:
    """Where this process stands in a ``torchrun`` job (one process: rank 0 of 1).

    Attributes:
        rank: global rank.
        world: number of processes.
        local_rank: rank on this machine (picks the GPU).
        device: where the network runs.
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device('cpu'))

    @property
    def main(self) -> bool:
        """Rank 0: logs, validates, writes checkpoints."""
        return self.rank == 0

    @classmethod
    def from_env(cls, device: str = 'auto') -> Distributed:
        """From torchrun's ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``; starts the process group
        (``nccl`` on CUDA, else ``gloo``) when there is more than one process."""
        world = int(os.environ.get('WORLD_SIZE', '1'))
        rank = int(os.environ.get('RANK', '0'))
        local = int(os.environ.get('LOCAL_RANK', '0'))
        use_cuda = device == 'cuda' or (device == 'auto' and torch.cuda.is_available())
        if use_cuda and not torch.cuda.is_available():
            raise ConfigError('--device cuda: no CUDA device')
        dev = torch.device(f'cuda:{local}' if use_cuda else 'cpu')
        if use_cuda:
            torch.cuda.set_device(dev)
        if world > 1 and not dist.is_initialized():
            dist.init_process_group(
                backend='nccl' if use_cuda else 'gloo',
                timeout=datetime.timedelta(hours=2),  # rank 0 may build the cache meanwhile
            )
        return cls(rank, world, local, dev)

    def broadcast(self, values: list[float]) -> list[float]:
        """Rank 0's ``values`` on every rank."""
        if self.world == 1:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.broadcast(t, 0)
        return t.tolist()

    def mean(self, values: list[float]) -> list[float]:
        """The mean of ``values`` over the ranks."""
        if self.world == 1:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return (t / self.world).tolist()

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


class Trainer:
    """One training run (state, loop, logging, checkpoints), alone or as one DDP rank.

    Under ``torchrun --nproc_per_node N`` every rank draws the same global batch of
    ``--batch`` pairs from the same seeded stream and trains on its slice; DDP averages the
    gradients, so N processes take the same steps as one at the same global batch. Rank 0
    builds the cache, logs, validates and writes the checkpoints.
    """

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.dist = Distributed.from_env(getattr(args, 'device', 'auto'))
        self.out = Path(args.out)
        if args.batch % self.dist.world:
            raise ConfigError(
                f'--batch {args.batch} does not split over {self.dist.world} processes'
            )
        self.local_batch = args.batch // self.dist.world
        if self.dist.main:
            self.out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(max(1, args.threads))
        torch.manual_seed(args.seed)
        self.rng = np.random.default_rng(args.seed)  # the same stream on every rank
        self.iteration = 0
        self.skipped = 0  # steps with a non-finite loss or gradient
        self.best = math.inf
        init = getattr(args, 'init', None)
        if args.resume:
            data = load_checkpoint(self.out / 'last.pt')
            stored = configs_of(data)
            configs = RunConfigs(
                stored.architecture,
                stored.model,
                TrainingConfig.from_dict(stored.training),
                stored.preprocess,
            )
        elif init:
            data = load_checkpoint(init)
            configs = _init_configs(data, args)
        else:
            configs = resolve_model_config(args)
        self.arch, self.model_cfg = configs.architecture, configs.model
        self.train_cfg, self.pre_cfg = configs.training, configs.preprocess
        self.net = ReLaTo(self.arch, self.model_cfg)
        cfg = self.train_cfg
        self.opt = torch.optim.Adam(
            self.net.parameters(), lr=cfg.lr, betas=tuple(cfg.adam_betas), eps=cfg.adam_eps
        )
        if args.resume:
            self.net.load_state_dict(data['state_dict'])
            self.opt.load_state_dict(data['optimizer'])
            self.iteration = int(data['iteration'])
            self.skipped = int(data['meta'].get('skipped', 0))
            self.best = float(data['meta'].get('best', math.inf))
            if 'rng' in data['meta']:  # the pair stream goes on where it stopped
                self.rng.bit_generator.state = data['meta']['rng']
            for key, field in (
                ('denoise_weight', 'denoise_weight'),
                ('loss_lambda', 'loss_lambda'),
                ('refine_corr_distance', 'refine_corr_distance'),
                ('recentre', 'train_recentre'),
                ('recentre_range', 'train_recentre_range'),
            ):
                if getattr(args, key, None) is not None:
                    self.train_cfg = dataclasses.replace(
                        self.train_cfg, **{field: getattr(args, key)}
                    )
            if args.lr is not None:  # e.g. a lower rate for the last stretch
                self.train_cfg = dataclasses.replace(self.train_cfg, lr=args.lr)
                for group in self.opt.param_groups:
                    group['lr'] = args.lr
        elif init:
            fresh = _load_init_state(self.net, data['state_dict'])
            if fresh and self.dist.main:
                print(f'--init: {len(fresh)} new refinement-head tensors start untrained')
        self.frozen = bool(getattr(args, 'freeze_encoder', False)) or (
            args.resume and bool(data['meta'].get('frozen_encoder', False))
        )
        if self.frozen:
            if not (args.resume or init):
                raise ConfigError('--freeze-encoder needs trained weights (--init or --resume)')
            freeze_encoder(self.net)
        self.dtype = getattr(torch, getattr(args, 'dtype', 'float32'))
        self.net.to(self.dist.device, self.dtype)
        _move_optimizer(self.opt, self.dist.device)
        self.model: torch.nn.Module = self.net
        if self.dist.world > 1:
            ids = [self.dist.device.index] if self.dist.device.type == 'cuda' else None
            self.model = torch.nn.parallel.DistributedDataParallel(self.net, device_ids=ids)
        steps = parse_steps(args.steps)
        self.train_cache = self._shared_cache(args.data, steps, args.cache, args.seed)
        self.structures = self._structures(self.train_cache)
        self.val = None
        if self.dist.main:
            val_cache = self._cache([args.val_data], steps, None, args.seed + 7919)
            self.val = self._val_set(val_cache, min(24, max(8, len(val_cache))))
            (self.out / 'config.yaml').write_text(
                yaml.safe_dump(
                    {
                        'model': dataclasses.asdict(self.model_cfg),
                        'architecture': dataclasses.asdict(self.arch),
                        'training': dataclasses.asdict(self.train_cfg),
                        'preprocess': dataclasses.asdict(self.pre_cfg),
                        'run': {
                            k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()
                        },
                        'world_size': self.dist.world,
                    },
                    sort_keys=False,
                )
            )

    def _shared_cache(
        self, specs: list[str], steps: list[int], path: str | None, seed: int
    ) -> PairCache:
        """The training cache: built once by rank 0, loaded by the others."""
        if self.dist.world == 1:
            return self._cache(specs, steps, path, seed)
        path = path or str(self.out / 'cache_train.npz')
        if self.dist.main:
            cache = self._cache(specs, steps, path, seed)
        self.dist.barrier()
        return cache if self.dist.main else PairCache.load(path)

    def _cache(self, specs: list[str], steps: list[int], path: str | None, seed: int) -> PairCache:
        if path and Path(path).is_file():
            return PairCache.load(path)
        folder = getattr(self.args, 'trajectories', None)
        if folder is not None and not Path(folder).is_dir():
            raise DataError(f'--trajectories {folder}: no such folder')
        poses = sorted(Path(folder).glob('*.txt')) if folder is not None else []
        poses = [p for p in poses if p.stem != '00']  # 00 is the evaluation sequence
        cache = build_cache(
            specs,
            steps,
            self.pre_cfg,
            self.args.variants,
            self.train_cfg.train_dropout,
            seed,
            poses,
        )
        if path:
            cache.save(path)
        return cache

    def _structures(self, cache: PairCache, chunk: int = 16) -> list[Structure]:
        """FPS/neighbourhoods of every cached cloud, once (valid under rigid augmentation)."""
        flat = torch.from_numpy(cache.clouds.reshape(-1, *cache.clouds.shape[2:]))
        out: list[Structure] = []
        for s in range(0, len(flat), chunk):
            part = self.net.structure(flat[s : s + chunk].to(self.dist.device, self.dtype))
            out += part.split()
        return out

    def _val_set(self, cache: PairCache, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng(12345)
        cfg = self.train_cfg
        return sample_batch(cache, n, rng, cfg.train_yaw_range, cfg.train_tilt, cfg.train_noise)

    def _checkpoint(self, name: str, started: float, extra: dict[str, Any]) -> None:
        meta = {
            'best': self.best,
            'skipped': self.skipped,
            'rng': self.rng.bit_generator.state,
            'train_pairs': len(self.train_cache),
            'data': list(self.args.data),
            'minutes_this_run': (time.monotonic() - started) / 60.0,
            'threads': self.args.threads,
            'batch': self.args.batch,
            'world_size': self.dist.world,
            'frozen_encoder': self.frozen,
            'run': _run_record(self.args),
            **extra,
        }
        save_checkpoint(
            self.out / name,
            self.net,
            self.model_cfg,
            self.pre_cfg,
            self.iteration,
            self.opt if name == 'last.pt' else None,
            meta,
            training=self.train_cfg,
        )

    def _share(self, started: float, budget_s: float, end_iter: float) -> float:
        """The share of this run's budget (time or iterations, whichever is further) spent."""
        shares = []
        if math.isfinite(budget_s):
            shares.append((time.monotonic() - started) / budget_s)
        if math.isfinite(end_iter) and self.args.iters > 0:
            shares.append(1.0 - (end_iter - self.iteration) / self.args.iters)
        return min(1.0, max(shares)) if shares else 0.0

    def _scheduled_lr(self, share: float, done: int) -> float:
        """``lr * (lr_final / lr) ** share`` (constant without ``--lr-final``), times the
        linear warm-up over the first ``--warmup`` iterations of this run."""
        lr, final = self.train_cfg.lr, getattr(self.args, 'lr_final', None)
        if final:
            lr = lr * (final / lr) ** share
        warm = getattr(self.args, 'warmup', 0)
        if warm and done < warm:
            lr *= 0.01 + 0.99 * done / warm
        return lr

    def _scheduled_yaw(self, share: float) -> float:
        """The source yaw range (deg): the curriculum's, else the config's."""
        full, start = self.train_cfg.train_yaw_range, getattr(self.args, 'yaw_start', None)
        if start is None:
            return full
        ramp = max(1e-9, getattr(self.args, 'yaw_ramp', 0.5))
        return start + (full - start) * min(1.0, share / ramp)

    def step(self, yaw: float | None = None) -> dict[str, float]:
        """One optimiser step on the next global batch; returns the loss terms (rank mean).

        ``yaw``: source yaw range (deg) of this batch (default: the config's).
        """
        args, cfg, dev = self.args, self.train_cfg, self.dist.device
        src, tgt, T, keys = sample_batch(
            self.train_cache,
            args.batch,
            self.rng,
            cfg.train_yaw_range if yaw is None else yaw,
            cfg.train_tilt,
            cfg.train_noise,
            return_keys=True,
            recentre_share=cfg.train_recentre,
            recentre_range=tuple(cfg.train_recentre_range),
        )
        mine = slice(self.dist.rank * self.local_batch, (self.dist.rank + 1) * self.local_batch)
        src, tgt, T, keys = src[mine], tgt[mine], T[mine], keys[mine]
        structure = Structure.cat(
            [self.structures[k] for k in keys[:, 0]] + [self.structures[k] for k in keys[:, 1]]
        )
        out = self.model(
            torch.from_numpy(src).to(dev, self.dtype),
            torch.from_numpy(tgt).to(dev, self.dtype),
            structure=structure,
        )
        loss, terms = total_loss(out, torch.from_numpy(T).to(dev), cfg)
        self.opt.zero_grad(set_to_none=True)
        # every rank must take the same branch (DDP's backward is a collective)
        finite = self.dist.mean([float(torch.isfinite(loss))])[0] == 1.0
        if finite:
            loss.backward()
            norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), args.clip)
            if torch.isfinite(norm):  # a degenerate solve can give NaN gradients
                self.opt.step()
            else:
                self.skipped += 1
        else:
            self.skipped += 1
        self.iteration += 1
        names = sorted(terms)
        return dict(zip(names, self.dist.mean([terms[k] for k in names]), strict=True))

    def run(self) -> dict[str, float]:
        """Trains until the time or iteration budget is spent; returns the last validation."""
        try:
            return self._run()
        finally:
            self.dist.close()

    def _run(self) -> dict[str, float]:
        args, cfg, main = self.args, self.model_cfg, self.dist.main
        log_path = self.out / 'log.csv'
        log = writer = None
        if main:
            new_log = not (args.resume and log_path.is_file())
            fields = LOG_FIELDS
            if not new_log:  # keep the columns of the log being continued
                with log_path.open() as f:
                    fields = next(csv.reader(f), None) or LOG_FIELDS
            log = log_path.open('w' if new_log else 'a', newline='')
            writer = csv.DictWriter(log, fields, extrasaction='ignore')
            if new_log:
                writer.writeheader()
        started = time.monotonic()
        last_val = last_ckpt = started
        budget_s = args.minutes * 60.0 if args.minutes > 0 else math.inf
        end_iter = self.iteration + args.iters if args.iters > 0 else math.inf
        bar = None
        if main and not args.no_progress:
            from tqdm import tqdm

            total = args.iters if args.iters > 0 else None
            bar = tqdm(total=total, unit='it', desc=f'train {cfg.variant}')
        val: dict[str, float] = {}
        first = self.iteration
        self.model.train()
        try:
            while True:
                # rank 0's clock decides for everyone (stop, validate, checkpoint)
                now = time.monotonic()
                stop = self.iteration >= end_iter or now - started >= budget_s
                share = self._share(started, budget_s, end_iter)
                lr = self._scheduled_lr(share, self.iteration - first)
                yaw = self._scheduled_yaw(share)
                stop, lr, yaw = self.dist.broadcast([float(stop), lr, yaw])
                if stop:
                    break
                for group in self.opt.param_groups:
                    group['lr'] = lr
                terms = self.step(yaw)
                if not main:
                    continue
                now = time.monotonic()
                row = {
                    'iter': self.iteration,
                    'minutes': f'{(now - started) / 60:.3f}',
                    'lr': f'{lr:.3g}',
                    'yaw': f'{yaw:.1f}',
                    'skipped': self.skipped,
                    **{k: f'{v:.5f}' for k, v in terms.items()},
                }
                final = self.iteration >= end_iter or now - started >= budget_s
                if now - last_val >= args.val_every * 60 or final:
                    val = validate(self.net, self.val, device=self.dist.device)
                    row.update({k: f'{v:.4f}' for k, v in val.items()})
                    score = val['val_re_refined'] + val['val_te_refined']
                    if score < self.best:
                        self.best = score
                        self._checkpoint('best.pt', started, val)
                    last_val = time.monotonic()
                writer.writerow(row)
                log.flush()
                if now - last_ckpt >= args.ckpt_every * 60 or final or 'val_re_refined' in row:
                    self._checkpoint('last.pt', started, val)
                    _plot(log_path, self.out / 'curves.png')
                    last_ckpt = time.monotonic()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        loss=f'{terms["loss"]:.3f}',
                        **{k[4:]: f'{v:.2f}' for k, v in val.items() if 'refined' in k},
                    )
        finally:
            if bar is not None:
                bar.close()
            if log is not None:
                log.close()
        if main:
            self._checkpoint('last.pt', started, val)
            _plot(log_path, self.out / 'curves.png')
        return val


RUN_RECORD = (
    'init', 'resume', 'val_data', 'steps', 'trajectories', 'minutes', 'iters', 'lr', 'lr_final',
    'warmup', 'yaw_start', 'yaw_ramp', 'variants', 'seed', 'clip', 'dtype',
)  # fmt: skip


def _run_record(args: argparse.Namespace) -> dict[str, Any]:
    """The flags of this run that the configs do not hold (where it started, its budget and
    schedule, its seed), as plain values for the weights' ``.yaml``."""
    out = {}
    for key in RUN_RECORD:
        value = getattr(args, key, None)
        if value is not None:
            out[key] = value if isinstance(value, (bool, int, float)) else str(value)
    return out


def _move_optimizer(opt: torch.optim.Optimizer, device: torch.device) -> None:
    for state in opt.state.values():
        for key, value in state.items():
            if torch.is_tensor(value) and key != 'step':
                state[key] = value.to(device)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``relato train`` (also one rank of ``torchrun -m relato_core train``)."""
    try:
        val = Trainer(args).run()
    except (RelatoError, ConfigError) as err:
        print(f'relato train: error: {err}', file=sys.stderr)
        return 2
    print(json.dumps({'iterations_done': True, **val}))
    return 0

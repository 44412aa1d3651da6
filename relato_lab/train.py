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
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from relato_core.config import ModelConfig, PreprocessConfig, RelatoConfig, load_config
from relato_core.errors import ConfigError, DataError, RelatoError
from relato_core.geometry import transform_errors
from relato_core.model.network import ReLaTo, Structure
from relato_core.model.serialization import configs_of
from relato_lab.checkpoints import load_checkpoint, save_checkpoint
from relato_lab.data.pairs import PairCache, build_cache, sample_batch
from relato_lab.losses import total_loss

__all__ = ['configure', 'run', 'resolve_model_config', 'validate', 'Trainer']

LOG_FIELDS = [
    'iter',
    'minutes',
    'lr',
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
    parser.add_argument('--steps', default='1,5,10', help='frame gaps, comma separated')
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
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--variants', type=int, default=4, help='pre-processings per frame')
    parser.add_argument('--cache', help='save the training pair cache here (or load it)')
    parser.add_argument('--val-every', type=float, default=5.0, help='minutes')
    parser.add_argument('--ckpt-every', type=float, default=3.0, help='minutes')
    parser.add_argument('--clip', type=float, default=10.0, help='gradient norm clip')
    parser.add_argument('--out', required=True, help='run folder')
    parser.add_argument('--resume', action='store_true', help='continue from OUT/last.pt')
    parser.add_argument('--no-progress', action='store_true')


def resolve_model_config(args: argparse.Namespace) -> tuple[ModelConfig, PreprocessConfig]:
    """Model/preprocess configs from defaults, the variant preset, ``--config`` and flags."""
    base = load_config(args.config) if args.config else RelatoConfig()
    model = dataclasses.asdict(base.model)
    if args.variant == 'paper':
        model.update(ModelConfig.paper_overrides())
    model['variant'] = args.variant
    for key, value in (
        ('train_yaw_range', args.yaw_range),
        ('lr', args.lr),
        ('widths', args.widths),
        ('corr_loss', args.corr_loss),
        ('denoise_weight', args.denoise_weight),
    ):
        if value is not None:
            model[key] = value
    cfg = RelatoConfig.from_dict(
        {'model': model, 'preprocess': dataclasses.asdict(base.preprocess)}
    )
    return cfg.model, cfg.preprocess


def _median_errors(
    net: ReLaTo, src: np.ndarray, tgt: np.ndarray, T: np.ndarray, batch: int
) -> dict[str, float]:
    errs: dict[str, list[np.ndarray]] = {'coarse': [], 'refined': []}
    net.eval()
    with torch.inference_mode():
        for s in range(0, len(src), batch):
            out = net(torch.from_numpy(src[s : s + batch]), torch.from_numpy(tgt[s : s + batch]))
            gt = torch.from_numpy(T[s : s + batch])
            for key in errs:
                re, te = transform_errors(out[key].double(), gt)
                errs[key].append(np.stack([np.asarray(re), np.asarray(te)], axis=1))
    res = {}
    for key, parts in errs.items():
        arr = np.concatenate(parts)
        res[f'val_re_{key}'] = float(np.median(arr[:, 0]))
        res[f'val_te_{key}'] = float(np.median(arr[:, 1]))
    return res


def validate(
    net: ReLaTo, val: tuple[np.ndarray, np.ndarray, np.ndarray], batch: int = 8
) -> dict[str, float]:
    """Median RE (deg) / TE (m), coarse and refined, over a fixed validation set."""
    was = net.training
    try:
        return _median_errors(net, *val, batch)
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


class Trainer:
    """One training run (state, loop, logging, checkpoints)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(max(1, args.threads))
        torch.manual_seed(args.seed)
        self.rng = np.random.default_rng(args.seed)
        self.iteration = 0
        self.skipped = 0  # steps with a non-finite loss or gradient
        self.best = math.inf
        if args.resume:
            data = load_checkpoint(self.out / 'last.pt')
            self.model_cfg, self.pre_cfg = configs_of(data)
        else:
            self.model_cfg, self.pre_cfg = resolve_model_config(args)
        self.net = ReLaTo(self.model_cfg)
        cfg = self.model_cfg
        self.opt = torch.optim.Adam(
            self.net.parameters(), lr=cfg.lr, betas=tuple(cfg.adam_betas), eps=cfg.adam_eps
        )
        if args.resume:
            self.net.load_state_dict(data['state_dict'])
            self.opt.load_state_dict(data['optimizer'])
            self.iteration = int(data['iteration'])
            self.best = float(data['meta'].get('best', math.inf))
            if args.denoise_weight is not None:
                self.model_cfg = dataclasses.replace(
                    self.model_cfg, denoise_weight=args.denoise_weight
                )
            if args.lr is not None:  # e.g. a lower rate for the last stretch
                self.model_cfg = dataclasses.replace(self.model_cfg, lr=args.lr)
                for group in self.opt.param_groups:
                    group['lr'] = args.lr
        steps = [int(s) for s in str(args.steps).split(',') if s]
        self.train_cache = self._cache(args.data, steps, args.cache, args.seed)
        self.structures = self._structures(self.train_cache)
        val_cache = self._cache([args.val_data], steps, None, args.seed + 7919)
        self.val = self._val_set(val_cache, min(24, max(8, len(val_cache))))
        (self.out / 'config.yaml').write_text(
            yaml.safe_dump(
                {
                    'model': dataclasses.asdict(self.model_cfg),
                    'preprocess': dataclasses.asdict(self.pre_cfg),
                    'run': {k: v for k, v in vars(args).items()},
                },
                sort_keys=False,
            )
        )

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
            self.model_cfg.train_dropout,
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
            out += self.net.structure(flat[s : s + chunk]).split()
        return out

    def _val_set(self, cache: PairCache, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng(12345)
        cfg = self.model_cfg
        return sample_batch(cache, n, rng, cfg.train_yaw_range, cfg.train_tilt, cfg.train_noise)

    def _checkpoint(self, name: str, started: float, extra: dict[str, Any]) -> None:
        meta = {
            'best': self.best,
            'train_pairs': len(self.train_cache),
            'data': list(self.args.data),
            'minutes_this_run': (time.monotonic() - started) / 60.0,
            'threads': self.args.threads,
            'batch': self.args.batch,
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
        )

    def run(self) -> dict[str, float]:
        """Trains until the time or iteration budget is spent; returns the last validation."""
        args, cfg = self.args, self.model_cfg
        log_path = self.out / 'log.csv'
        new_log = not (args.resume and log_path.is_file())
        log = log_path.open('w' if new_log else 'a', newline='')
        writer = csv.DictWriter(log, LOG_FIELDS, extrasaction='ignore')
        if new_log:
            writer.writeheader()
        started = time.monotonic()
        last_val = last_ckpt = started
        budget_s = args.minutes * 60.0 if args.minutes > 0 else math.inf
        end_iter = self.iteration + args.iters if args.iters > 0 else math.inf
        bar = None
        if not args.no_progress:
            from tqdm import tqdm

            total = args.iters if args.iters > 0 else None
            bar = tqdm(total=total, unit='it', desc=f'train {cfg.variant}')
        val: dict[str, float] = {}
        self.net.train()
        try:
            while self.iteration < end_iter and time.monotonic() - started < budget_s:
                src, tgt, T, keys = sample_batch(
                    self.train_cache,
                    args.batch,
                    self.rng,
                    cfg.train_yaw_range,
                    cfg.train_tilt,
                    cfg.train_noise,
                    return_keys=True,
                )
                structure = Structure.cat(
                    [self.structures[k] for k in keys[:, 0]]
                    + [self.structures[k] for k in keys[:, 1]]
                )
                out = self.net(torch.from_numpy(src), torch.from_numpy(tgt), structure=structure)
                loss, terms = total_loss(out, torch.from_numpy(T), cfg)
                self.opt.zero_grad(set_to_none=True)
                if torch.isfinite(loss):
                    loss.backward()
                    norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), args.clip)
                    if torch.isfinite(norm):  # a degenerate solve can give NaN gradients
                        self.opt.step()
                    else:
                        self.skipped += 1
                else:
                    self.skipped += 1
                self.iteration += 1
                now = time.monotonic()
                row = {
                    'iter': self.iteration,
                    'minutes': f'{(now - started) / 60:.3f}',
                    'lr': cfg.lr,
                    'skipped': self.skipped,
                    **{k: f'{v:.5f}' for k, v in terms.items()},
                }
                final = self.iteration >= end_iter or now - started >= budget_s
                if now - last_val >= args.val_every * 60 or final:
                    val = validate(self.net, self.val)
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
            log.close()
        self._checkpoint('last.pt', started, val)
        _plot(log_path, self.out / 'curves.png')
        return val


def run(args: argparse.Namespace) -> int:
    """Entry point of ``relato train``."""
    try:
        val = Trainer(args).run()
    except (RelatoError, ConfigError) as err:
        print(f'relato train: {err}')
        return 1
    print(json.dumps({'iterations_done': True, **val}))
    return 0

"""The training section: what ``relato train`` reads and the inference never does.

Its lifetime is training: the values are stored in the checkpoints a run writes
(``training_config``) so that a run resumes with them, and no node or registrar reads them.
A training YAML (``relato train --config x.yaml``) has the core's sections plus
``training:``; the old layout, one ``model:`` mapping of run-time, architecture and training
fields, is read by field name (:func:`read_training_yaml`).

Example:
    >>> TrainingConfig.from_dict({'lr': 1e-3}).lr
    0.001
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import yaml

from relato_core.config import (
    ArchitectureConfig,
    ModelConfig,
    PreprocessConfig,
    RelatoConfig,
    build_section,
    split_model,
)
from relato_core.errors import ConfigError

__all__ = [
    'TRAINING_PRESETS',
    'RunConfigs',
    'TrainingConfig',
    'read_training_yaml',
    'split_training',
]


@dataclass
class TrainingConfig:
    """Losses, optimiser and augmentation of ``relato train``."""

    LIFETIME: ClassVar[str] = 'training'

    loss_lambda: float = 0.6  # paper lambda
    trans_loss_scale: float = 10.0  # m; L_trans = |t_gt - t| / this (metres / 10)
    corr_loss: bool = True  # ours: per-point correspondence terms from the gt pose (paper: off)
    corr_weight: float = 1.0  # weight of the correspondence terms
    denoise_weight: float = 1.0  # weight of the denoising term (ours, with corr_loss)
    corr_distance: float = 2.0  # m; a pooled point's gt neighbour counts within this
    refine_corr_distance: float = 3.0  # m; a selected pair's denoising target counts within this
    lr: float = 1e-4  # paper; Adam
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.98])  # paper
    adam_eps: float = 1e-9  # paper
    train_yaw_range: float = 180.0  # deg; source yaw augmentation (paper: 45)
    train_tilt: float = 2.0  # deg; roll/pitch jitter
    train_noise: float = 0.02  # m; Gaussian noise per point
    train_dropout: float = 0.1  # share of raw points dropped before sampling
    train_recentre: float = 0.0  # share of pairs whose source is first moved part way (iterations)
    # how far (share of the way) a re-centred source is moved, drawn uniformly: [0.3, 1.0] never
    # passes the target, so the remaining motion always points along the source's own offset
    # from the origin, a prior a later pass can fall back on
    # (docs/notes/2026-12-18-cold-pair-time-and-range-filter.md);
    # [0.4, 2.0] has E[1/share] = 1: no prior on the remaining motion's direction
    train_recentre_range: list[float] = field(default_factory=lambda: [0.3, 1.0])

    def validate(self) -> TrainingConfig:
        _check(0.0 <= self.loss_lambda <= 1.0, 'training.loss_lambda must be in [0, 1]')
        _check(self.trans_loss_scale > 0.0, 'training.trans_loss_scale must be > 0')
        _check(self.corr_distance > 0.0, 'training.corr_distance must be > 0')
        _check(self.refine_corr_distance > 0.0, 'training.refine_corr_distance must be > 0')
        _check(self.lr > 0.0, 'training.lr must be > 0')
        _check(len(self.adam_betas) == 2, 'training.adam_betas: [beta1, beta2]')
        _check(0.0 <= self.train_dropout < 1.0, 'training.train_dropout must be in [0, 1)')
        _check(0.0 <= self.train_recentre <= 1.0, 'training.train_recentre must be in [0, 1]')
        lo_hi = self.train_recentre_range
        _check(
            len(lo_hi) == 2 and 0.0 < lo_hi[0] <= lo_hi[1],
            'training.train_recentre_range: [low, high] with 0 < low <= high',
        )
        _check(self.train_yaw_range >= 0.0, 'training.train_yaw_range must be >= 0')
        return self

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None) -> TrainingConfig:
        """A validated training config (unknown keys are errors; types as the core's)."""
        return build_section(cls, values or {}, 'training').validate()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class RunConfigs:
    """What a training run is made of: the network's shape and run-time settings, its
    training and the preprocessing of its clouds."""

    architecture: ArchitectureConfig
    model: ModelConfig
    training: TrainingConfig
    preprocess: PreprocessConfig


# The paper's training settings (relato_core.config.PRESETS['paper'] holds the rest).
TRAINING_PRESETS: dict[str, dict[str, Any]] = {
    'paper': {'corr_loss': False, 'train_yaw_range': 45.0},
}


def split_training(data: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(core sections, training fields)`` of a training YAML's mapping.

    The training fields are ``training:``'s plus those found in ``model:`` (the old flat
    layout); ``model:``'s architecture fields are left for the core to move
    (:meth:`RelatoConfig.from_dict`).

    Raises:
        ConfigError: a field set in both places to different values.
    """
    data = dict(data or {})
    training = dict(data.pop('training', None) or {})
    model = data.get('model')
    if isinstance(model, dict):
        runtime, arch, other = split_model(model)
        names = {f.name for f in fields(TrainingConfig)}
        moved = {k: v for k, v in other.items() if k in names}
        clash = sorted(k for k in moved if k in training and training[k] != moved[k])
        if clash:
            raise ConfigError(f"'model' and 'training' disagree on {clash}")
        training = {**moved, **training}
        data['model'] = {k: v for k, v in model.items() if k not in moved}
    return data, training


def read_training_yaml(path: str | Path) -> tuple[RelatoConfig, TrainingConfig]:
    """The core config and the training config of a training YAML (either layout).

    Raises:
        ConfigError: unreadable, or a key that is no field of any section.
    """
    try:
        raw = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f'cannot read config {path}: {err}') from err
    if not isinstance(raw, dict):
        raise ConfigError(f'config {path} must be a mapping of sections')
    core, training = split_training(raw)
    return RelatoConfig.from_dict(core), TrainingConfig.from_dict(training)


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)

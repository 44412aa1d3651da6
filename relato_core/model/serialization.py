"""Network weights on disk, with the configuration they were trained with.

A checkpoint is a ``torch.save`` dict: ``format``, ``architecture_config`` (the network's
shape), ``model_config`` (the ``model`` section: its run-time settings), ``preprocess_config``,
``training_config`` (relato_lab's, when trained), ``state_dict``, ``iteration``, ``meta`` and,
for resumable run checkpoints only, ``optimizer``. A checkpoint of before (the shipped weights
among them) holds one flat ``model_config`` of all three kinds and no ``architecture_config``:
:func:`configs_of` reads it by field name (:func:`relato_core.config.split_model`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from relato_core.config import (
    ArchitectureConfig,
    ModelConfig,
    PreprocessConfig,
    RelatoConfig,
    split_model,
)
from relato_core.errors import ConfigError, WeightsError

__all__ = [
    'FORMAT',
    'StoredConfigs',
    'configs_of',
    'load_checkpoint',
    'save_checkpoint',
    'stored_sections',
]

FORMAT = 'relato-weights-1'


@dataclass
class StoredConfigs:
    """The configs a checkpoint holds.

    Attributes:
        architecture: the network's shape.
        model: the run-time settings it was trained/exported with.
        preprocess: the preprocessing of its training clouds.
        training: the training fields as stored (relato_lab's ``TrainingConfig`` reads them).
    """

    architecture: ArchitectureConfig
    model: ModelConfig
    preprocess: PreprocessConfig
    training: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    model_cfg: ModelConfig,
    pre_cfg: PreprocessConfig,
    iteration: int = 0,
    optimizer: torch.optim.Optimizer | None = None,
    meta: dict[str, Any] | None = None,
    training: Any = None,
) -> Path:
    """Writes a checkpoint atomically (``path.tmp`` then rename).

    Args:
        model: a :class:`~relato_core.model.network.ReLaTo` (its ``architecture`` is stored).
        training: the training config (a dataclass or a mapping), if any.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        'format': FORMAT,
        'architecture_config': dataclasses.asdict(model.architecture),
        'model_config': dataclasses.asdict(model_cfg),
        'preprocess_config': dataclasses.asdict(pre_cfg),
        'state_dict': {k: v.detach().cpu() for k, v in model.state_dict().items()},
        'iteration': int(iteration),
        'meta': dict(meta or {}),
    }
    if training is not None:
        data['training_config'] = (
            dict(training) if isinstance(training, Mapping) else dataclasses.asdict(training)
        )
    if optimizer is not None:
        data['optimizer'] = optimizer.state_dict()
    tmp = path.with_suffix(path.suffix + '.tmp')
    torch.save(data, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = 'cpu') -> dict[str, Any]:
    """Reads a checkpoint.

    Raises:
        WeightsError: missing, unreadable or not a relato checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f'weights not found: {path}')
    try:
        data = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # torch raises many kinds (pickle, zip, runtime)
        raise WeightsError(f'cannot read weights {path}: {err}') from err
    if not isinstance(data, dict) or data.get('format') != FORMAT:
        raise WeightsError(f'{path} is not a relato checkpoint (format {FORMAT!r})')
    return data


def stored_sections(data: dict[str, Any]) -> tuple[dict, dict, dict]:
    """``(model, architecture, training)`` dicts of a checkpoint, either layout."""
    model = dict(data['model_config'])
    if 'architecture_config' in data:
        return model, dict(data['architecture_config']), dict(data.get('training_config') or {})
    return split_model(model)  # the old flat layout: what is neither is training


def configs_of(data: dict[str, Any]) -> StoredConfigs:
    """The (validated) configs stored in a checkpoint (either layout).

    Raises:
        WeightsError: a config that does not fit this version.
    """
    try:
        model, arch, training = stored_sections(data)
        cfg = RelatoConfig.from_dict(
            {'model': model, 'architecture': arch, 'preprocess': data['preprocess_config']}
        )
    except (ConfigError, KeyError, TypeError) as err:
        raise WeightsError(f'checkpoint config does not fit this version: {err}') from err
    return StoredConfigs(cfg.architecture, cfg.model, cfg.preprocess, training)

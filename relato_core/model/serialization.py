"""Network weights on disk, with the configuration they were trained with.

A checkpoint is a ``torch.save`` dict: ``format``, ``model_config`` (the ``model`` section as a
dict), ``preprocess_config``, ``state_dict``, ``iteration``, ``meta`` and, for resumable run
checkpoints only, ``optimizer``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from relato_core.config import ModelConfig, PreprocessConfig, RelatoConfig
from relato_core.errors import ConfigError, WeightsError

__all__ = ['FORMAT', 'save_checkpoint', 'load_checkpoint', 'configs_of']

FORMAT = 'relato-weights-1'


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    model_cfg: ModelConfig,
    pre_cfg: PreprocessConfig,
    iteration: int = 0,
    optimizer: torch.optim.Optimizer | None = None,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Writes a checkpoint atomically (``path.tmp`` then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        'format': FORMAT,
        'model_config': dataclasses.asdict(model_cfg),
        'preprocess_config': dataclasses.asdict(pre_cfg),
        'state_dict': {k: v.detach().cpu() for k, v in model.state_dict().items()},
        'iteration': int(iteration),
        'meta': dict(meta or {}),
    }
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


def configs_of(data: dict[str, Any]) -> tuple[ModelConfig, PreprocessConfig]:
    """The (validated) model and preprocess configs stored in a checkpoint."""
    try:
        cfg = RelatoConfig.from_dict(
            {'model': data['model_config'], 'preprocess': data['preprocess_config']}
        )
    except (ConfigError, KeyError) as err:
        raise WeightsError(f'checkpoint config does not fit this version: {err}') from err
    return cfg.model, cfg.preprocess

"""Run checkpoints and shipped weights (the format lives in ``model/serialization.py``).

Shipped weights are a run checkpoint without its optimizer state, plus a sibling ``.yaml``
holding the same configs (model, architecture, training, preprocess) and the training metadata.
"""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from relato_core.model.serialization import (
    FORMAT,
    configs_of,
    load_checkpoint,
    save_checkpoint,
    stored_sections,
)

__all__ = ['FORMAT', 'save_checkpoint', 'load_checkpoint', 'export_weights', 'configs_of']


def export_weights(checkpoint: str | Path, out: str | Path) -> Path:
    """Copies a run checkpoint without its optimizer state, plus a sibling ``.yaml``."""
    data = load_checkpoint(checkpoint)
    data.pop('optimizer', None)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + '.tmp')
    torch.save(data, tmp)
    tmp.replace(out)
    model, architecture, training = stored_sections(data)
    side = {
        'model': model,
        'architecture': architecture,
        'training': training,
        'preprocess': data['preprocess_config'],
        'iteration': data['iteration'],
        'meta': data['meta'],
    }
    out.with_suffix('.yaml').write_text(yaml.safe_dump(side, sort_keys=False))
    return out

"""A trained checkpoint records its run: the flags the configs do not hold reach the shipped
weights' ``.yaml`` through ``export_weights`` (where it started, its budget, schedule and seed)."""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).parent))
from test_train_ddp import TINY, TRAINING, _toy_cache, _train  # noqa: E402

from relato_lab.checkpoints import export_weights, load_checkpoint  # noqa: E402


def test_the_run_reaches_the_exported_yaml(tmp_path: Path) -> None:
    data, config = tmp_path / 'cache.npz', tmp_path / 'tiny.yaml'
    _toy_cache(data)
    config.write_text(yaml.safe_dump({'model': TINY, 'training': TRAINING}))
    _train([sys.executable], tmp_path / 'run', data, config)
    run = load_checkpoint(tmp_path / 'run' / 'last.pt')['meta']['run']
    assert run['iters'] == 3 and run['seed'] == 0 and run['val_data'] == str(data)
    assert run['trajectories'] == str(data.parent) and 'init' not in run  # unset: not recorded
    out = export_weights(tmp_path / 'run' / 'last.pt', tmp_path / 'w' / 'net.pt')
    side = yaml.safe_load(out.with_suffix('.yaml').read_text())
    assert side['meta']['run'] == run and side['meta']['data'] == [str(data)]
    assert 'optimizer' not in load_checkpoint(out)

"""The config's sections: their lifetimes, sizes, the layouts of before, and the stage registry."""

from __future__ import annotations

import ast
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from relato_core.config import (
    MOVED,
    ArchitectureConfig,
    ModelConfig,
    RelatoConfig,
    flatten,
    lifetime,
    split_model,
)
from relato_core.errors import ConfigError
from relato_core.model.inference import default_weights_path, load_network
from relato_core.model.serialization import configs_of, load_checkpoint, save_checkpoint
from relato_core.stage_registry import COARSE_ABILITIES, FALLBACK_NAMES, REFINER_NAMES
from relato_lab.train_config import TrainingConfig, read_training_yaml

ROOT = Path(__file__).resolve().parents[2]


def _classes() -> list[type]:
    cfg = RelatoConfig()
    return [type(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)] + [TrainingConfig]


def test_no_config_section_has_more_than_25_fields():
    sizes = {cls.__name__: len(dataclasses.fields(cls)) for cls in _classes()}
    assert max(sizes.values()) <= 25, sizes


def test_every_field_has_one_lifetime():
    """Architecture (checkpoint), training (relato_lab) or run time: told by the section."""
    assert lifetime('architecture') == 'architecture' and lifetime('model') == 'runtime'
    assert TrainingConfig.LIFETIME == 'training'
    names = [
        {f.name for f in dataclasses.fields(c)}
        for c in (ArchitectureConfig, ModelConfig, TrainingConfig)
    ]
    assert not (names[0] & names[1] or names[0] & names[2] or names[1] & names[2])
    params = flatten(RelatoConfig())
    assert not any(n.startswith('architecture.') for n in params)
    assert {'model.threads', 'model.variant', 'model.weights', 'model.top_k'} <= set(params)


def test_validation_imports_no_stage_and_no_heavy_library():
    code = (
        'import sys, json\n'
        'from relato_core.config import RelatoConfig\n'
        "RelatoConfig.from_dict({'pipeline': {'coarse': 'fpfh', 'refine': 'none'}})\n"
        'print(json.dumps(sorted(sys.modules)))\n'
    )
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    loaded = json.loads(out.stdout)
    assert not [m for m in loaded if m.startswith('relato_core.stages')]
    assert not {'torch', 'small_gicp', 'open3d', 'numpy'} & set(loaded)


def test_the_registry_names_the_factories_and_their_abilities():
    from relato_core.stages import COARSE, FALLBACKS, REFINERS, get_coarse

    assert list(COARSE) == list(COARSE_ABILITIES)
    assert list(REFINERS) == list(REFINER_NAMES)
    assert list(FALLBACKS) == list(FALLBACK_NAMES)
    for name, abilities in COARSE_ABILITIES.items():
        cfg = RelatoConfig().replace('pipeline', coarse=name)
        assert get_coarse(cfg, lambda: None).abilities == abilities, name
    assert COARSE_ABILITIES['network'].needs_network
    assert not COARSE_ABILITIES['fpfh'].accepts_seed and not COARSE_ABILITIES['none'].estimates
    with pytest.raises(ConfigError, match=r'pipeline.coarse: network\|fpfh\|none'):
        RelatoConfig.from_dict({'pipeline': {'coarse': 'magic'}})


def _source_files() -> list[Path]:
    return [
        p
        for top in ('relato_core', 'relato_ros', 'relato_lab', 'tools')
        for p in sorted((ROOT / top).rglob('*.py'))
    ]


def test_no_capability_probe_in_the_registrar_and_no_coarse_name_tests():
    tree = ast.parse((ROOT / 'relato_core' / 'registrar.py').read_text())
    calls = [
        n.func.id
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
    ]
    assert 'hasattr' not in calls and 'getattr' not in calls
    offenders = []
    for path in _source_files():
        if path.name == 'stage_registry.py':
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Compare):
                continue
            sides = [node.left, *node.comparators]
            if any(isinstance(s, ast.Attribute) and s.attr == 'coarse' for s in sides) and any(
                isinstance(s, ast.Constant) and s.value in COARSE_ABILITIES for s in sides
            ):
                offenders.append(f'{path.relative_to(ROOT)}:{node.lineno}')
    assert not offenders


def test_a_flat_model_section_of_before_is_read_into_its_sections():
    cfg = RelatoConfig.from_dict(
        {'model': {'variant': 'paper', 'widths': [16, 16, 16], 'similarity': 'dot'}}
    )
    assert cfg.model.variant == 'paper'
    assert cfg.architecture.widths == [16, 16, 16] and cfg.architecture.similarity == 'dot'
    with pytest.raises(ConfigError, match=r"'model' and 'architecture' disagree on \['widths'\]"):
        RelatoConfig.from_dict({'model': {'widths': [16]}, 'architecture': {'widths': [32]}})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) in 'model': \['lr'\].*'training'"):
        RelatoConfig.from_dict({'model': {'lr': 1e-3}})


def test_every_moved_pipeline_field_names_where_it_is_now():
    now = flatten(RelatoConfig())
    assert all(new in now for new in MOVED.values())
    # and none is left behind under its old name (sections split off the pipeline may have
    # gained fields since: verify.adaptive, ... are new, not moved)
    assert not set(MOVED) & set(now)
    with pytest.raises(ConfigError, match=r'moved: pipeline.min_fitness -> verify.min_fitness'):
        RelatoConfig.from_dict({'pipeline': {'min_fitness': 0.4}})


@pytest.mark.parametrize('variant', ['yaw', 'paper'])
def test_shipped_weights_of_either_layout_load_and_round_trip_bit_identically(
    variant: str, tmp_path: Path
) -> None:
    path = default_weights_path(variant)
    data = load_checkpoint(path)
    # paper: the flat layout of before (read by field name); yaw: re-shipped later in
    # today's sections
    flat = 'architecture_config' not in data
    assert flat == (variant == 'paper')
    stored = configs_of(data)
    if flat:
        model, arch, training = split_model(data['model_config'])
        defaults = dataclasses.asdict(ArchitectureConfig())
        assert dataclasses.asdict(stored.architecture) == {**defaults, **arch}
        assert set(training) == set(stored.training)
    else:
        assert dataclasses.asdict(stored.architecture) == data['architecture_config']
    TrainingConfig.from_dict(stored.training)  # the rest is training, and valid
    net, loaded_arch = load_network(ModelConfig(variant=variant))
    assert loaded_arch == stored.architecture
    again = save_checkpoint(tmp_path / 'w.pt', net, net.model_cfg, stored.preprocess, 1)
    net2, arch2 = load_network(ModelConfig(variant=variant, weights=str(again)))
    assert arch2 == loaded_arch and 'architecture_config' in load_checkpoint(again)
    rng = np.random.default_rng(0)
    cloud = torch.from_numpy(rng.uniform(-20, 20, (1, 1024, 3)).astype(np.float32))
    with torch.inference_mode():
        a, b = net(cloud, cloud.flip(1)), net2(cloud, cloud.flip(1))
    for key in ('coarse', 'refined'):
        assert torch.equal(a[key], b[key]), key


def test_training_yaml_of_either_layout(tmp_path: Path) -> None:
    old = tmp_path / 'old.yaml'
    old.write_text('model: {widths: [16, 16, 24], top_k: 32, lr: 0.001, adam_eps: 1.0e-6}\n')
    new = tmp_path / 'new.yaml'
    new.write_text(
        'model: {top_k: 32}\narchitecture: {widths: [16, 16, 24]}\n'
        'training: {lr: 0.001, adam_eps: 1.0e-6}\n'
    )
    a, b = read_training_yaml(old), read_training_yaml(new)
    assert a == b
    cfg, training = a
    assert cfg.architecture.widths == [16, 16, 24] and cfg.model.top_k == 32
    assert training.lr == 1e-3 and training.adam_eps == 1e-6
    bad = tmp_path / 'bad.yaml'
    bad.write_text('model: {lr: 0.001}\ntraining: {lr: 0.01}\n')
    with pytest.raises(ConfigError, match=r"'model' and 'training' disagree on \['lr'\]"):
        read_training_yaml(bad)
    bad.write_text('training: {bogus: 1}\n')
    with pytest.raises(ConfigError, match=r"unknown key\(s\) in 'training': \['bogus'\]"):
        read_training_yaml(bad)


def test_replace_names_an_unknown_section_or_field() -> None:
    with pytest.raises(ConfigError, match="unknown config section 'verfy'"):
        RelatoConfig().replace('verfy', min_fitness=0.2)
    with pytest.raises(ConfigError, match='bogus'):
        RelatoConfig().replace('verify', bogus=1)
    assert RelatoConfig().replace('verify', min_fitness=0.2).verify.min_fitness == 0.2

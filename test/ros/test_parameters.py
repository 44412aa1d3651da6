"""ROS parameters derived from the typed config: names, defaults, overrides, validation."""

from __future__ import annotations

import importlib.util
import os
import random
from pathlib import Path

import pytest
import yaml

from relato_core.config import RelatoConfig, flatten, load_config
from relato_core.errors import ConfigError
from relato_ros.parameters import (
    apply_changes,
    changed_sections,
    config_from_flat,
    parameter_specs,
    parameter_table,
    params_yaml,
)

ROOT = Path(__file__).resolve().parents[2]
os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(101, 200)))


def test_specs_are_exactly_the_config_fields():
    names = [s.name for s in parameter_specs()]
    assert names == list(flatten(RelatoConfig()))
    assert {'node.odom_frame', 'verify.min_fitness', 'model.variant'} <= set(names)
    defaults = flatten(RelatoConfig())
    for spec in parameter_specs():
        assert spec.default == defaults[spec.name]
        assert spec.type_name in ('bool', 'int', 'float', 'str', 'list[int]', 'list[float]')
    # every node parameter has a description read from the comment in config.py
    for spec in parameter_specs():
        if spec.name.startswith('node.'):
            assert spec.description, spec.name


def test_architecture_and_training_settings_are_not_node_parameters():
    names = {s.name for s in parameter_specs()}
    assert 'model.top_k' in names and 'model.weights' in names
    assert not {n for n in names if n.startswith('architecture.')}
    assert not {'model.widths', 'model.temperature', 'model.lr', 'model.train_noise'} & names
    cfg = RelatoConfig().validate()
    with pytest.raises(ConfigError, match=r"unknown parameter 'model.lr' \(training settings"):
        apply_changes(cfg, {'model.lr': 1e-3})
    with pytest.raises(ConfigError, match=r'model.widths is not a node parameter \(architecture'):
        apply_changes(cfg, {'model.widths': [16, 16, 16]})
    with pytest.raises(ConfigError, match=r'architecture.widths is not a node parameter'):
        apply_changes(cfg, {'architecture.widths': [16, 16, 16]})


def test_a_parameter_of_before_names_its_new_section():
    cfg = RelatoConfig().validate()
    with pytest.raises(ConfigError, match=r"'pipeline.min_fitness' \(now verify.min_fitness\)"):
        apply_changes(cfg, {'pipeline.min_fitness': 0.5})
    assert apply_changes(cfg, {'pipeline.coarse': 'fpfh'}).pipeline.coarse == 'fpfh'


def test_parameter_table_lists_every_parameter():
    table = parameter_table()
    for name in flatten(RelatoConfig()):
        assert f'`{name}`' in table
    assert "`node.odom_frame` | str | `'odom'`" in table


def test_apply_changes_validates_the_whole_config():
    cfg = RelatoConfig().validate()
    new = apply_changes(cfg, {'verify.min_fitness': 0.5, 'node.max_scan_age': 2})
    assert new.verify.min_fitness == 0.5
    assert new.node.max_scan_age == 2.0 and isinstance(new.node.max_scan_age, float)
    assert changed_sections(cfg, new) == {'verify', 'node'}
    assert apply_changes(cfg, {'use_sim_time': True}) == cfg  # not ours: ignored
    with pytest.raises(ConfigError, match='min_fitness must be in'):
        apply_changes(cfg, {'verify.min_fitness': 2.0})
    with pytest.raises(ConfigError, match='odom_frame must differ'):
        apply_changes(cfg, {'node.base_frame': 'odom'})
    with pytest.raises(ConfigError, match='must be a number'):
        apply_changes(cfg, {'node.max_scan_age': 'soon'})
    with pytest.raises(ConfigError, match='true or false'):
        apply_changes(cfg, {'node.publish_tf': 1})
    with pytest.raises(ConfigError, match='sensor_extrinsic'):
        apply_changes(cfg, {'node.sensor_extrinsic': [0.0, 1.0]})
    with pytest.raises(ConfigError, match='unknown parameter'):
        apply_changes(cfg, {'node.no_such_thing': 1})
    with pytest.raises(ConfigError, match='cannot be unset'):
        apply_changes(cfg, {'node.odom_frame': None})
    with pytest.raises(ConfigError, match='unknown parameter'):
        config_from_flat({'nosection': 1})


def test_shipped_yaml_is_generated_from_the_config():
    """The params file restates no default by hand: it is ``params_yaml()``, and reads back as
    the default config (regenerate: python -m relato_ros.parameters --yaml > config/...)."""
    path = ROOT / 'config' / 'registration_node.yaml'
    assert path.read_text() == params_yaml(), 'regenerate config/registration_node.yaml'
    assert load_config(path) == RelatoConfig().validate()
    changed = RelatoConfig().replace('node', odom_frame='odom_x', sensor_extrinsic=[1.0] * 6)
    text = params_yaml().replace('odom_frame: odom', 'odom_frame: odom_x')
    text = text.replace('[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]', '[1.0, 1.0, 1.0, 1.0, 1.0, 1.0]')
    values = yaml.safe_load(text)['registration_node']['ros__parameters']
    assert RelatoConfig.from_dict(values) == changed


@pytest.fixture
def ros_context():
    rclpy = pytest.importorskip('rclpy')
    contexts = []

    def make(args: list[str] | None = None):
        ctx = rclpy.Context()
        rclpy.init(args=args, context=ctx)
        contexts.append(ctx)
        return ctx

    yield make
    for ctx in contexts:
        rclpy.try_shutdown(context=ctx)


def _declared(ctx, **kwargs) -> tuple[RelatoConfig, object]:
    from rclpy.node import Node

    from relato_ros.parameters import declare_config_parameters

    node = Node('registration_node', context=ctx, **kwargs)
    try:
        return declare_config_parameters(node), node
    except Exception:
        node.destroy_node()
        raise


def test_declared_on_a_real_node_with_descriptors(ros_context):
    from rclpy.parameter import Parameter

    ctx = ros_context()
    cfg, node = _declared(
        ctx,
        parameter_overrides=[
            Parameter('node.odom_frame', value='world_odom'),
            Parameter('node.max_scan_age', value=3),  # an integer for a float field
            Parameter('node.sensor_extrinsic', value=[1.0, 0.0, 1.5, 0.0, 0.0, 0.5]),
        ],
    )
    try:
        assert cfg.node.odom_frame == 'world_odom'
        assert cfg.node.max_scan_age == 3.0
        assert cfg.node.sensor_extrinsic == [1.0, 0.0, 1.5, 0.0, 0.0, 0.5]
        assert cfg.pipeline == RelatoConfig().pipeline
        (descriptor,) = node.describe_parameters(['verify.min_fitness'])
        assert descriptor.description.startswith('(float)')
        assert node.get_parameter('model.variant').value == RelatoConfig().model.variant
    finally:
        node.destroy_node()


def test_invalid_override_is_a_config_error(ros_context):
    from rclpy.parameter import Parameter

    ctx = ros_context()
    with pytest.raises(ConfigError, match='on_failure'):
        _declared(ctx, parameter_overrides=[Parameter('node.on_failure', value='explode')])


def test_params_file_overrides(ros_context, tmp_path):
    path = tmp_path / 'params.yaml'
    path.write_text(
        'registration_node:\n'
        '  ros__parameters:\n'
        '    node: {odom_frame: my_odom, base_frame: my_base, on_failure: constant_velocity,\n'
        '           sensor_extrinsic: [0, 0, 1, 0, 0, 0]}\n'
        '    pipeline: {coarse: fpfh}\n'
        '    verify: {min_fitness: 0.4}\n'
    )
    ctx = ros_context(['--ros-args', '--params-file', str(path)])
    cfg, node = _declared(ctx)
    try:
        assert (cfg.node.odom_frame, cfg.node.base_frame) == ('my_odom', 'my_base')
        assert cfg.node.on_failure == 'constant_velocity'
        assert cfg.node.sensor_extrinsic == [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
        assert cfg.verify.min_fitness == 0.4 and cfg.pipeline.coarse == 'fpfh'
    finally:
        node.destroy_node()


def test_launch_file_imports_where_launch_is_installed():
    if not all(importlib.util.find_spec(name) for name in ('launch', 'launch_ros')):
        pytest.skip('the ROS 2 `launch`/`launch_ros` packages are not installed (not on PyPI)')
    spec = importlib.util.spec_from_file_location(
        'registration_launch', ROOT / 'launch' / 'registration.launch.py'
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert callable(module.generate_launch_description)

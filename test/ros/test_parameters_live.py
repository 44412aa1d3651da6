"""Every run-time parameter set on a live registration_node takes effect, or is refused with why.

One node (the network as the global stage, the cross-check on a thread), every parameter of
every section set to another valid value in turn: the components that read its section
(declared by their factories, checked against what they really read in
``test/core/test_stage_reads.py``) are new objects built from the new value, the others are
kept; the ``node`` section reaches the odometry and the ROS interfaces in place. Then the
value is set back. Unknown names are refused with the closest valid one, in process and through
the parameter service (``ros2 param set``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import pytest

pytest.importorskip('rclpy')

from node_testing import WAIT_S, running_node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.odometry import (  # noqa: E402
    TrackingOdometry,
    crosscheck_config,
    get_crosscheck,
    get_odometry,
    get_tracking,
    global_config,
)
from relato_core.registrar import Network  # noqa: E402
from relato_core.stage_registry import sections_read  # noqa: E402
from relato_ros.parameters import apply_changes, parameter_specs  # noqa: E402
from relato_ros.rebuild import build_registrars  # noqa: E402

PARAMS = {
    'tracking.crosscheck_process': False,  # a thread: no child process to start per change
    'pipeline.parallel_prepare': False,
}
# another valid value for each text parameter (a new one fails the test until it has one)
TEXT_VALUES = {
    'preprocess.fps': 'exact',
    'preprocess.ground': 'keep',
    'model.variant': 'paper',
    'model.weights': 'none',
    'model.device': 'cuda',  # refused where torch has no CUDA: 'the pipeline cannot be built'
    'model.engine': 'compile',
    'pipeline.coarse': 'fpfh',
    'pipeline.refine': 'point_to_plane',
    'pipeline.fallback': 'none',
    'deskew.source': 'azimuth',
    'node.odom_frame': 'odom_changed',
    'node.base_frame': 'base_changed',
    'node.on_failure': 'constant_velocity',
    'map.path': 'other.npz',
    'map.frame': 'map_changed',
}
# refusals that say why the value cannot take effect while the node runs
REFUSED = {
    'pipeline.keep_heap': 'cannot change at run time',
    'model.device': 'the pipeline cannot be built',
}


def _other_value(name: str, value: Any) -> Any:
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return round(value * 1.1, 6) if value else 0.1
    if isinstance(value, list):
        return [v + 1 if isinstance(v, int) else v + 0.1 for v in value]
    assert name in TEXT_VALUES, f'give {name} another value in TEXT_VALUES'
    return TEXT_VALUES[name]


def _parts(node: Any) -> dict[str, Any]:
    """The components the node runs with now (read, never touched)."""
    odometry = node._odometry  # noqa: SLF001 - what the worker uses is what is checked
    checker = odometry.checker
    return {
        'odometry': odometry,
        'tracker': odometry.tracker,
        'registrar': odometry.registrar,
        'network': odometry.registrar.network,
        'service': node._service_registrar,  # noqa: SLF001
        'crosscheck': None if checker is None else checker.registrar,
    }


def _wait_applied(node: Any, before: int) -> None:
    deadline = time.monotonic() + WAIT_S
    while node.stats.snapshot_counts()['parameter_changes'] <= before:
        assert time.monotonic() < deadline, 'the change was never applied by the worker'
        time.sleep(0.01)


def _section(cfg: RelatoConfig, section: str) -> dict[str, Any]:
    return dataclasses.asdict(getattr(cfg, section))


def _check_applied(node: Any, old: dict[str, Any], sections: set[str], cfg: RelatoConfig) -> None:
    """Each component reading one of ``sections`` is new and built from ``cfg``; the rest are
    kept as they were."""
    new = _parts(node)
    rebuilt = {
        'registrar': sections_read(build_registrars),
        'service': sections_read(build_registrars),
        'network': sections_read(Network),
        'odometry': sections_read(get_odometry) - sections_read(TrackingOdometry.reconfigure),
        'tracker': sections_read(get_tracking),
        'crosscheck': sections_read(get_crosscheck),
    }
    for name, reads in rebuilt.items():
        if old[name] is None or new[name] is None:
            continue
        assert (new[name] is not old[name]) == bool(sections & reads), (name, sections)
    expected = {
        'registrar': global_config(cfg),
        'service': cfg,
        'network': global_config(cfg),
        'crosscheck': None if new['crosscheck'] is None else crosscheck_config(cfg),
    }
    for name, want in expected.items():
        for section in sections & rebuilt[name] if want is not None else ():
            assert _section(new[name].config, section) == _section(want, section), name
    odometry = new['odometry']
    assert odometry.config == cfg.tracking and odometry.tracker.config == cfg.tracking
    assert odometry.compensator.config == cfg.deskew
    assert odometry._cfg == cfg.node  # noqa: SLF001 - the failure policy it applies
    assert node.config == cfg


def _check_ros_interfaces(node: Any, cfg: RelatoConfig) -> None:
    sub = node._points_sub  # noqa: SLF001
    assert sub.qos_profile.depth == cfg.node.queue_depth
    reliable = sub.qos_profile.reliability.name == 'RELIABLE'
    assert reliable == cfg.node.reliable_qos
    timer = node._diag_timer  # noqa: SLF001
    assert timer.timer_period_ns == int(round(cfg.node.diagnostics_period * 1e9))


@pytest.fixture(scope='module')
def live():
    with running_node(PARAMS) as system:
        yield system.node


def _set(node: Any, **values: Any) -> Any:
    """Sets ``values`` (``section__field=value``) at once; waits until the worker applied them."""
    before = node.stats.snapshot_counts()['parameter_changes']
    params = [Parameter(k.replace('__', '.'), value=v) for k, v in values.items()]
    result = node.set_parameters_atomically(params)
    if result.successful:
        _wait_applied(node, before)
    return result


def _kw(**values: Any) -> dict[str, Any]:
    return {k.replace('.', '__'): v for k, v in values.items()}


def _try_one(node: Any, name: str, value: Any, extra: dict[str, Any]) -> Any:
    """Sets ``name`` (with ``extra``), checks its effect and sets everything back; returns the
    refusal when it was refused."""
    changes = {name: value, **extra}
    current = {n: node.get_parameter(n).value for n in changes}
    before = node.config
    cfg = apply_changes(before, changes)  # a valid change (else: fix _other_value)
    old = _parts(node)
    result = _set(node, **_kw(**changes))
    sections = {n.split('.')[0] for n in changes}
    if not result.successful:
        assert node.config == before and _parts(node)['registrar'] is old['registrar']
        return result
    _check_applied(node, old, sections, cfg)
    _check_ros_interfaces(node, cfg)
    back = _parts(node)
    assert _set(node, **_kw(**current)).successful, name
    _check_applied(node, back, sections, before)
    return None


def test_every_parameter_takes_effect_or_is_refused_with_why(live):
    applied, refused = [], []
    for spec in parameter_specs():
        value = _other_value(spec.name, live.get_parameter(spec.name).value)
        refusal = _try_one(live, spec.name, value, {})
        if refusal is not None and 'was trained on other input clouds' in refusal.reason:
            # the shipped weights refuse another preprocessing: with an untrained network the
            # same change is taken (and shows its effect)
            refusal = _try_one(live, spec.name, value, {'model.weights': 'none'})
        if refusal is None:
            applied.append(spec.name)
            continue
        if spec.name.startswith('map.'):  # the map is loaded at start: restart with it
            assert 'the map is loaded and set up at start' in refusal.reason, refusal.reason
            refused.append(spec.name)
            continue
        assert spec.name in REFUSED, f'{spec.name}={value!r} refused: {refusal.reason}'
        assert REFUSED[spec.name] in refusal.reason, refusal.reason
        refused.append(spec.name)
    assert len(applied) + len(refused) == len(parameter_specs())
    assert 'pipeline.keep_heap' in refused and 'map.path' in refused
    sections = {name.split('.')[0] for name in applied}
    # every section but the map (loaded at start, every change refused) has changes applied
    assert sections == {s.name.split('.')[0] for s in parameter_specs()} - {'map'}


def test_process_wide_caps_cannot_be_lifted_at_run_time(live):
    for name in ('pipeline.blas_threads', 'model.threads'):
        (result,) = live.set_parameters([Parameter(name, value=0)])
        assert not result.successful and 'cannot change at run time' in result.reason, name
        assert name in result.reason


def test_unknown_names_are_refused_with_the_closest(live):
    (result,) = live.set_parameters([Parameter('deskew.enable', value=False)])
    assert not result.successful
    assert result.reason == "unknown parameter 'deskew.enable'; did you mean 'deskew.enabled'?"
    assert live.config.deskew.enabled is True
    (result,) = live.set_parameters([Parameter('tracking.voxelsize', value=0.5)])
    assert "did you mean 'tracking.voxel_size'?" in result.reason
    (result,) = live.set_parameters([Parameter('nonsense', value=1)])
    assert not result.successful and "unknown parameter 'nonsense'" in result.reason
    assert not live.has_parameter('nonsense')


def test_ros2_param_set_of_an_unknown_name_says_the_closest(live):
    """Through the parameter service, as ``ros2 param set`` calls it."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter_client import AsyncParameterClient

    client_node = Node('relato_param_client', context=live.context)
    executor = SingleThreadedExecutor(context=live.context)
    executor.add_node(client_node)
    try:
        client = AsyncParameterClient(client_node, live.get_fully_qualified_name())
        assert client.wait_for_services(timeout_sec=20.0)
        future = client.set_parameters([Parameter('deskew.enable', value=False)])
        executor.spin_until_future_complete(future, timeout_sec=WAIT_S)
        (result,) = future.result().results
        assert not result.successful
        assert "did you mean 'deskew.enabled'?" in result.reason
    finally:
        executor.shutdown()
        client_node.destroy_node()

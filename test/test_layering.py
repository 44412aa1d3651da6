"""The layers hold: relato_core is the runtime only, the node loads no lab module.

Checked in a fresh interpreter per import (``sys.modules`` of a subprocess), so that what this
test process has already imported cannot hide a dependency.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

FORBIDDEN_IN_CORE = ('relato_lab', 'relato_ros', 'rosbags', 'matplotlib', 'rclpy')
FORBIDDEN_IN_NODE = ('relato_lab', 'rosbags', 'matplotlib')


def _loaded(statement: str) -> list[str]:
    code = f'import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))'
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, timeout=300, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _hits(modules: list[str], forbidden: tuple[str, ...]) -> list[str]:
    return [m for m in modules if m.split('.')[0] in forbidden]


CORE_MODULES = [
    'relato_core',
    'relato_core.registrar',
    'relato_core.stages',
    'relato_core.odometry',
    'relato_core.model.inference',
    'relato_core.pointcloud2',
    'relato_core.classical',
    'relato_core.config',
]


def test_core_imports_no_lab_ros_rosbags_or_matplotlib() -> None:
    statement = '\n'.join(f'import {module}' for module in CORE_MODULES)
    assert _hits(_loaded(statement), FORBIDDEN_IN_CORE) == []


def test_core_registrar_runs_without_lab() -> None:
    statement = (
        'import numpy as np\n'
        'from relato_core.config import RelatoConfig\n'
        'from relato_core.registrar import Registrar\n'
        'rng = np.random.default_rng(0)\n'
        'cloud = rng.uniform(-20, 20, (3000, 3))\n'
        "cfg = RelatoConfig.from_dict({'pipeline': {'coarse': 'fpfh'}})\n"
        'Registrar(cfg).register(cloud, cloud)'
    )
    assert _hits(_loaded(statement), FORBIDDEN_IN_CORE) == []


@pytest.mark.ros
def test_node_loads_no_lab_rosbags_or_matplotlib() -> None:
    pytest.importorskip('rclpy')
    assert _hits(_loaded('import relato_ros.node'), FORBIDDEN_IN_NODE) == []


def test_the_check_can_fail() -> None:
    assert _hits(_loaded('import relato_lab.benchmark'), ('relato_lab',)) != []

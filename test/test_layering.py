"""The layers hold: relato_core is the runtime only, relato_ros is the node only.

Two checks:

* **Static** (``ast``): every ``import`` / ``from ... import`` of every module of a package,
  wherever it is written (module level, inside a function, under ``try``, behind
  ``TYPE_CHECKING``), and every ``importlib.import_module('...')`` / ``__import__('...')`` with
  a literal name. A lazy import is still a dependency: this is what the fresh-interpreter
  check below cannot see.
* **At run time**: ``sys.modules`` of a fresh interpreter per import, so that what this test
  process has already imported cannot hide a dependency.

The layers: ``relato_core`` imports no ROS (rclpy, message packages, tf2, ament), no bag
(rosbags, mcap), no plotting (matplotlib) and neither ``relato_ros`` nor ``relato_lab``;
``relato_ros`` imports neither ``relato_lab`` nor matplotlib (nor a bag library: recording and
replaying bags is lab tooling). ``relato_lab`` may import both.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROS_MESSAGE_PACKAGES = (
    'sensor_msgs',
    'std_msgs',
    'builtin_interfaces',
    'geometry_msgs',
    'nav_msgs',
    'tf2_msgs',
    'diagnostic_msgs',
    'std_srvs',
    'rcl_interfaces',
    'relato_interfaces',
)
ROS = ('rclpy', 'tf2_ros', 'ament_index_python', *ROS_MESSAGE_PACKAGES)
ROS_PREFIXES = ('rosidl_', 'rcl_', 'rmw_')  # generated-code and middleware packages
BAGS = ('rosbags', 'mcap', 'mcap_ros2')
FORBIDDEN_IN_CORE = (*ROS, *BAGS, 'matplotlib', 'relato_ros', 'relato_lab')
FORBIDDEN_IN_NODE = ('relato_lab', 'matplotlib', *BAGS)


def _forbidden(top: str, forbidden: tuple[str, ...]) -> bool:
    if top in forbidden:
        return True
    return 'rclpy' in forbidden and top.startswith(ROS_PREFIXES)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in ``source``, lazy ones included.

    Args:
        source: the module's text.
        module: its dotted name (resolves relative imports).
        is_package: ``source`` is a package's ``__init__`` (``from . import x`` is inside it).
    """
    package = module.split('.') if is_package else module.split('.')[:-1]
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = '.'.join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ''
            found.append((node.lineno, name))
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, 'id', '')
            first = node.args[0]
            literal = isinstance(first, ast.Constant) and isinstance(first.value, str)
            if called in ('import_module', '__import__') and literal:
                found.append((node.lineno, first.value))
    return sorted(found)


def violations(package: str, forbidden: tuple[str, ...]) -> list[str]:
    """``file:line imports name`` for each forbidden import in the package's modules."""
    hits = []
    for path in sorted((ROOT / package).rglob('*.py')):
        module = _module_name(path)
        source = path.read_text(encoding='utf-8')
        for line, name in imports_of(source, module, path.name == '__init__.py'):
            if _forbidden(name.split('.')[0], forbidden):
                hits.append(f'{path.relative_to(ROOT)}:{line} imports {name}')
    return hits


def test_core_imports_no_ros_bag_plotting_or_upper_layer_anywhere() -> None:
    assert violations('relato_core', FORBIDDEN_IN_CORE) == []


def test_node_package_imports_no_lab_plotting_or_bags_anywhere() -> None:
    assert violations('relato_ros', FORBIDDEN_IN_NODE) == []


def test_the_scan_sees_lazy_relative_and_dynamic_imports() -> None:
    source = (
        'import numpy as np\n'
        'def f():\n'
        '    from sensor_msgs.msg import PointCloud2\n'
        '    try:\n'
        '        import matplotlib.pyplot as plt\n'
        '    except ImportError:\n'
        '        pass\n'
        'class C:\n'
        '    def g(self):\n'
        '        from ..lab import x\n'
        '        from . import sibling\n'
        "        importlib.import_module('rosbags.rosbag2')\n"
        "        __import__('rosidl_runtime_py')\n"
    )
    assert imports_of(source, 'relato_core.sub.mod') == [
        (1, 'numpy'),
        (3, 'sensor_msgs.msg'),
        (5, 'matplotlib.pyplot'),
        (10, 'relato_core.lab'),
        (11, 'relato_core.sub'),
        (12, 'rosbags.rosbag2'),
        (13, 'rosidl_runtime_py'),
    ]
    found = imports_of(source, 'relato_core.sub.mod')
    tops = {name.split('.')[0] for _line, name in found}
    assert {t for t in tops if _forbidden(t, FORBIDDEN_IN_CORE)} == {
        'sensor_msgs',
        'matplotlib',
        'rosbags',
        'rosidl_runtime_py',
    }
    assert imports_of('from . import x\n', 'relato_lab.replay', is_package=True) == [
        (1, 'relato_lab.replay')
    ]


def _loaded(statement: str) -> list[str]:
    code = f'import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))'
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, timeout=300, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _hits(modules: list[str], forbidden: tuple[str, ...]) -> list[str]:
    return [m for m in modules if _forbidden(m.split('.')[0], forbidden)]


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


def test_core_loads_no_ros_bag_plotting_or_upper_layer() -> None:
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
def test_node_loads_no_lab_bags_or_matplotlib() -> None:
    pytest.importorskip('rclpy')
    statement = (
        'import numpy as np\n'
        'import relato_ros.node\n'
        'from relato_ros.pointcloud import cloud_to_numpy, numpy_to_cloud\n'
        "cloud_to_numpy(numpy_to_cloud(np.ones((5, 3)), frame_id='f', stamp_ns=1))"
    )
    assert _hits(_loaded(statement), FORBIDDEN_IN_NODE) == []


def test_the_check_can_fail() -> None:
    assert _hits(_loaded('import relato_lab.benchmark'), ('relato_lab',)) != []
    hits = _hits(['numpy', 'rclpy.node', 'rosidl_parser'], FORBIDDEN_IN_CORE)
    assert hits == ['rclpy.node', 'rosidl_parser']

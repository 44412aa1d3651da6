"""The environment the ``relato`` commands that start ROS need, set up from the checkout itself.

``tools/env.sh`` gives a shell the venv, the colcon overlay in ``install/`` (``relato_ros``,
``relato_interfaces``: ``AMENT_PREFIX_PATH``, ``PYTHONPATH``, ``LD_LIBRARY_PATH``), the venv's
ament index (rclpy from PyPI wheels) and the big shared-memory Fast DDS profile
(``config/fastdds_big_shm.xml``). ``.venv/bin/relato`` run without it calls
:func:`ensure_ros_environment`: when something is missing it sources ``tools/env.sh`` in a
bash, takes the environment it gives, and re-executes the same command line in it (the dynamic
loader reads ``LD_LIBRARY_PATH`` only at start, so setting ``os.environ`` would not be enough).
When even that does not give a usable overlay, it raises :class:`EnvironmentSetupError` with
the one thing to run. Nothing here imports rclpy.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

from relato_core.errors import RelatoError

__all__ = [
    'EnvironmentSetupError',
    'ROOT',
    'ensure_ros_environment',
    'missing',
    'sourced_environment',
]

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('relato_ros', 'relato_interfaces')
# set in the re-executed process: a second attempt means the set-up itself is incomplete
_MARK = 'RELATO_ENV_BOOTSTRAPPED'


class EnvironmentSetupError(RelatoError):
    """The ROS environment cannot be set up from this checkout; the message says what to run."""


def _indexed(prefixes: str, package: str) -> bool:
    marker = Path('share', 'ament_index', 'resource_index', 'packages', package)
    return any((Path(p) / marker).is_file() for p in prefixes.split(os.pathsep) if p)


def missing(env: Mapping[str, str] | None = None) -> list[str]:
    """What ``env`` (default: this process's) lacks for starting the node; empty when ready."""
    env = os.environ if env is None else env
    prefixes = env.get('AMENT_PREFIX_PATH', '')
    gaps = [f'{p} in AMENT_PREFIX_PATH' for p in PACKAGES if not _indexed(prefixes, p)]
    if not _indexed(prefixes, 'rclpy') and not _indexed(prefixes, 'rcl_interfaces'):
        gaps.append('the venv (rclpy) in AMENT_PREFIX_PATH')
    if not env.get('FASTRTPS_DEFAULT_PROFILES_FILE'):
        gaps.append('FASTRTPS_DEFAULT_PROFILES_FILE')
    return gaps


def sourced_environment(root: Path | None = None) -> dict[str, str]:
    """The environment of a bash that sourced ``root/tools/env.sh`` (default: this checkout).

    Raises:
        EnvironmentSetupError: no ``install/`` overlay, or sourcing failed.
    """
    root = ROOT if root is None else root
    env_sh, setup = root / 'tools' / 'env.sh', root / 'install' / 'setup.bash'
    if not setup.is_file():
        raise EnvironmentSetupError(
            f'the ROS overlay is not built ({setup} missing): run tools/setup.sh'
        )
    try:
        out = subprocess.run(
            ['bash', '-c', 'source "$1" >/dev/null 2>&1 && env -0', 'relato', str(env_sh)],
            capture_output=True,
            check=True,
            timeout=60,
        ).stdout
    except (OSError, subprocess.SubprocessError) as err:
        raise EnvironmentSetupError(
            f'cannot source {env_sh} ({err}): run `source tools/env.sh` yourself'
        ) from err
    pairs = (item.split(b'=', 1) for item in out.split(b'\0') if b'=' in item)
    return {k.decode(errors='replace'): v.decode(errors='replace') for k, v in pairs}


def ensure_ros_environment(reexec: bool = True) -> None:
    """Returns when this process can start the node; otherwise re-executes it in one that can.

    Args:
        reexec: re-execute this process's command line in the sourced environment (the
            console script); False (a library call) raises instead.

    Raises:
        EnvironmentSetupError: the checkout's set-up is incomplete (the message says what to run).
    """
    if not missing():
        return
    if not reexec:
        raise EnvironmentSetupError(
            f'ROS environment not set up ({", ".join(missing())}): `source tools/env.sh` first'
        )
    if os.environ.get(_MARK):
        raise EnvironmentSetupError(
            f'ROS set-up incomplete after sourcing tools/env.sh ({", ".join(missing())}): '
            'run tools/setup.sh'
        )
    env = sourced_environment()
    gaps = missing(env)
    if gaps:
        raise EnvironmentSetupError(
            f'ROS set-up incomplete ({", ".join(gaps)}): run tools/setup.sh'
        )
    env[_MARK] = '1'
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)

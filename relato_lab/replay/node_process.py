"""The registration node as ``relato replay`` starts it: the installed executable, its command.

``registration_node`` of the colcon install (``<prefix of relato_ros>/lib/relato_ros/``, found
through the ament index) runs in its own process group with the bag's overrides checked first
(:func:`check_node_params`: what rclpy would silently ignore or the node refuse at start is an
error before anything starts), and is stopped with SIGINT, then SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

from relato_core.errors import RelatoError

__all__ = [
    'NODE_EXECUTABLE',
    'NODE_PACKAGE',
    'ReplayError',
    'check_node_params',
    'find_node_executable',
    'log_tail',
    'node_command',
    'stop_node',
]

NODE_PACKAGE = 'relato_ros'
NODE_EXECUTABLE = 'registration_node'


class ReplayError(RelatoError):
    """The node could not be started, or died, or the bag cannot be replayed."""


def find_node_executable() -> Path:
    """``lib/relato_ros/registration_node`` of the installed package (the ament index).

    Raises:
        ReplayError: the package is not installed (run tools/setup.sh, source tools/env.sh).
    """
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(NODE_PACKAGE))
    except PackageNotFoundError as err:
        raise ReplayError(
            f'package {NODE_PACKAGE!r} is not in the ament index (AMENT_PREFIX_PATH): run '
            'tools/setup.sh and `source tools/env.sh` first'
        ) from err
    exe = prefix / 'lib' / NODE_PACKAGE / NODE_EXECUTABLE
    if not os.access(exe, os.X_OK):
        raise ReplayError(f'{exe} is missing or not executable: rebuild with tools/setup.sh')
    return exe


def check_node_params(params: list[str], params_file: Path | None = None) -> None:
    """Refuses node overrides the node would refuse or ignore, before anything starts.

    ``section.field:=value`` is parsed as ROS parses it (YAML) and applied to the default
    config: an unknown name (rclpy would silently ignore it) or an invalid value (the node would
    die at start) is an error here, with the reason.

    Raises:
        ReplayError: a malformed override or a missing ``params_file``.
        ConfigError: an unknown parameter or an invalid value.
    """
    import yaml

    from relato_core.config import RelatoConfig
    from relato_core.errors import ConfigError
    from relato_ros.parameters import apply_changes

    changes = {}
    for p in params:
        name, sep, text = p.partition(':=')
        if not sep or not name:
            raise ReplayError(f'--param takes section.field:=value, got {p!r}')
        try:
            changes[name] = yaml.safe_load(text) if text else ''
        except yaml.YAMLError as err:
            raise ReplayError(f'--param {p!r}: the value is not valid YAML ({err})') from err
    try:
        apply_changes(RelatoConfig(), changes)
    except ConfigError as err:
        raise ConfigError(f'--param: {err}') from err
    if params_file is not None and not Path(params_file).is_file():
        raise ReplayError(f'--params-file {params_file}: no such file')


def node_command(exe: Path, topic: str, params: list[str], params_file: Path | None) -> list[str]:
    """The node's command line: reliable QoS, ``points`` remapped to ``topic``, the overrides."""
    cmd = [str(exe), '--ros-args', '-r', f'points:={topic}', '-p', 'node.reliable_qos:=true']
    if not any(p.startswith('node.diagnostics_period:=') for p in params):
        cmd += ['-p', 'node.diagnostics_period:=0.2']
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    for p in params:
        if ':=' not in p:
            raise ReplayError(f'--param takes section.field:=value, got {p!r}')
        cmd += ['-p', p]
    return cmd


def stop_node(proc: subprocess.Popen) -> None:
    """Stops the node's process group: SIGINT, then SIGTERM, then SIGKILL."""
    if proc.poll() is not None:
        return
    for sig, wait_s in ((signal.SIGINT, 10.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def log_tail(path: Path, lines: int = 25) -> str:
    """The last ``lines`` lines of the node's log (empty when unreadable)."""
    try:
        return '\n'.join(path.read_text(errors='replace').splitlines()[-lines:])
    except OSError:
        return ''

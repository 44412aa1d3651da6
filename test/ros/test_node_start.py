"""The registration_node process as a user starts it: refused parameters, Ctrl-C at any moment.

Each run is the real executable's entry point in its own process (``relato_ros.entry``, what
``ros2 run relato_ros registration_node`` runs). A Ctrl-C at a given moment is made by
construction, not by a timer: an import hook sends the process SIGINT when the module named is
first imported (torch while the modules load; the network's inference module while the node
builds its pipeline), and the ready line is awaited before a Ctrl-C to the running node.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip('rclpy')

from node_testing import ROOT  # noqa: E402  (sets the private ROS domain)

# python -c CODE MODULE ARGS...: SIGINT to itself when MODULE is first imported ('-': never)
_HOOKED_NODE = """
import os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # as from a terminal
MODULE = sys.argv.pop(1)
class _Interrupt:
    def find_spec(self, name, path=None, target=None):
        if name == MODULE:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None
if MODULE != '-':
    sys.meta_path.insert(0, _Interrupt())
from relato_ros.entry import main
main()
"""
FAST = ['-p', 'pipeline.coarse:=none', '-p', 'tracking.crosscheck_process:=false']
TIMEOUT_S = 300.0  # bounds a hang only (a loaded machine imports torch in ~20 s)


def _node(module: str, *ros_args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, '-c', _HOOKED_NODE, module, '--ros-args', *ros_args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        raise AssertionError(f'the node did not end: {out}') from None
    return proc.returncode, out


def test_an_unknown_command_line_parameter_stops_the_node_with_the_closest_name():
    code, out = _finish(_node('-', *FAST, '-p', 'deskew.enable:=false', '-p', 'nonsense:=1'))
    assert code == 2, out
    lines = [line for line in out.splitlines() if 'cannot start' in line]
    assert len(lines) == 1, out
    assert "unknown parameter 'deskew.enable'; did you mean 'deskew.enabled'?" in lines[0]
    assert "unknown parameter 'nonsense'" in lines[0]
    assert 'Traceback' not in out and 'ready' not in out


def test_an_unknown_yaml_key_or_section_stops_the_node(tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text(
        'registration_node:\n  ros__parameters:\n'
        '    deskew: {enable: false}\n    tracking: {voxelsize: 0.5}\n'
        '    deskw: {enabled: false}\n'
    )
    code, out = _finish(_node('-', *FAST, '--params-file', str(params)))
    assert code == 2, out
    (line,) = [line for line in out.splitlines() if 'cannot start' in line]
    assert "'deskew.enable'; did you mean 'deskew.enabled'?" in line
    assert "'tracking.voxelsize'; did you mean 'tracking.voxel_size'?" in line
    assert "'deskw.enabled'; did you mean 'deskew.enabled'?" in line
    assert 'Traceback' not in out


@pytest.mark.parametrize(
    'module',
    [
        'torch',  # while the modules load, before main() runs
        'relato_core.model.inference',  # while the node loads the network (its start-up)
    ],
)
def test_ctrl_c_while_starting_exits_cleanly(module):
    proc = _node(module, '-p', 'tracking.crosscheck_process:=false')
    code, out = _finish(proc)
    assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, out
    assert code == 0, out
    assert 'ready' not in out


def test_ctrl_c_to_the_running_node_and_its_children_exits_cleanly():
    """A terminal's Ctrl-C reaches the whole process group (the cross-check's child too)."""
    proc = _node('-', '-p', 'pipeline.coarse:=fpfh')
    lines = []
    deadline = time.monotonic() + TIMEOUT_S
    for line in proc.stdout:  # the ready line ends the start-up
        lines.append(line)
        if 'registration_node ready' in line or time.monotonic() > deadline:
            break
    assert any('registration_node ready' in line for line in lines), ''.join(lines)
    os.killpg(proc.pid, signal.SIGINT)
    code, out = _finish(proc)
    out = ''.join(lines) + out
    assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, out
    assert code == 0, out

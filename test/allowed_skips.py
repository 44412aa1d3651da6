"""The skips the suite may show, in one place, each with its reason (read by test/conftest.py).

At the end of a run (``pytest_sessionfinish``) every skip is sorted into one of four kinds:

* **machine**: the host cannot run the test (a kernel set, a platform call, a package that is
  not on PyPI). Allowed anywhere, but only where :data:`MACHINE` lists it (file and reason),
  and at most ``most`` times in one run.
* **data**: the real KITTI / Ouster files of ``../shared/data`` (``RELATO_DATA``) are not
  there. Allowed only while the path the reason names is absent: present data and a data test
  that skips anyway is a broken test or a broken copy, and fails the run.
* **set-up**: the project's own environment is incomplete (rclpy or another locked package
  missing, the colcon overlay or the CLI not built, the shipped weights gone). A clear reason
  locally; in CI (``CI=true``) a failure, since there the set-up is the thing under test.
* anything else: a skip nobody declared; it fails the run.

A new skip is declared here, with the reason it is the machine's and not the code's.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ['DATA', 'MACHINE', 'SETUP', 'Allowed']


@dataclass(frozen=True)
class Allowed:
    """Skips whose node id starts with ``where`` and whose reason matches ``reason``."""

    where: str  # node id prefix: a file, or a file and a test
    reason: str  # regular expression, searched in the skip's reason
    why: str  # why the skip is the machine's, not the code's
    most: int  # at most this many such skips in one run (the tests that can take it)

    def matches(self, nodeid: str, text: str) -> bool:
        return nodeid.startswith(self.where) and re.search(self.reason, text) is not None


MACHINE: tuple[Allowed, ...] = (
    Allowed(
        'test/ros/test_parameters.py::test_launch_file_imports_where_launch_is_installed',
        r'`launch`/`launch_ros` packages are not installed',
        'ROS 2 launch is not published on PyPI, where the project takes rclpy from; the launch '
        'file is checked where a ROS distribution is installed',
        1,
    ),
    Allowed(
        'test/core/test_engine.py',
        r'torch\.compile is not usable here',
        "inductor compiles for the CPU's kernel set: under ATEN_CPU_CAPABILITY=default (no "
        'vector ISA) or without a C++ compiler it refuses, and the estimator falls back to eager '
        '(that fallback is what test_engine checks where compile works)',
        20,
    ),
    Allowed(
        'test/core/test_runtime.py',
        r'glibc mallopt',
        'keep_heap acts on glibc only (another libc: a no-op)',
        1,
    ),
    Allowed(
        'test/core/test_pipeline.py',
        r'needs sched_setaffinity',
        'CPU pinning is a Linux call',
        1,
    ),
)
"""Machine-dependent skips: the only ones a run may show on a complete set-up with the data."""

DATA = re.compile(
    r'(?:real KITTI data not found at|no Ouster samples at|real KITTI data absent at)\s+(\S+)'
)
"""A data skip; group 1 is the path it looked for (the skip is allowed while it is absent)."""

SETUP = re.compile(
    r"could not import '(?:rclpy|sensor_msgs|tf2_msgs|relato_interfaces|open3d|mcap|"
    r'mcap_ros2|numba)|is not installed \(tools/setup\.sh\)|no colcon overlay|'
    r'registration_node not installed|is not built \(run tools/setup\.sh\)|numba is not '
    r"installed|ROS environment not set up|could not import 'torch\.distributed|no gloo backend|"
    r'no shipped (?:network )?weights'
)
"""A set-up skip: fine with a clear reason locally, a failure in CI."""

"""Shared fixtures: where the real KITTI data is, and a private ROS domain."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# Under pytest-xdist (tools/run_tests.sh --jobs N) each worker gets a ROS domain of its own:
# the tests' nodes use the same topic names, and two workers' nodes must not hear each other.
# Set at import, before any rclpy context exists.
_worker = os.environ.get('PYTEST_XDIST_WORKER', '')
if _worker.startswith('gw') and 'RELATO_BASE_DOMAIN' not in os.environ:
    os.environ['RELATO_BASE_DOMAIN'] = os.environ.get('ROS_DOMAIN_ID', '150')
    os.environ['ROS_DOMAIN_ID'] = str(int(os.environ['RELATO_BASE_DOMAIN']) + 1 + int(_worker[2:]))

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get('RELATO_DATA', ROOT.parent / 'shared' / 'data')).resolve()
KITTI00 = SHARED_DATA / 'kitti_odometry_00'
RAW22 = SHARED_DATA / 'kitti_raw_drive_22frames'


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f'real KITTI data not found at {path} (set RELATO_DATA to ../shared/data)')
    return path


@pytest.fixture(scope='session')
def kitti00() -> Path:
    """``../shared/data/kitti_odometry_00`` (skips with a reason where it is absent)."""
    return _need(KITTI00)


@pytest.fixture(scope='session')
def kitti00_seq() -> Path:
    """The sequence folder ``kitti_odometry_00/sequences/00``."""
    return _need(KITTI00 / 'sequences' / '00')


@pytest.fixture(scope='session')
def raw22() -> Path:
    return _need(RAW22)


@pytest.fixture
def profile_events():
    """``profile_events(fn, *args)`` -> ``(result, n)``: ``n`` Python profiler events (calls
    and returns of Python and C functions) while ``fn`` ran. How a test says "no per-point
    Python loop" without a clock: the count does not depend on the machine's speed or load."""
    import sys

    def run(fn, *args, **kwargs):
        n = [0]

        def count(frame: object, event: str, arg: object) -> None:
            n[0] += 1

        sys.setprofile(count)
        try:
            result = fn(*args, **kwargs)
        finally:
            sys.setprofile(None)
        return result, n[0]

    return run


@pytest.fixture(autouse=True)
def _process_state():
    """Each test starts from the same process-wide state and leaves it as it found it, so no
    outcome depends on which tests ran before (the suite passes in random order:
    ``tools/run_tests.sh --random``): torch's global RNG seeded (untrained networks are built
    from it), torch's intra-op threads and the BLAS cap of ``relato_core.runtime`` restored."""
    import torch

    threads = torch.get_num_threads()
    torch.manual_seed(0)
    runtime = sys.modules.get('relato_core.runtime')
    blas = getattr(runtime, '_blas_threads', None)
    yield
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    runtime = sys.modules.get('relato_core.runtime')
    if runtime is not None and runtime._blas_threads != blas:
        _restore_blas(runtime, blas)


def _restore_blas(runtime, threads: int | None) -> None:
    """Back to ``threads`` (``None``: as before the test's cap; one cap per test is the case)."""
    if threads is None:
        if runtime._blas_limit is not None:
            runtime._blas_limit.restore_original_limits()
        runtime._blas_limit, runtime._blas_threads = None, None
    else:
        runtime._blas_threads = None  # limit_blas_threads skips a cap it believes in place
        runtime.limit_blas_threads(threads)

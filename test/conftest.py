"""Shared fixtures and the suite's rules: where the real KITTI data is, a private ROS domain,
process state restored around every test and every module, and a cap on skips.

* **Process state** (torch's intra-op threads, the BLAS cap of ``relato_core.runtime``, torch's
  global RNG, numpy's and Python's global RNGs): taken before and put back after each session,
  module and test, so a module fixture that builds an estimator (``model.threads: 1``) or caps
  BLAS does not leave the next module on one thread. Each module and each test also starts
  from ``torch.manual_seed(0)``. ``RELATO_TEST_THREADS=N`` (the ``--cpu-matrix`` legs of
  tools/run_tests.sh) sets torch's threads to ``N`` at each start, and the run ends with one
  ``[threads]`` line: how many tests began on how many threads.
* **Skips** (test/allowed_skips.py): at the end of the run every skip is sorted as machine,
  data or set-up; an undeclared one, a data skip while the data is there, more machine skips
  than declared, or (with ``CI=true``) any set-up skip fails the run.
"""

from __future__ import annotations

import collections
import os
import random
import sys
from pathlib import Path
from typing import Any

import allowed_skips
import numpy as np
import pytest

pytest_plugins = ('pytester',)  # test/test_suite_rules.py runs the suite's rules in a subprocess

# Under pytest-xdist (tools/run_tests.sh --jobs N) each worker gets a ROS domain of its own:
# the tests' nodes use the same topic names, and two workers' nodes must not hear each other.
# Set at import, before any rclpy context exists.
# Each also has a spare domain (SPARE_DOMAIN), for a test whose nodes must not meet the ones the
# module keeps alive: tools/run_tests.sh holds twice as many ids as workers + 1, so the spares
# are held too (base: the run's; base + 1 + k: worker k's; base + 1 + workers + k: its spare).
_worker = os.environ.get('PYTEST_XDIST_WORKER', '')
if _worker.startswith('gw') and 'RELATO_BASE_DOMAIN' not in os.environ:
    os.environ['RELATO_BASE_DOMAIN'] = os.environ.get('ROS_DOMAIN_ID', '150')
    os.environ['ROS_DOMAIN_ID'] = str(int(os.environ['RELATO_BASE_DOMAIN']) + 1 + int(_worker[2:]))
if _worker.startswith('gw'):
    _workers = int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1'))
    SPARE_DOMAIN = int(os.environ['ROS_DOMAIN_ID']) + _workers
else:
    SPARE_DOMAIN = int(os.environ.get('ROS_DOMAIN_ID', '150')) + 1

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


@pytest.fixture()
def spare_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """This test's ROS nodes on the worker's spare domain (held by tools/run_tests.sh), local
    discovery only: nodes a module keeps alive on the worker's own domain do not see them."""
    monkeypatch.setenv('ROS_DOMAIN_ID', str(SPARE_DOMAIN))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    return SPARE_DOMAIN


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


# --- process state ----------------------------------------------------------------------------

LEG_THREADS = (
    int(os.environ['RELATO_TEST_THREADS']) if os.environ.get('RELATO_TEST_THREADS') else 0
)
"""torch threads of a ``--cpu-matrix`` leg (``RELATO_TEST_THREADS``; 0: not in a leg)."""
SESSION_THREADS = 0  # torch's threads when the run began (set by _session_state)


@pytest.fixture(scope='session')
def torch_threads() -> int:
    """The torch threads a test that pins them should pin: the leg's, else 1."""
    return LEG_THREADS or 1


def _snapshot() -> dict[str, Any]:
    import torch

    runtime = sys.modules.get('relato_core.runtime')
    return {
        'threads': torch.get_num_threads(),
        'blas': getattr(runtime, '_blas_threads', None),
        'torch_rng': torch.get_rng_state(),
        'numpy_rng': np.random.get_state(),
        'random': random.getstate(),
    }


def _restore(state: dict[str, Any]) -> None:
    import torch

    runtime = sys.modules.get('relato_core.runtime')
    if runtime is not None and runtime._blas_threads != state['blas']:
        _restore_blas(runtime, state['blas'])
    # after the BLAS cap: threadpoolctl's restore_original_limits also puts back the OpenMP
    # threads it saw when the cap was set, which are torch's
    if torch.get_num_threads() != state['threads']:
        torch.set_num_threads(state['threads'])
    torch.set_rng_state(state['torch_rng'])
    np.random.set_state(state['numpy_rng'])
    random.setstate(state['random'])


def _start() -> None:
    import torch

    if LEG_THREADS and torch.get_num_threads() != LEG_THREADS:
        torch.set_num_threads(LEG_THREADS)
    torch.manual_seed(0)  # untrained networks are built from it


@pytest.fixture(scope='session', autouse=True)
def _session_state():
    """Around the run: what session fixtures change is undone at its end."""
    global SESSION_THREADS
    state = _snapshot()
    SESSION_THREADS = state['threads']
    _start()
    yield
    _restore(state)


@pytest.fixture(scope='module', autouse=True)
def _module_state():
    """Around each module: an autouse fixture of module scope is set up before the module's
    own module fixtures and torn down after them, so what they change (threads, BLAS cap, RNG)
    is undone before the next module starts."""
    state = _snapshot()
    _start()
    yield
    _restore(state)


@pytest.fixture(autouse=True)
def _process_state():
    """Around each test: it starts seeded and leaves the process as it found it (the suite
    passes in random order: ``tools/run_tests.sh --random``)."""
    state = _snapshot()
    _start()
    yield
    _restore(state)


def _restore_blas(runtime, threads: int | None) -> None:
    """Back to ``threads`` (``None``: as before any cap)."""
    if threads is None:
        if runtime._blas_limit is not None:
            runtime._blas_limit.restore_original_limits()
        runtime._blas_limit, runtime._blas_threads = None, None
    else:
        runtime._blas_threads = None  # limit_blas_threads skips a cap it believes in place
        runtime.limit_blas_threads(threads)


_began_on: collections.Counter[int] = collections.Counter()  # torch threads -> tests


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    """Notes the torch threads the test body begins on (its fixtures set up), in its report
    (so that the counts of pytest-xdist workers reach the controller)."""
    if 'torch' in sys.modules:
        item.user_properties.append(('torch_threads', sys.modules['torch'].get_num_threads()))
    return (yield)


# --- skips -----------------------------------------------------------------------------------

_skips: list[tuple[str, str]] = []  # (node id, reason)


def _skip_reason(report) -> str | None:
    if not report.skipped or hasattr(report, 'wasxfail'):
        return None
    longrepr = report.longrepr
    text = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
    return text.removeprefix('Skipped: ')


def pytest_runtest_logreport(report) -> None:
    reason = _skip_reason(report)
    if reason is not None:
        _skips.append((report.nodeid, reason))
    if report.when == 'call':
        _began_on.update(v for k, v in report.user_properties if k == 'torch_threads')


def pytest_collectreport(report) -> None:
    reason = _skip_reason(report)
    if reason is not None:  # a module skipped whole (importorskip at its top)
        _skips.append((report.nodeid or '<collection>', reason))


def judge_skips(
    skips: list[tuple[str, str]], ci: bool, exists=Path.exists
) -> tuple[collections.Counter, list[str]]:
    """Sorts ``skips`` (node id, reason) by kind; returns the counts and what breaks the rules.

    Args:
        skips: the run's skips.
        ci: in CI (``CI=true``) a set-up skip breaks the rules too.
        exists: how a data path is looked up.
    """
    kinds: collections.Counter[str] = collections.Counter()
    used: collections.Counter[allowed_skips.Allowed] = collections.Counter()
    broken = []
    for nodeid, reason in skips:
        data = allowed_skips.DATA.search(reason)
        machine = next((a for a in allowed_skips.MACHINE if a.matches(nodeid, reason)), None)
        if machine is not None:
            kinds['machine'] += 1
            used[machine] += 1
        elif data is not None:
            kinds['data'] += 1
            if exists(Path(data.group(1))):
                broken.append(f'{nodeid}: skipped for data that is there ({reason})')
        elif allowed_skips.SETUP.search(reason):
            kinds['set-up'] += 1
            if ci:
                broken.append(f'{nodeid}: set-up skip in CI ({reason})')
        else:
            kinds['undeclared'] += 1
            broken.append(f'{nodeid}: skip not declared in test/allowed_skips.py ({reason})')
    for allowed, n in used.items():
        if n > allowed.most:
            broken.append(
                f'{n} skips of {allowed.where} ({allowed.reason}), {allowed.most} declared'
            )
    return kinds, broken


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if hasattr(config, 'workerinput'):
        return
    if _began_on:
        tally = ', '.join(f'{n} thread(s): {k} tests' for n, k in sorted(_began_on.items()))
        leg = f' (leg RELATO_TEST_THREADS={LEG_THREADS})' if LEG_THREADS else ''
        terminalreporter.write_line(f'[threads] torch threads as tests began{leg}: {tally}')
    ci = os.environ.get('CI', '').lower() in ('1', 'true', 'yes')
    kinds, broken = judge_skips(_skips, ci)
    if kinds:
        counts = ', '.join(f'{kind} {n}' for kind, n in sorted(kinds.items()))
        terminalreporter.write_line(f'[skips] {sum(kinds.values())} skipped: {counts}')
    for line in broken:
        terminalreporter.write_line(f'[skips] FAIL {line}', red=True)


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus) -> None:
    """The run fails when its skips break the rules (see ``judge_skips``)."""
    if hasattr(session.config, 'workerinput'):
        return
    ci = os.environ.get('CI', '').lower() in ('1', 'true', 'yes')
    _, broken = judge_skips(_skips, ci)
    if broken and session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED

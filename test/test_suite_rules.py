"""The suite's own rules (test/conftest.py, test/allowed_skips.py), each shown to bite.

* Process state: a module fixture that changes torch's threads, the BLAS cap and the RNGs does
  not leave them changed for the next module (a real pytest run in a subprocess, pytester);
  with ``RELATO_TEST_THREADS`` every test begins on the leg's threads, and the run says so.
* Skips: an undeclared skip, a data skip while the data is there, more machine skips than
  declared and (in CI) a set-up skip each fail the run; a declared machine skip, absent data
  and (locally) a set-up skip do not.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from conftest import LEG_THREADS, judge_skips

HERE = Path(__file__).resolve().parent

# A module whose module fixture changes everything the conftest restores.
CHANGES = """
import numpy as np, os, pytest, random, torch
from relato_core.runtime import limit_blas_threads

@pytest.fixture(scope='module')
def changed():
    torch.set_num_threads(1)
    limit_blas_threads(1)
    torch.rand(5); np.random.seed(123); random.seed(123)
    return True

def test_uses_it(changed):  # a leg's threads win over a module's (the leg is about threads)
    assert torch.get_num_threads() == int(os.environ.get('RELATO_TEST_THREADS') or 1)
"""

# The next module: each test must begin as the first one did. Read at collection, before any
# fixture ran: numpy's BLAS threads and numpy's global RNG as they were.
CHECKS = """
import numpy as np, os, random, torch
from threadpoolctl import threadpool_info
import relato_core.runtime as runtime

def blas():
    return [i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']

BLAS, NUMPY, PYTHON = blas(), np.random.get_state()[1].copy(), random.getstate()
START = torch.get_num_threads()

def test_state_is_back():
    assert torch.get_num_threads() == int(os.environ.get('RELATO_TEST_THREADS') or START)
    assert runtime._blas_threads is None and blas() == BLAS and BLAS
    assert (np.random.get_state()[1] == NUMPY).all() and random.getstate() == PYTHON
    first = torch.rand(1).item()
    torch.manual_seed(0)
    assert first == torch.rand(1).item()  # began from seed 0
"""


def _suite(pytester: pytest.Pytester, files: dict[str, str]) -> None:
    pytester.makepyprojecttoml('[tool.pytest.ini_options]\ntestpaths = ["test"]\n')
    (pytester.path / 'test').mkdir()
    for name in ('conftest.py', 'allowed_skips.py'):
        (pytester.path / 'test' / name).write_text((HERE / name).read_text())
    for rel, text in files.items():
        path = pytester.path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def _run(pytester: pytest.Pytester, monkeypatch, **env: str) -> pytest.RunResult:
    monkeypatch.delenv('RELATO_TEST_THREADS', raising=False)
    monkeypatch.delenv('CI', raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return pytester.runpytest_subprocess('-p', 'no:randomly', '-p', 'no:cacheprovider', '-rs')


@pytest.mark.parametrize('leg', ['', '2'], ids=['no-leg', 'leg-2-threads'])
def test_module_fixtures_do_not_leak_threads_blas_or_rng(pytester, monkeypatch, leg) -> None:
    _suite(pytester, {'test/test_a.py': CHANGES, 'test/test_b.py': CHECKS})
    env = {'OMP_NUM_THREADS': '2', 'RELATO_DATA': str(pytester.path / 'no-data')}
    result = _run(pytester, monkeypatch, **env, **({'RELATO_TEST_THREADS': leg} if leg else {}))
    result.assert_outcomes(passed=2)
    if leg:  # every test began on the leg's 2 threads, the module fixture's 1 thread or not
        result.stdout.fnmatch_lines(['*RELATO_TEST_THREADS=2*: 2 thread(s): 2 tests'])


def test_a_run_that_breaks_the_skip_rules_fails(pytester, monkeypatch) -> None:
    data = pytester.path / 'data'
    (data / 'kitti_odometry_00').mkdir(parents=True)
    _suite(
        pytester,
        {
            'test/test_undeclared.py': 'import pytest\n\ndef test_u():\n    pytest.skip("no")\n',
            'test/test_data.py': 'def test_d(kitti00):\n    pass\n\ndef test_r(raw22):\n    pass',
            'test/core/test_runtime.py': (
                'import pytest\n\n@pytest.mark.skipif(True, reason="glibc mallopt")\n'
                'def test_m():\n    pass\n'
            ),
        },
    )
    result = _run(pytester, monkeypatch, RELATO_DATA=str(data))
    result.assert_outcomes(passed=1, skipped=3)  # kitti00 is there: test_d runs
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    out = result.stdout.str()
    assert 'FAIL test/test_undeclared.py::test_u: skip not declared' in out
    assert 'test_runtime.py::test_m' not in out.split('[skips]', 1)[1]  # declared: allowed
    assert 'test_data.py::test_r' not in out.split('[skips]', 1)[1]  # its data is absent
    assert re.search(r'\[skips\] 3 skipped: data 1, machine 1, undeclared 1', out), out


def test_data_that_is_there_must_not_be_skipped_for(tmp_path) -> None:
    reason = f'real KITTI data not found at {tmp_path} (set RELATO_DATA to ../shared/data)'
    kinds, broken = judge_skips([('test/x.py::t', reason)], ci=False)
    assert kinds['data'] == 1 and 'skipped for data that is there' in broken[0]
    absent = reason.replace(str(tmp_path), str(tmp_path / 'gone'))
    assert judge_skips([('test/x.py::t', absent)], ci=True)[1] == []


def test_a_set_up_skip_fails_in_ci_only() -> None:
    # the reasons pytest and the tests give for a missing rclpy and an unbuilt overlay
    skips = [
        ('test/ros/test_node.py', "could not import 'rclpy': No module named 'rclpy'"),
        ('test/test_cli.py::test_x', 'no colcon overlay in install/ (tools/setup.sh)'),
    ]
    assert judge_skips(skips, ci=False) == ({'set-up': 2}, [])
    kinds, broken = judge_skips(skips, ci=True)
    assert kinds == {'set-up': 2} and len(broken) == 2
    assert all('set-up skip in CI' in b for b in broken)


def test_machine_skips_are_capped_and_placed() -> None:
    where = 'test/ros/test_parameters.py::test_launch_file_imports_where_launch_is_installed'
    reason = 'the ROS 2 `launch`/`launch_ros` packages are not installed (not on PyPI)'
    assert judge_skips([(where, reason)], ci=True) == ({'machine': 1}, [])
    _, twice = judge_skips([(where, reason)] * 2, ci=True)
    assert len(twice) == 1 and '1 declared' in twice[0]
    _, elsewhere = judge_skips([('test/core/test_model.py::t', reason)], ci=False)
    assert 'not declared' in elsewhere[0]  # the same reason in another file is not allowed


def test_this_run_began_on_its_threads() -> None:
    """Runs after most modules (file order): none of them left torch on other threads."""
    import conftest

    assert torch.get_num_threads() == (LEG_THREADS or conftest.SESSION_THREADS) > 0

"""The registrar in a child process: the same answers, restarts, clear errors, clean exits."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from relato_core.config import RelatoConfig
from relato_core.errors import DataError
from relato_core.odometry import CrossChecker, get_crosscheck
from relato_core.registrar import Registrar
from relato_core.remote import RemoteError, RemotePreparer, RemoteRegistrar
from relato_lab.data.kitti import KittiSequence

_START_S = 180.0  # generous: a cold interpreter importing torch on a loaded 2-core host


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie still answers kill(0): it has exited
        with open(f'/proc/{pid}/stat') as f:
            return f.read().split()[2] == 'Z'
    except OSError:
        return True


@pytest.fixture(scope='module')
def scans(kitti00_seq) -> list[np.ndarray]:
    seq = KittiSequence(kitti00_seq)
    return [seq.scan(f) for f in (0, 1, 2)]


@pytest.fixture(scope='module')
def remote():
    r = RemoteRegistrar(RelatoConfig(), timeout=_START_S)
    assert r.wait_ready(), 'the child process did not start'
    yield r
    r.close()


def test_the_child_answers_what_a_local_registrar_answers(remote, scans) -> None:
    local = Registrar(RelatoConfig()).register(scans[1], scans[0])
    result = remote.register(scans[1], scans[0])
    assert result.success and local.success
    np.testing.assert_allclose(result.transform, local.transform, atol=1e-9)
    assert result.message == local.message
    assert remote.pid is not None and remote.pid != os.getpid()


def test_bad_input_is_refused_before_it_is_sent(remote) -> None:
    with pytest.raises(DataError):
        remote.register(np.zeros((10,)), np.zeros((10, 3)))
    assert remote.alive  # the child is untouched


def test_a_killed_child_is_restarted_by_the_next_call(remote, scans) -> None:
    pid, restarts = remote.pid, remote.restarts
    os.kill(pid, signal.SIGKILL)
    result = remote.register(scans[2], scans[1])
    assert result.success
    assert remote.restarts == restarts + 1 and remote.pid != pid


def test_a_child_that_cannot_start_is_a_clear_error(scans) -> None:
    cfg = RelatoConfig().replace('model', weights='/nonexistent/relato.pt')
    r = RemoteRegistrar(cfg, timeout=_START_S)
    try:
        with pytest.raises(RemoteError, match='did not start'):
            r.register(scans[1], scans[0])
        assert not r.alive
    finally:
        r.close()


def test_close_ends_the_child() -> None:
    r = RemoteRegistrar(RelatoConfig(), timeout=_START_S)
    pid = r.pid
    assert r.wait_ready()
    r.close()
    assert _gone(pid) and not r.alive


def test_the_cross_check_closes_a_replaced_child() -> None:
    cfg = RelatoConfig()
    first = get_crosscheck(cfg)
    assert isinstance(first, RemoteRegistrar)  # the default: a child process
    checker = CrossChecker(first, 2.0, 0.5)
    try:
        pid = first.pid
        checker.registrar = get_crosscheck(cfg.replace('tracking', crosscheck_process=False))
        assert isinstance(checker.registrar, Registrar)
        assert checker.wait_idle(_START_S)
        for _ in range(200):  # the worker closes it between jobs
            if _gone(pid):
                break
            time.sleep(0.05)
        assert _gone(pid)
    finally:
        checker.close()


def test_the_preparation_process_prepares_what_this_process_would(scans) -> None:
    cfg = RelatoConfig()
    helper = RemotePreparer(cfg, timeout=_START_S)
    try:
        assert helper.wait_ready() and helper.ready()
        local = Registrar(cfg).prepare
        rng = np.random.default_rng(7)
        huge = rng.uniform(-50.0, 50.0, (1_500_000, 4)).astype(np.float32)  # > the shared map
        for cloud in (scans[0], scans[1][:, :3].astype(np.float64), huge):
            helper.submit(cloud)
            payload = helper.collect()
            mine = local(cloud)
            np.testing.assert_array_equal(payload['points'], mine.points)
            np.testing.assert_array_equal(payload['net_points'], mine.net_points)
            assert payload['num_valid'] == mine.num_valid and payload['cpu_ms'] > 0.0
        with pytest.raises(RemoteError, match='nothing was submitted'):
            helper.collect()
    finally:
        helper.close()
    assert not helper.alive
    assert not helper.ready() and not helper.alive  # closed for good: no child starts again
    with pytest.raises(RemoteError, match='not ready'):
        helper.submit(scans[0])

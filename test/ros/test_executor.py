"""The node's executor (relato_ros/executor.py): a thread pool, each callback handed over once.

The callbacks here are guard conditions triggered by the test (no DDS, nothing timed by the
machine's load): while a callback waits for a pool thread, the spinning thread waits too
(blocked, using no CPU) rather than looking for work again; callbacks of different groups run
side by side; exceptions and futures behave as with rclpy's executors. What the executor is for
(rclpy#1452: 2 MB clouds held 110-480 ms in the node on two cores) is measured by replaying
bags through the node, not here: docs/notes/2026-12-16-every-scan-at-10hz.md.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

rclpy = pytest.importorskip('rclpy')

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.task import Future  # noqa: E402

from relato_ros.executor import PoolExecutor  # noqa: E402


@pytest.fixture
def node():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    n = Node('relato_executor_test', context=ctx)
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.try_shutdown(context=ctx)


@contextmanager
def _spun(
    node, threads: int, release: threading.Event
) -> Iterator[tuple[threading.Thread, PoolExecutor]]:
    """A PoolExecutor of ``threads`` spinning ``node`` on a thread; ``release`` is set (the
    test's callbacks stop waiting) before it is shut down."""
    executor = PoolExecutor(num_threads=threads, context=node.context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield thread, executor
    finally:
        release.set()
        executor.shutdown(timeout_sec=5.0)
        thread.join(timeout=5.0)


def _until(condition, what: str, timeout: float = 10.0) -> None:
    """Waits for a state of the executor (not for a time): fails after ``timeout``."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f'never: {what}'
        time.sleep(0.005)


def _handed_over(executor: PoolExecutor) -> int:
    """Callbacks submitted to the pool and not finished (the executor's own count)."""
    with executor._running_lock:  # noqa: SLF001 - the state the tests wait for
        return len(executor._running)  # noqa: SLF001


def _thread_cpu_s(thread: threading.Thread) -> float:
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def test_a_callback_waiting_for_a_pool_thread_does_not_spin_the_executor(node) -> None:
    busy, done_a, done_b = threading.Event(), threading.Event(), threading.Event()
    release = threading.Event()

    def slow() -> None:
        busy.set()
        release.wait(10.0)
        done_a.set()

    a = node.create_guard_condition(slow, MutuallyExclusiveCallbackGroup())
    b = node.create_guard_condition(done_b.set, MutuallyExclusiveCallbackGroup())
    with _spun(node, 1, release) as (thread, executor):
        a.trigger()
        assert busy.wait(10.0)
        b.trigger()  # ready, but the only pool thread is taken until `release`
        _until(lambda: _handed_over(executor) == 2, 'b handed over to the pool')
        cpu0 = _thread_cpu_s(thread)
        # the window's length only sets how much a busy loop would burn (~0.6 s); a thread
        # that waits uses ~0 s in it, however loaded the machine
        time.sleep(0.6)
        spun = _thread_cpu_s(thread) - cpu0
        assert not done_b.is_set()
        # waiting for the pool costs the spinning thread nothing
        assert spun < 0.1, f'the spinning thread used {spun:.3f} s of CPU while waiting'
        release.set()
        assert done_a.wait(10.0) and done_b.wait(10.0), 'b never ran after a'


def test_callbacks_of_different_groups_run_side_by_side(node) -> None:
    met = threading.Event()
    started = threading.Event()
    result: list[bool] = []

    def waits_for_the_other() -> None:
        started.set()
        result.append(met.wait(10.0))

    a = node.create_guard_condition(waits_for_the_other, MutuallyExclusiveCallbackGroup())
    b = node.create_guard_condition(met.set, MutuallyExclusiveCallbackGroup())
    with _spun(node, 2, met):
        a.trigger()
        assert started.wait(10.0)
        b.trigger()
        deadline = time.monotonic() + 10.0
        while not result and time.monotonic() < deadline:
            time.sleep(0.01)
        assert result == [True], 'the second group did not run while the first was busy'


def test_a_callback_exception_reaches_the_spinning_thread(node) -> None:
    def broken() -> None:
        raise ValueError('from the callback')

    node.create_guard_condition(broken).trigger()
    executor = PoolExecutor(num_threads=2, context=node.context)
    executor.add_node(node)
    try:
        with pytest.raises(ValueError, match='from the callback'):
            for _ in range(200):  # the exception surfaces once the task is seen done
                executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown(timeout_sec=5.0)


def test_spin_until_future_complete(node) -> None:
    future = Future()
    node.create_guard_condition(lambda: future.set_result(42)).trigger()
    executor = PoolExecutor(num_threads=2, context=node.context)
    executor.add_node(node)
    try:
        executor.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.done() and future.result() == 42
    finally:
        executor.shutdown(timeout_sec=5.0)


def test_needs_a_thread() -> None:
    with pytest.raises(ValueError, match='num_threads'):
        PoolExecutor(num_threads=0)


def test_shutdown_waits_for_the_callbacks_under_way_and_starts_no_more(node) -> None:
    """A callback handed over just before shutdown does not start on a destroyed executor
    (rclpy 7.1's ``shutdown`` did not wait: the next one raised ``InvalidHandle`` in the
    spinning thread); the one under way finishes before ``shutdown`` returns."""
    busy, release = threading.Event(), threading.Event()
    finished_a, ran_b = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def slow() -> None:
        busy.set()
        release.wait(10.0)
        time.sleep(0.05)
        finished_a.set()

    a = node.create_guard_condition(slow, MutuallyExclusiveCallbackGroup())
    b = node.create_guard_condition(ran_b.set, MutuallyExclusiveCallbackGroup())
    executor = PoolExecutor(num_threads=1, context=node.context)
    executor.add_node(node)

    def spin() -> None:
        try:
            executor.spin()
        except BaseException as err:  # noqa: BLE001 - what the spinning thread would raise
            errors.append(err)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    a.trigger()
    assert busy.wait(10.0)
    b.trigger()  # handed over, waiting for the only pool thread
    _until(lambda: _handed_over(executor) == 2, 'b handed over to the pool')

    def release_once_stopping() -> None:  # a is released only after shutdown has begun
        _until(executor._stopping.is_set, 'shutdown begun')  # noqa: SLF001
        release.set()

    threading.Thread(target=release_once_stopping, daemon=True).start()
    assert executor.shutdown(timeout_sec=10.0)
    assert finished_a.is_set()  # shutdown returned after the callback under way
    thread.join(timeout=5.0)
    executor._pool.shutdown(wait=True)  # noqa: SLF001 - every pool thread has ended: b had its chance
    assert not thread.is_alive() and not errors and not ran_b.is_set()

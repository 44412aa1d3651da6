"""The node's executor: rclpy's thread pool, each callback dispatched once.

rclpy's ``MultiThreadedExecutor`` (Jazzy's 7.1) hands a ready callback to its thread pool and
goes straight back to waiting; but until a pool thread has *started* that callback, the task
counts as pending, and ``wait_for_ready_callbacks`` yields pending tasks again without waiting.
So the spinning thread loops, holding the GIL between its short waits, and the pool thread that
should start the callback competes with it for the GIL (rclpy issue #1452, fixed upstream after
Jazzy's 7.1 in PR #1547). On two cores with the other one busy (the cross-check process, a
driver), that contention held a 2 MB cloud between its arrival in the process and
``_on_points`` for 110-480 ms (measured with a second subscriber in another process, which got
the same scans in 3-13 ms: docs/notes/2026-12-16-every-scan-at-10hz.md): the node's 10 Hz p95
misses.

:class:`PoolExecutor` is the same pool, but its spinning thread waits (blocked, without the GIL)
until the pool thread has started the callback it was handed, and only then looks for more
work. Callbacks still run side by side in their callback groups (a ``register_clouds`` call does
not hold up the clouds). It is written against rclpy's executor extension point
(``spin_once`` over ``wait_for_ready_callbacks``), not its private methods.

Its :meth:`~PoolExecutor.shutdown` waits for the callbacks under way before the executor's guard
condition is destroyed, and starts none after: rclpy 7.1's ``Executor.shutdown`` skips that wait
(its check of the flag comes after it set the flag), so a callback handed over just before
shutdown started on a destroyed guard condition and raised ``InvalidHandle`` in the spinning
thread (seen at the end of a test node's life). A task it will not start has its coroutine
closed (read from the task: the one private attribute used here), so that Python does not warn
that it was never awaited.
"""

from __future__ import annotations

import inspect
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Any

from rclpy.executors import (
    ConditionReachedException,
    Executor,
    ExternalShutdownException,
    ShutdownException,
    TimeoutException,
)

__all__ = ['PoolExecutor']

_NOT_READY = (
    ConditionReachedException,
    ExternalShutdownException,
    ShutdownException,
    TimeoutException,
)
_START_POLL_S = 0.05  # how often a wait for a pool thread checks for shutdown


class PoolExecutor(Executor):
    """Runs callbacks in a pool of threads; hands each one over once.

    Args:
        num_threads: pool threads (the most callbacks that run at the same time).
        context: the rclpy context.
    """

    def __init__(self, num_threads: int = 4, *, context: Any = None) -> None:
        if num_threads < 1:
            raise ValueError(f'num_threads must be >= 1, got {num_threads}')
        super().__init__(context=context)
        self._pool = ThreadPoolExecutor(num_threads, thread_name_prefix='relato-executor')
        self._handlers: list[Any] = []  # dispatched tasks, checked for exceptions when done
        self._stopping = threading.Event()  # shutdown() began: start no more callbacks
        self._running: set[Future] = set()  # hand-overs not finished yet
        self._running_lock = threading.Lock()

    def __del__(self) -> None:
        if hasattr(self, '_sigint_gc'):  # not when __init__ refused its arguments
            super().__del__()

    def spin_once(self, timeout_sec: float | None = None) -> None:
        self._spin_once(timeout_sec)

    def spin_once_until_future_complete(
        self, future: Any, timeout_sec: float | None = None
    ) -> None:
        future.add_done_callback(lambda _: self.wake())
        self._spin_once(timeout_sec, future.done)

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """Starts no more callbacks, waits for those under way (``timeout_sec``: ``None`` or
        negative, as long as they take; 0, not at all), then shuts the executor down.

        Returns:
            Whether every callback under way finished in time.
        """
        self._stopping.set()
        with self._running_lock:
            running = list(self._running)
        timeout = None if timeout_sec is None or timeout_sec < 0 else timeout_sec
        finished = not wait(running, timeout).not_done
        done = super().shutdown(0.0)
        self._pool.shutdown(wait=False)
        return finished and done

    def _spin_once(
        self, timeout_sec: float | None, condition: Callable[[], bool] = lambda: False
    ) -> None:
        try:
            handler, _entity, _node = self.wait_for_ready_callbacks(timeout_sec, None, condition)
        except _NOT_READY:
            return
        started = threading.Event()

        def run() -> None:
            started.set()
            if not self._stopping.is_set():
                handler()  # a second hand-over of a running or finished task returns at once
            else:  # never to run: close its coroutine (no "never awaited" warning)
                handler.cancel()
                coroutine = getattr(handler, '_handler', None)
                if inspect.iscoroutine(coroutine):
                    coroutine.close()

        with self._running_lock:
            job = self._pool.submit(run)
            self._running.add(job)
        job.add_done_callback(self._finished)
        self._handlers.append(handler)
        while not started.wait(_START_POLL_S):
            if self._is_shutdown or not self._context.ok():
                break
        for task in [t for t in self._handlers if t.done()]:
            self._handlers.remove(task)
            task.result()  # raises what the callback raised, as rclpy's executors do

    def _finished(self, job: Future) -> None:
        with self._running_lock:
            self._running.discard(job)

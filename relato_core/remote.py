"""A registrar in a child process: the :class:`~relato_core.protocol.Registration` protocol over
a socket pair, for work that must not share the caller's interpreter.

The odometry's cross-check (a full global registration of a tracked scan, ~200 ms of CPU) used
to run on a thread of the node's process. On two cores that thread competed for the GIL with
the node's executor and publishing thread between its hundreds of small torch calls, and a
10 Hz scan that arrived during a check waited for it (the p95 of
docs/notes/2026-12-16-every-scan-at-10hz.md). In a
child process it shares nothing but the CPU, and it asks for that at a lower priority
(``nice``), so the publication path keeps the CPU first.

The child is a fresh interpreter (``python -m relato_core.remote_child FD``, the server side:
:mod:`relato_core.remote_child`; this module is the caller's side) talking over a socket
pair: not ``fork`` (the parent may run DDS and torch threads, which a fork would copy in an
undefined state) and not ``multiprocessing``'s ``spawn`` (it re-imports the caller's main
script). It builds its own :class:`Registrar` from the config, loads the network, warms it up
and then answers one call at a time. Its start-up (a few seconds: importing torch, loading the
weights) overlaps the caller's; a call made before it is ready waits (:meth:`wait_ready` waits
on purpose). A child that dies is restarted on the next call; a call that takes longer than
``timeout`` raises :class:`RemoteError` and the child is replaced.

:class:`RemotePreparer` is the same child in another role: it prepares and encodes one cloud
while the caller does the other, so that a cold pair (two new scans: the service, a benchmark
pair) uses both cores; the work is native code and small torch calls that hold the GIL, so two
threads of one process did not run it in parallel (measured:
docs/notes/2026-12-16-every-scan-at-10hz.md).

Example:
    >>> remote = RemoteRegistrar(config)  # doctest: +SKIP
    >>> result = remote.register(source, target)  # same answer as Registrar(config)
    >>> remote.close()  # doctest: +SKIP
"""

from __future__ import annotations

import mmap
import os
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.errors import RelatoError
from relato_core.preprocess import PreparedCloud
from relato_core.protocol import RegistrationResult
from relato_core.stages.prepare import ensure_points

__all__ = ['RemoteError', 'RemotePreparer', 'RemoteRegistrar']


class RemoteError(RelatoError):
    """The child process failed, died or did not answer in time."""


class _Child:
    """A child interpreter running :func:`relato_core.remote_child.serve`: start, readiness,
    answers, restarts, end.

    Args:
        config: the child's registrar configuration.
        nice: niceness of the child (0 leaves it; Linux/Unix).
        threads: torch / OpenMP threads of the child.
        timeout: s, the longest a call (or the child's start) may take.
        start: start the child now rather than on the first call.
    """

    _what = 'registration process'
    _shm_bytes = 0  # size of the memory map shared with the child (0: none)

    def __init__(
        self, config: RelatoConfig, nice: int, threads: int, timeout: float, start: bool
    ) -> None:
        self.config = config
        self._shm: Any = None  # the parent's side of the shared map (while a child runs)
        self.nice, self.threads, self.timeout = int(nice), int(threads), float(timeout)
        self._lock = threading.Lock()  # one call at a time through the pipe
        self._proc: Any = None
        self._conn: Any = None
        self._ready = False
        self.restarts = 0
        if start:
            with self._lock:
                self._spawn()

    @property
    def pid(self) -> int | None:
        """The child's process id (``None`` when none runs)."""
        return self._proc.pid if self._proc is not None else None

    @property
    def alive(self) -> bool:
        """Whether the child runs."""
        return self._proc is not None and self._proc.poll() is None

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Blocks until the child has loaded its network (starting it if needed).

        Returns:
            False when it failed to start or ``timeout`` (s; default ``self.timeout``) passed;
            the next call tries again.
        """
        with self._lock:
            if not self.alive:
                self._respawn()
            wait = self.timeout if timeout is None else timeout
            try:
                self._await_ready(time.monotonic() + wait)
            except RemoteError:
                return False
        return True

    def close(self) -> None:
        """Ends the child (waits a little, then terminates it)."""
        with self._lock:
            self._stop()

    def __del__(self) -> None:  # a best effort; close() is the contract
        try:
            self._stop()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- internals (called with self._lock held) --------------------------------------------

    def _respawn(self) -> None:
        """Starts a child in place of a dead one (counted in ``restarts``) or of none."""
        if self._proc is not None:
            self.restarts += 1
        self._stop()
        self._spawn()

    def _spawn(self) -> None:
        mine, theirs = socket.socketpair()
        fds, args = [theirs.fileno()], [str(theirs.fileno())]
        shm_fd = _shared_file(self._shm_bytes)
        if shm_fd is not None:
            fds.append(shm_fd)
            args.append(str(shm_fd))
        try:
            proc = subprocess.Popen(
                [sys.executable, '-m', 'relato_core.remote_child', *args],
                pass_fds=tuple(fds),
                stdin=subprocess.DEVNULL,
                # its own process group: a Ctrl-C in the terminal reaches the parent only, which
                # ends the child (one still importing would print a traceback otherwise)
                process_group=0,
            )
        except OSError as err:
            mine.close()
            raise RemoteError(f'cannot start the {self._what}: {err}') from err
        finally:
            theirs.close()
            if shm_fd is not None:
                self._shm = mmap.mmap(shm_fd, self._shm_bytes)
                os.close(shm_fd)
        conn = Connection(mine.detach())
        conn.send((self.config.to_dict(), self.nice, self.threads))
        self._proc, self._conn, self._ready = proc, conn, False

    def _await_ready(self, deadline: float) -> None:
        if self._ready:
            return
        try:
            kind, value = self._receive(deadline)
        except (EOFError, OSError) as err:
            self._stop()
            raise RemoteError(f'{self._what} did not start: {err}') from err
        if kind != 'ready':
            self._stop()
            raise RemoteError(f'{self._what} did not start: {value}')
        self._ready = True

    def _receive(self, deadline: float) -> tuple[str, Any]:
        while not self._conn.poll(max(0.0, min(1.0, deadline - time.monotonic()))):
            if self._proc.poll() is not None:
                code = self._proc.returncode
                self._stop()
                raise RemoteError(f'{self._what} exited (code {code})')
            if time.monotonic() >= deadline:
                self._stop()
                raise RemoteError(f'{self._what} did not answer in {self.timeout:.0f} s')
        return self._conn.recv()

    def _stop(self) -> None:
        proc, conn, shm = self._proc, self._conn, self._shm
        self._proc, self._conn, self._ready, self._shm = None, None, False, None
        if shm is not None:
            shm.close()
        if conn is not None:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        if proc is not None:
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        if conn is not None:
            conn.close()

    def _send_job(self, job: Any, deadline: float) -> None:
        """Sends ``job`` to a ready child, (re)starting it as needed."""
        for attempt in (1, 2):  # a child found dead before it got the job: once more
            if not self.alive:
                self._respawn()
            self._await_ready(deadline)
            try:
                self._conn.send(job)
                return
            except OSError as err:  # BrokenPipeError: it died since it was last seen
                self._proc.kill()
                self._proc.wait()
                if attempt == 2:
                    self._stop()
                    raise RemoteError(f'{self._what} lost: {err}') from err

    def _answer(self, deadline: float) -> Any:
        try:
            kind, value = self._receive(deadline)
        except (EOFError, OSError) as err:  # it died on this job: not retried
            self._stop()
            raise RemoteError(f'{self._what} lost: {err}') from err
        if kind != 'ok':
            raise RemoteError(f'{self._what}: {value}')
        return value


class RemoteRegistrar(_Child):
    """``register(source, target, initial_guess)`` answered by a child process.

    Args:
        config: the child's registrar configuration.
        nice: niceness of the child (0 leaves it; Linux/Unix).
        threads: torch / OpenMP threads of the child.
        timeout: s, the longest a call (or the child's start) may take.
        start: start the child now (default) rather than on the first call.
    """

    def __init__(
        self,
        config: RelatoConfig,
        nice: int = 10,
        threads: int = 1,
        timeout: float = 120.0,
        start: bool = True,
    ) -> None:
        super().__init__(config, nice, threads, timeout, start)

    @property
    def min_points(self) -> int:
        """Scans with fewer valid points are not registered (as the local registrar)."""
        return self.config.verify.min_points

    def register(
        self, source: np.ndarray, target: np.ndarray, initial_guess: np.ndarray | None = None
    ) -> RegistrationResult:
        """``T_target_source``, computed in the child (see :meth:`Registrar.register`).

        Raises:
            RemoteError: the child could not start, died, failed, or exceeded ``timeout``.
            DataError: a cloud is not an ``(N, 3+)`` array (checked here, before sending).
        """
        src = np.ascontiguousarray(ensure_points(source)[:, :3], dtype=np.float32)
        tgt = np.ascontiguousarray(ensure_points(target)[:, :3], dtype=np.float32)
        guess = None if initial_guess is None else np.asarray(initial_guess, np.float64)
        with self._lock:
            deadline = time.monotonic() + self.timeout
            self._send_job(('register', (src, tgt, guess)), deadline)
            return self._answer(deadline)


class RemotePreparer(_Child):
    """One cloud prepared and encoded in a child process while the caller does another.

    Not niced: its answer is on the caller's critical path. Used by :class:`Registrar` for a
    pair of two new clouds once it is :meth:`ready` (see ``pipeline.parallel_prepare``).

    Args:
        config: the configuration (the child's preparation and network are the caller's).
        threads: torch / OpenMP threads of the child.
        timeout: s, the longest a job (or the child's start) may take.
        start: start the child now (default).
    """

    _what = 'preparation process'
    _shm_bytes = 16 << 20  # a scan's xyz goes through shared memory up to 1.4 M points

    def __init__(
        self, config: RelatoConfig, threads: int = 1, timeout: float = 60.0, start: bool = True
    ) -> None:
        own = config.replace('pipeline', parallel_prepare=False)  # no grandchild
        super().__init__(own, 0, threads, timeout, start)
        self._pending = False
        self._closed = False  # closed for good: ready() starts no child any more

    def ready(self) -> bool:
        """Whether the child is up and idle (never blocks); a dead one is started again (and
        is ready some seconds later)."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            if self._pending or self._closed:
                return False
            if not self.alive:
                self._respawn()
                return False
            if not self._ready and self._conn.poll(0):
                self._await_ready(time.monotonic())
            return self._ready
        except RemoteError:
            return False
        finally:
            self._lock.release()

    def submit(self, points: np.ndarray, seed: np.ndarray | None = None) -> None:
        """Sends ``points (N, 3+)`` to be prepared (and encoded at ``seed``: the start of the
        network's first pass, see :func:`~relato_core.remote_child.prepared_payload`);
        :meth:`collect` gets the answer.

        Raises:
            RemoteError: the child is not ready (a job never waits for a start) or is lost.
        """
        xyz = np.asarray(points)[:, :3]

        def job(shm: Any) -> tuple[str, Any]:
            if shm is not None and xyz.size * 4 <= len(shm):  # no pickling of ~1.5 MB
                np.frombuffer(shm, np.float32, xyz.size).reshape(xyz.shape)[:] = xyz
                return 'prepare_shm', (len(xyz), seed)
            return 'prepare', (np.ascontiguousarray(xyz, np.float32), seed)

        self._submit(job)

    def submit_estimate(
        self,
        target: Any,
        encoding: dict[str, Any],
        seed: np.ndarray | None = None,
        passes: int | None = None,
    ) -> None:
        """Sends the network's job for the pair of the last :meth:`submit` (its source) and
        ``target`` (a ``PreparedCloud``, with its ``Encoded.to_numpy()``), from ``seed`` (the
        one given to :meth:`submit`) in at most ``passes`` passes; :meth:`collect` gets
        ``coarse``, ``refined``, ``candidates``, ``timings``, ``passes``, ``unfinished``. A
        child that was restarted since has no such source and answers an error.

        Raises:
            RemoteError: the child is not ready or is lost.
        """
        light = PreparedCloud(target.net_points, np.zeros((0, 3)), target.num_valid)
        self._submit(lambda shm: ('estimate', (light, encoding, seed, passes)))

    def _submit(self, make: Any) -> None:
        """Sends ``make(shared map)`` to the running, ready child (never starts one: the caller
        is on a critical path and does the work itself instead)."""
        with self._lock:
            if self._pending:
                raise RemoteError('preparation process: a job is already pending')
            if not (self.alive and self._ready):
                raise RemoteError(f'{self._what} is not ready')
            try:
                self._conn.send(make(self._shm))  # the map this very child shares
            except OSError as err:
                self._stop()
                raise RemoteError(f'{self._what} lost: {err}') from err
            self._pending = True

    def close(self) -> None:
        """Ends the child for good (a call still on it gets a :class:`RemoteError`)."""
        self._closed = True
        super().close()

    def collect(self) -> dict[str, Any]:
        """The answer to the last submitted job (for :meth:`submit`: the cloud's
        :func:`prepared_payload`; ``cpu_ms``: the child's CPU time for it).

        Raises:
            RemoteError: the child failed, died or exceeded ``timeout``.
        """
        with self._lock:
            if not self._pending:
                raise RemoteError('preparation process: nothing was submitted')
            self._pending = False
            return self._answer(time.monotonic() + self.timeout)


def _shared_file(size: int) -> int | None:
    """A file descriptor of ``size`` bytes of anonymous shared memory (Linux memfd), or None."""
    if size <= 0 or not hasattr(os, 'memfd_create'):
        return None
    try:
        fd = os.memfd_create('relato-points')
        os.ftruncate(fd, size)
    except OSError:
        return None
    return fd

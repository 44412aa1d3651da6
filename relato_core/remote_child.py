"""The child side of :mod:`relato_core.remote`: a registrar that answers jobs over a socket.

``python -m relato_core.remote_child FD [SHM_FD]`` is started by :mod:`relato_core.remote`'s
``RemoteRegistrar`` and ``RemotePreparer`` (never by hand): it reads its settings from the
socket, builds its own :class:`~relato_core.registrar.Registrar`, says ready and answers one
job at a time (``register``, ``prepare``, ``prepare_shm``, ``estimate``) until it gets ``None``
or the pipe closes.
"""

from __future__ import annotations

import mmap
import os
import signal
import sys
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.errors import RelatoError

__all__ = ['main', 'prepared_payload', 'serve']


def prepared_payload(
    registrar: Any, points: np.ndarray, seed: np.ndarray | None = None
) -> dict[str, Any]:
    """One cloud prepared by ``registrar``, as plain numpy arrays (what
    :meth:`~relato_core.stages.prepare.Preparer.adopt` takes).

    For the network the cloud is also encoded (moved by ``seed``, where the network's first
    pass starts: the source of a seeded pair), and the encoding stays here, in the estimator's
    cache: the ``estimate`` job that follows matches the pair in this process (tensors would
    not cross anyway: ``Connection.send`` pickles with multiprocessing's ``ForkingPickler``,
    for which torch registers shared-memory reductions that only work between processes that
    ``multiprocessing`` itself started; the target's encoding comes over as numpy).
    """
    cloud = registrar.prepare(points)
    if cloud.net_points is not None and len(cloud.points) and registrar.abilities.can_encode:
        registrar.coarse.encode(cloud, seed)
    return {
        'points': cloud.points,
        'net_points': cloud.net_points,
        'num_valid': cloud.num_valid,
        'length': cloud.length,
        'prepared': cloud.prepared,
    }


def _estimate(
    registrar: Any,
    source: Any,
    target: Any,
    encoding: dict,
    seed: np.ndarray | None = None,
    passes: int | None = None,
) -> dict[str, Any]:
    """The network's estimate of the last prepared source onto ``target`` (a PreparedCloud
    whose encoding, made by the caller, is ``encoding``) from ``seed`` in at most ``passes``
    passes, as plain numpy."""
    if source is None:
        raise RelatoError("an 'estimate' job needs a 'prepare' job before it")
    net = registrar.network()
    net.adopt(target, encoding)
    est = net.estimate(source, target, seed, passes=passes)
    return {
        'coarse': est.coarse,
        'refined': est.refined,
        'candidates': list(est.candidates),
        'timings': est.timings,
        'passes': est.passes,
        'unfinished': est.unfinished,
    }


def serve(conn: Any, shm: Any = None) -> None:
    """The child: read its settings, build a registrar, say ready, answer until ``None``.

    ``shm``: a memory map shared with the parent, where ``prepare_shm`` jobs find their points.
    """
    # Ctrl-C in a terminal reaches the whole process group: the parent decides when the child
    # ends (``None`` or a closed pipe), so the child does not die mid-answer with a traceback
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        config, nice, threads = conn.recv()
    except (EOFError, OSError):
        return
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:
            pass
    os.environ.setdefault('OMP_NUM_THREADS', str(threads))
    try:
        import torch

        torch.set_num_threads(threads)
        # imported here, after OMP_NUM_THREADS is set: the registrar's stages load torch
        from relato_core.registrar import Registrar

        registrar = Registrar(RelatoConfig.from_dict(config))
        registrar.warm_up(helper=False)  # no grandchild
    except Exception as err:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(('error', f'{type(err).__name__}: {err}'))
        return
    conn.send(('ready', os.getpid()))
    last: Any = None  # the last 'prepare' job's PreparedCloud: the source of an 'estimate'
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        if job is None:
            return
        kind, args = job
        try:
            registrar.clear_cache()  # every call is new work: nothing to reuse, nothing stale
            cpu = time.process_time()
            if kind == 'prepare_shm':  # n points (float32 xyz) at the start of the shared map
                n, seed = args
                xyz = np.frombuffer(shm, np.float32, 3 * n).reshape(-1, 3)
                kind, args = 'prepare', (xyz, seed)
            if kind == 'prepare':  # its encoding stays here, for the 'estimate' job
                answer = prepared_payload(registrar, *args)
                last = answer['prepared']
            elif kind == 'estimate':
                answer = _estimate(registrar, last, *args)
            else:
                source, target, guess = args
                answer = registrar.register(source, target, initial_guess=guess)
            if isinstance(answer, dict):
                answer['cpu_ms'] = (time.process_time() - cpu) * 1e3
            reply = ('ok', answer)
        except Exception as err:  # noqa: BLE001 - one bad pair must not end the service
            reply = ('error', f'{type(err).__name__}: {err}')
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return


def main(argv: list[str] | None = None) -> None:
    """The child's entry point: ``python -m relato_core.remote_child FD [SHM_FD]``."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) not in (1, 2) or not all(a.isdigit() for a in args):
        raise SystemExit(
            'usage: python -m relato_core.remote_child FD [SHM_FD] (started by RemoteRegistrar)'
        )
    shm = None
    if len(args) == 2:
        fd = int(args[1])
        shm = mmap.mmap(fd, os.fstat(fd).st_size)
        os.close(fd)
    serve(Connection(int(args[0])), shm)


if __name__ == '__main__':
    main()

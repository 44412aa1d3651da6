"""The one registry of registration methods: ours and the peers, by name.

Every entry builds an object with ``register(source, target, initial_guess=None)`` returning a
:class:`~relato_core.protocol.RegistrationResult`; the benchmark and ``relato register`` use
only that. Adding a peer: one file in ``relato_lab/peers/`` and one line here.

Example:
    >>> method = make_method('gicp')  # doctest: +SKIP
    >>> method.register(source, target).transform  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from relato_core.config import RelatoConfig
from relato_core.errors import ConfigError
from relato_core.protocol import Registration

__all__ = ['METHODS', 'PEERS', 'make_method']


def _relato(config: RelatoConfig) -> Registration:
    from relato_core.registrar import Registrar

    return Registrar(config)


def _peer(module: str, cls: str) -> Callable[[RelatoConfig], Registration]:
    def build(config: RelatoConfig) -> Registration:
        peer = getattr(importlib.import_module(f'relato_lab.peers.{module}'), cls)
        return peer(verify=config.verify)

    return build


# name -> factory(config)
METHODS: dict[str, Callable[[RelatoConfig], Any]] = {
    'relato': _relato,
    'icp': _peer('icp', 'PointToPlaneICP'),
    'gicp': _peer('gicp', 'SmallGICP'),
    'fpfh_ransac': _peer('fpfh_ransac', 'FpfhRansac'),
    'fgr': _peer('fgr', 'FastGlobalRegistration'),
    'kiss_icp': _peer('kiss', 'KissICPPair'),
    'kiss_matcher': _peer('kiss_matcher', 'KissMatcher'),
}
PEERS = [name for name in METHODS if name != 'relato']


def make_method(name: str, config: RelatoConfig | None = None) -> Registration:
    """Builds the method ``name`` (a key of :data:`METHODS`).

    Raises:
        ConfigError: unknown name.
    """
    if name not in METHODS:
        raise ConfigError(f'unknown method {name!r}; choose from {sorted(METHODS)}')
    return METHODS[name](config or RelatoConfig())

"""relato_core.baselines: the peers, behind one interface, in an explicit registry.

``make_baseline(name, **settings)`` builds the :class:`PairRegistrar` that ``BASELINES[name]``
(module, class) names; ``.register(source, target)``
returns a :class:`BaselineResult`. Each module states the settings it uses and where they come
from. The heavy libraries (open3d, small_gicp, kiss_icp) load only when a peer is built.
"""

from __future__ import annotations

import importlib
from typing import Any

from relato_core.baselines.base import BaselineResult, PairRegistrar, inlier_score

__all__ = ['BASELINES', 'BaselineResult', 'PairRegistrar', 'inlier_score', 'make_baseline']

# name -> (module, class)
BASELINES: dict[str, tuple[str, str]] = {
    'icp': ('relato_core.baselines.icp', 'PointToPlaneICP'),
    'gicp': ('relato_core.baselines.gicp', 'SmallGICP'),
    'fpfh_ransac': ('relato_core.baselines.fpfh_ransac', 'FpfhRansac'),
    'fgr': ('relato_core.baselines.fgr', 'FastGlobalRegistration'),
    'kiss_icp': ('relato_core.baselines.kiss', 'KissICPPair'),
}


def make_baseline(name: str, **settings: Any) -> PairRegistrar:
    """Builds the peer ``name`` (a key of :data:`BASELINES`).

    Raises:
        ConfigError: unknown name.
    """
    from relato_core.errors import ConfigError

    if name not in BASELINES:
        raise ConfigError(f'unknown baseline {name!r}; choose from {sorted(BASELINES)}')
    module, cls = BASELINES[name]
    return getattr(importlib.import_module(module), cls)(**settings)

"""What a parameter change rebuilds, asked of the components (no list of sections kept here).

Each factory the node builds from declares the config sections it reads
(:func:`relato_core.stage_registry.reads`): the registrars (every stage, the network), the
odometry (its local-map tracker), the cross-check. A change rebuilds every component that reads
a changed section; the odometry takes the sections its ``reconfigure`` declares (``node``,
``deskew``) in place and is built anew (a new local map, the pose kept) for the others.

Example:
    >>> plan = plan_rebuild(RelatoConfig(), RelatoConfig().replace('refine', neighbours=12))
    >>> plan.registrars, plan.odometry, plan.network
    (True, True, False)
"""

from __future__ import annotations

from dataclasses import dataclass

from relato_core.config import RelatoConfig
from relato_core.odometry import (
    TrackingOdometry,
    get_crosscheck,
    get_odometry,
    global_config,
)
from relato_core.registrar import Network, Registrar
from relato_core.stage_registry import reads, sections_read
from relato_ros.parameters import changed_sections

__all__ = ['Rebuild', 'build_odometry', 'build_registrars', 'plan_rebuild']


@reads(Registrar, global_config)
def build_registrars(
    cfg: RelatoConfig, network: Network | None = None
) -> tuple[Registrar, Registrar]:
    """Two registrars for ``cfg`` (odometry, service) sharing one network.

    Two pipelines, so that ``register_clouds`` calls never make a scan wait (nor evict the
    odometry's cached reference cloud); one set of weights in memory.

    Args:
        cfg: the config in force.
        network: a network to keep (its sections did not change); default: one loaded now.

    Raises:
        WeightsError: the coarse stage needs the network and the weights cannot be loaded.
    """
    odometry = Registrar(global_config(cfg), network=network)
    if odometry.abilities.needs_network:
        odometry.network()  # load now: a bad checkpoint fails the parameter change, not a scan
    return odometry, Registrar(cfg, network=odometry.network)


@reads(get_odometry, get_crosscheck)
def build_odometry(cfg: RelatoConfig, registrar: Registrar) -> TrackingOdometry:
    """The tracking odometry over ``registrar``, with a cross-check sharing its network.

    No cross-check without a global stage (``pipeline.coarse: none``) or without tracking.
    """
    return get_odometry(cfg, registrar, get_crosscheck(cfg, registrar.network))


@dataclass(frozen=True)
class Rebuild:
    """What one change needs (each flag: a changed section is read by that component).

    Attributes:
        changed: the sections whose values changed.
        registrars: new registrars (odometry's global path and the service's).
        network: a new network too (else the registrars keep the one loaded).
        odometry: a new odometry (a new local map; the pose goes on).
        crosscheck: a new cross-check registrar (an odometry kept in place gets it).
    """

    changed: frozenset[str]
    registrars: bool = False
    network: bool = False
    odometry: bool = False
    crosscheck: bool = False

    def __or__(self, other: Rebuild) -> Rebuild:
        """Both changes' needs (an earlier change not applied yet, then this one)."""
        return Rebuild(
            self.changed | other.changed,
            self.registrars or other.registrars,
            self.network or other.network,
            self.odometry or other.odometry,
            self.crosscheck or other.crosscheck,
        )

    def describe(self) -> str:
        """``'rebuilt registrars, odometry (new local map)'`` or ``'applied in place'``."""
        parts = [name for name, flag in (('registrars', self.registrars),
                                         ('network', self.network),
                                         ('odometry (a new local map)', self.odometry),
                                         ('cross-check', self.crosscheck)) if flag]  # fmt: skip
        return 'rebuilt ' + ', '.join(parts) if parts else 'applied in place'


def plan_rebuild(old: RelatoConfig, new: RelatoConfig) -> Rebuild:
    """What the change ``old -> new`` rebuilds, from the sections each component reads."""
    changed = frozenset(changed_sections(old, new))
    in_place = sections_read(TrackingOdometry.reconfigure)
    return Rebuild(
        changed,
        registrars=bool(changed & sections_read(build_registrars)),
        network=bool(changed & sections_read(Network)),
        odometry=bool(changed & (sections_read(get_odometry) - in_place)),
        crosscheck=bool(changed & sections_read(get_crosscheck)),
    )

"""The names of the switchable stages and what each coarse stage can do: the registry answers.

A small module with no heavy import (config validation reads it; the stages' factories are
keyed by the same names, :mod:`relato_core.stages`). Code that must know what the configured
coarse stage does asks :func:`coarse_abilities`, never its name.

Example:
    >>> coarse_abilities('network').needs_network
    True
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    'COARSE_ABILITIES',
    'FALLBACK_NAMES',
    'REFINER_NAMES',
    'CoarseAbilities',
    'coarse_abilities',
]


@dataclass(frozen=True)
class CoarseAbilities:
    """What a coarse stage (``pipeline.coarse``) can do.

    Attributes:
        needs_network: it runs the network (the weights are loaded, the clouds get its input).
        accepts_seed: an initial guess can be where its first pass starts.
        can_encode: a cloud can be encoded ahead of the call (priming, the helper process).
        estimates: it makes a global estimate from no prior (``False``: the guess or identity).
        checked_by_fallback: its answer may lie outside the refiner's basin, so the classical
            fallback checks it when it is not clearly right.
        stops_early: it can stop after its first pass (``passes=1``) and say whether it
            wanted more (``Coarse.unfinished``), so a pipeline can run them only when needed.
    """

    needs_network: bool = False
    accepts_seed: bool = False
    can_encode: bool = False
    estimates: bool = True
    checked_by_fallback: bool = False
    stops_early: bool = False


# pipeline.coarse -> its abilities (relato_core.stages.coarse.COARSE holds the factories)
COARSE_ABILITIES: dict[str, CoarseAbilities] = {
    'network': CoarseAbilities(
        needs_network=True,
        accepts_seed=True,
        can_encode=True,
        checked_by_fallback=True,
        stops_early=True,
    ),
    'fpfh': CoarseAbilities(),
    'none': CoarseAbilities(estimates=False),
}
# pipeline.refine (relato_core.stages.refine.REFINERS) and pipeline.fallback (FALLBACKS)
REFINER_NAMES: tuple[str, ...] = ('gicp', 'point_to_plane', 'none')
FALLBACK_NAMES: tuple[str, ...] = ('fpfh', 'none')


def coarse_abilities(name: str) -> CoarseAbilities:
    """The abilities of the coarse stage ``name`` (a key of :data:`COARSE_ABILITIES`).

    Raises:
        KeyError: unknown name (a validated config has a known one).
    """
    return COARSE_ABILITIES[name]

"""The names of the switchable stages and what each coarse stage can do: the registry answers.

A small module with no heavy import (config validation reads it; the stages' factories are
keyed by the same names, :mod:`relato_core.stages`). Code that must know what the configured
coarse stage does asks :func:`coarse_abilities`, never its name.

Each factory also declares the config sections it reads (:func:`reads`): whoever rebuilds a
component on a parameter change asks :func:`sections_read` of its factory, so that a change to
any section a stage reads reaches it (there is no list of "sections that need a rebuild" to
keep beside the stages). A factory that composes others names them, and their sections count.

Example:
    >>> coarse_abilities('network').needs_network
    True
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

__all__ = [
    'COARSE_ABILITIES',
    'FALLBACK_NAMES',
    'REFINER_NAMES',
    'CoarseAbilities',
    'coarse_abilities',
    'reads',
    'sections_read',
]

_T = TypeVar('_T')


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


def reads(*parts: Any) -> Callable[[_T], _T]:
    """Declares the config sections a factory (or a class built from a config) reads.

    Args:
        *parts: section names (``'verify'``), other factories or classes it builds from the
            same config (their declared sections count), or ``'module:name'`` for one that
            is imported lazily (resolved when asked).

    Example:
        >>> @reads('hypotheses')
        ... def get_hypotheses(config): ...
        >>> sorted(sections_read(get_hypotheses))
        ['hypotheses']
    """

    def declare(factory: _T) -> _T:
        factory.reads_parts = parts  # type: ignore[attr-defined]
        return factory

    return declare


def sections_read(*parts: Any) -> frozenset[str]:
    """The config sections read by ``parts`` (section names, declared factories or classes,
    ``'module:name'`` references), composed factories included.

    Raises:
        TypeError: a factory that declares nothing (declare it with :func:`reads`).
    """
    out: set[str] = set()
    for part in parts:
        if isinstance(part, str) and ':' in part:
            module, _, name = part.partition(':')
            part = getattr(importlib.import_module(module), name)
        if isinstance(part, str):
            out.add(part)
            continue
        declared = getattr(part, 'reads_parts', None)
        if declared is None and isinstance(getattr(part, 'sections', None), tuple):
            declared = part.sections  # a stage class that names its sections as an attribute
        if declared is None:
            raise TypeError(
                f'{part!r} declares no config sections (relato_core.stage_registry.reads)'
            )
        out |= sections_read(*declared)
    return frozenset(out)

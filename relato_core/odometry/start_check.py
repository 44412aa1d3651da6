"""The alias check of a scan tracked without a motion model.

At a start, after a reset or a replaced reference, the tracker refines from no motion at all and
may correct it by up to ``tracking.start_correction``: in a corridor of identical doors that
reaches the next door, which fits as well as the truth. With no prediction to tell them apart
the answer gets what the pair pipeline's verification gives any answer without a prior: the
search for aliases (:func:`relato_core.ambiguity.ambiguity`, against the reference scan, whose
normals and KD-tree the tracker has built). An aliased answer is not trusted; the global path
then decides (and refuses it with its reason where the world repeats).
"""

from __future__ import annotations

import numpy as np

from relato_core.ambiguity import AmbiguitySettings, AmbiguityTarget, ambiguity
from relato_core.odometry.local_map import TrackScan

__all__ = ['start_alias']


def start_alias(
    scan: TrackScan, reference: TrackScan, increment: np.ndarray, settings: AmbiguitySettings
) -> str:
    """Why the tracked ``increment`` (``T_ref_curr``) of ``scan`` onto ``reference`` is
    aliased, or ``''`` when no distinct pose fits nearly as well."""
    target = AmbiguityTarget(
        reference.points, np.asarray(reference.cloud.normals())[:, :3], reference.cloud,
        reference.tree,
    )  # fmt: skip
    found = ambiguity(scan.points, target, increment, settings)
    return found.message() if found.ambiguous else ''

"""Saved maps and relocalisation in them, at any yaw and with no initial guess (ROS-free).

* :mod:`~relato_core.localisation.mapfile`: the map artifact (:func:`load_map`,
  :func:`save_map`, :class:`MapError`);
* :mod:`~relato_core.localisation.builder`: :class:`MapBuilder` (keyframes, the merged map);
* :mod:`~relato_core.localisation.descriptor`: Scan Context and its yaw-invariant ring key;
* :mod:`~relato_core.localisation.relocaliser`: :class:`Relocaliser` (retrieve, register,
  refine, verify, decide).
"""

from relato_core.localisation.builder import MapBuilder
from relato_core.localisation.mapfile import MAP_VERSION, MapData, MapError, load_map, save_map
from relato_core.localisation.relocaliser import Answer, Relocalisation, Relocaliser

__all__ = [
    'MAP_VERSION',
    'Answer',
    'MapBuilder',
    'MapData',
    'MapError',
    'Relocalisation',
    'Relocaliser',
    'load_map',
    'save_map',
]

"""KISS-ICP's adaptive correspondence threshold (Vizzo et al., RA-L 2023, ``threshold.py``).

``sigma`` is the RMS of past model deviations (prediction vs. result) that exceeded
``min_motion``; the local-map tracker matches within ``3 sigma``.
"""

from __future__ import annotations

import numpy as np

__all__ = ['AdaptiveThreshold']


class AdaptiveThreshold:
    """KISS-ICP's adaptive correspondence threshold (``sigma``; use ``3 sigma`` as distance).

    Args:
        initial: sigma (m) before any motion has been seen.
        min_motion: deviations whose model error (m) is at most this are not counted.
        max_range: m; turns a rotation error into metres (``2 r sin(theta / 2)``).
    """

    def __init__(self, initial: float, min_motion: float, max_range: float) -> None:
        self.initial, self.min_motion, self.max_range = initial, min_motion, max_range
        self.reset()

    def reset(self) -> None:
        self._sse, self._count = 0.0, 0

    @property
    def sigma(self) -> float:
        return self.initial if self._count == 0 else float(np.sqrt(self._sse / self._count))

    def update(self, deviation: np.ndarray) -> None:
        """Counts one ``(4, 4)`` deviation ``inv(prediction) @ result``."""
        cos = np.clip((np.trace(deviation[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        theta = float(np.arccos(cos))
        error = float(np.linalg.norm(deviation[:3, 3])) + 2.0 * self.max_range * np.sin(theta / 2)
        if error > self.min_motion:
            self._sse += error * error
            self._count += 1

"""Spinning-lidar models of the simulator, as data: one ``LidarModel`` per sensor.

Each model holds what its maker publishes: the beam elevations (Velodyne's per-laser tables;
Ouster's uniform spacing over the model's vertical field of view), the azimuth resolution at
10 Hz (columns per revolution), the range limits and the range noise. Dropout is not on any
datasheet; every model keeps the HDL-64E model's base rate (the simulator adds material and
range terms to it).

Timing (rolling acquisition): the sensor turns clockwise seen from above (Velodyne and Ouster
alike: azimuth, counted counter-clockwise from +x, decreases with time) at ``rotation_hz``; a
revolution starts at ``start_azimuth_deg`` (180: behind the sensor, where Ouster splits its
frames and where KITTI's scans have their seam), and a scan is stamped at its start, as the
drivers do (Ouster always; Velodyne with ``timestamp_first_packet``). Every beam of a column is
taken as firing at the column's time (Velodyne fires the lasers of a column a few microseconds
apart, Ouster all at once; 55 us at 15 m/s is under 1 mm).

Per-point time in the drivers' PointCloud2 (``time_field``): Ouster ``t``, uint32 ns since the
scan's start; Velodyne ``time``, float32 s relative to the stamp.

Example:
    >>> sensor_model('vlp16').num_rays
    28800
    >>> sorted(SENSORS)[:3]
    ['hdl32', 'hdl64', 'os0-32']
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from relato_core.errors import DataError
from relato_core.point_times import field_of, times_from_azimuth

__all__ = [
    'HDL32E_ELEVATIONS_BY_LASER',
    'HDL64E',
    'SENSORS',
    'VENDORS',
    'VLP16_ELEVATIONS_BY_LASER',
    'LidarModel',
    'ouster_elevations',
    'sensor_model',
]

VENDORS = ('velodyne', 'ouster')


def _hdl64e_elevations() -> tuple[float, ...]:
    # Upper block: 32 lasers +2.0 .. -8.33 deg (~1/3 deg apart); lower block: 32 lasers
    # -8.83 .. -24.9 deg (~1/2 deg apart), as the HDL-64E data sheet and KITTI's rings show.
    lasers = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)])
    return tuple(lasers.tolist())


# Velodyne HDL-32E User's Manual, vertical angle of laser IDs 0..31 (firing order).
HDL32E_ELEVATIONS_BY_LASER = (
    -30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33,
    -25.33, -4.00, -24.00, -2.67, -22.67, -1.33, -21.33, 0.00,
    -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00, 5.33,
    -14.67, 6.67, -13.33, 8.00, -12.00, 9.33, -10.67, 10.67,
)  # fmt: skip
# Velodyne VLP-16 User Manual, vertical angle of laser IDs 0..15 (firing order).
VLP16_ELEVATIONS_BY_LASER = (
    -15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0,
    -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0,
)  # fmt: skip


def _top_first(elevations: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(sorted((float(e) for e in elevations), reverse=True))


def ouster_elevations(beams: int, vfov_deg: float, spacing: str = 'uniform') -> tuple[float, ...]:
    """Beam elevations of an Ouster sensor, top first.

    Args:
        beams: channels (32, 64, 128).
        vfov_deg: vertical field of view (OS0 90, OS1 45, OS2 22.5).
        spacing: ``'uniform'`` (``+vfov/2 .. -vfov/2``, evenly) or ``'below-horizon'`` (the
            same number of beams, evenly from 0 down to ``-vfov/2``).

    Returns:
        ``(beams,)`` degrees.

    Raises:
        DataError: unknown spacing or a non-positive size.
    """
    if beams < 1 or vfov_deg <= 0:
        raise DataError(f'ouster_elevations: beams {beams} and vfov {vfov_deg} must be > 0')
    if spacing == 'uniform':
        top = vfov_deg / 2
    elif spacing == 'below-horizon':
        top = 0.0
    else:
        raise DataError(f"spacing must be 'uniform' or 'below-horizon', got {spacing!r}")
    return tuple(np.linspace(top, -vfov_deg / 2, beams).tolist())


@dataclass(frozen=True)
class LidarModel:
    """A spinning lidar (the defaults are the Velodyne HDL-64E as mounted on KITTI's car).

    Attributes:
        elevations_deg: beam elevations, top first (ring ``r`` is the ``r``-th of them).
        azimuth_steps: columns (firings per beam) per revolution.
        max_range: m; farther hits are lost.
        min_range: m; nearer hits are lost.
        range_noise: m; Gaussian range noise (sigma), scaled per material.
        dropout: base probability that a return is lost (grows with range and per material).
        height: m; sensor height above the ground.
        threads: Embree threads (0: all cores).
        name: the model's key in ``SENSORS``.
        vendor: ``'velodyne'`` or ``'ouster'``: whose per-point time convention applies.
        rotation_hz: revolutions per second (the time one scan takes is ``1 / rotation_hz``).
        start_azimuth_deg: azimuth of the first column of a scan (counter-clockwise from +x).
        clockwise: the head turns clockwise seen from above (azimuth decreases with time).
        source: the datasheet or manual the numbers come from.
    """

    elevations_deg: tuple[float, ...] = _hdl64e_elevations()
    azimuth_steps: int = 2083
    max_range: float = 120.0
    min_range: float = 1.5
    range_noise: float = 0.02
    dropout: float = 0.05
    height: float = 1.73
    threads: int = 0
    name: str = 'hdl64'
    vendor: str = 'velodyne'
    rotation_hz: float = 10.0
    start_azimuth_deg: float = 180.0
    clockwise: bool = True
    source: str = 'Velodyne HDL-64E S2 datasheet; KITTI (Geiger et al. 2013) rings'

    def __post_init__(self) -> None:
        if len(self.elevations_deg) < 1 or self.azimuth_steps < 8:
            raise DataError(f'{self.name}: needs beams and at least 8 azimuth steps')
        if not 0 <= self.dropout < 1 or self.range_noise < 0 or self.max_range <= 0:
            raise DataError(f'{self.name}: dropout in [0, 1), range_noise >= 0, max_range > 0')
        if not 0 <= self.min_range < self.max_range:
            raise DataError(f'{self.name}: needs 0 <= min_range < max_range')
        if self.vendor not in VENDORS or self.rotation_hz <= 0:
            raise DataError(f'{self.name}: vendor one of {VENDORS}, rotation_hz > 0')

    @property
    def num_rays(self) -> int:
        """Rays per revolution (beams x azimuth steps)."""
        return len(self.elevations_deg) * self.azimuth_steps

    @property
    def period(self) -> float:
        """Seconds one revolution (one scan) takes."""
        return 1.0 / self.rotation_hz

    @property
    def time_field(self) -> str:
        """The PointCloud2 field the vendor's driver writes the per-point time into."""
        return field_of(self.vendor)

    def azimuths(self, phase: float = 0.0) -> np.ndarray:
        """``(azimuth_steps,)`` float64 azimuth of each column, radians CCW from +x."""
        return phase + np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)

    def directions(self, phase: float = 0.0) -> np.ndarray:
        """Unit ray directions in the sensor frame, ring-major (top ring first), azimuth CCW.

        Args:
            phase: azimuth offset of the first column, radians.

        Returns:
            ``(num_rays, 3)`` float32; ray ``i`` is ring ``i // azimuth_steps``, column
            ``i % azimuth_steps``.
        """
        elev = np.radians(np.asarray(self.elevations_deg, dtype=np.float64))
        az = self.azimuths(phase)
        ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
        dirs = np.empty((len(elev), self.azimuth_steps, 3), dtype=np.float32)
        dirs[..., 0] = ce * np.cos(az)
        dirs[..., 1] = ce * np.sin(az)
        dirs[..., 2] = se
        return dirs.reshape(-1, 3)

    def column_times(self, phase: float = 0.0) -> np.ndarray:
        """``(azimuth_steps,)`` float64 seconds from the scan's start at which each column fires.

        The same rule as ``relato_core.point_times.times_from_azimuth`` (in ``[0, period)``).
        """
        return times_from_azimuth(
            self.azimuths(phase),
            self.period,
            clockwise=self.clockwise,
            start_azimuth=math.radians(self.start_azimuth_deg),
        )


class HDL64E(LidarModel):
    """The Velodyne HDL-64E as mounted on KITTI's car (``LidarModel``'s defaults).

    KITTI's own scans have 0.172 deg azimuth steps (~2080 per ring, ~120k points), so that is
    the default; 4000 (0.09 deg) doubles the density.
    """


def _velodyne(name: str, elevations: tuple[float, ...], **kw: object) -> LidarModel:
    return LidarModel(elevations_deg=_top_first(elevations), name=name, **kw)  # type: ignore[arg-type]


def _ouster(name: str, beams: int, vfov_deg: float, **kw: object) -> LidarModel:
    kw.setdefault('azimuth_steps', 1024)  # lidar_mode 1024x10 (512, 1024 or 2048 columns)
    return LidarModel(
        elevations_deg=ouster_elevations(beams, vfov_deg),
        name=name,
        vendor='ouster',
        **kw,  # type: ignore[arg-type]
    )


# name -> model. Ranges are the datasheet's for an 80 % Lambertian target; range_noise is the
# datasheet's 1-sigma precision (accuracy for Velodyne). The Ouster Rev 6/7 ranges and
# precisions below are as recalled from those datasheets, not re-checked against the PDFs (the
# first-generation OS-1 values are: 0.8-120 m, +/- 1.5 cm at SNR > 250, 33.2 deg / 45 deg).
SENSORS: dict[str, LidarModel] = {
    # Velodyne HDL-64E S2 (KITTI): 64 lasers +2.0 .. -24.9 deg, 0.17 deg at 10 Hz, 120 m, 2 cm.
    'hdl64': HDL64E(),
    # Velodyne HDL-32E datasheet and User's Manual: 32 lasers +10.67 .. -30.67 deg (1.33 deg),
    # firing cycle 46.08 us (2170 columns at 10 Hz, 0.166 deg), 1-100 m, accuracy < 2 cm.
    'hdl32': _velodyne(
        'hdl32',
        HDL32E_ELEVATIONS_BY_LASER,
        azimuth_steps=2170,
        min_range=1.0,
        max_range=100.0,
        range_noise=0.02,
        source='Velodyne HDL-32E datasheet and User Manual (vertical angles per laser ID)',
    ),
    # Velodyne VLP-16 (Puck) datasheet and User Manual: 16 lasers +15 .. -15 deg (2 deg),
    # 0.2 deg at 10 Hz (1800 columns), 100 m, accuracy +/- 3 cm; min range 0.5 m (driver's).
    'vlp16': _velodyne(
        'vlp16',
        VLP16_ELEVATIONS_BY_LASER,
        azimuth_steps=1800,
        min_range=0.5,
        max_range=100.0,
        range_noise=0.03,
        source='Velodyne VLP-16 datasheet and User Manual (vertical angles per laser ID)',
    ),
    # Ouster OS0-32 datasheet (Rev 6/7): 90 deg vertical FoV (+45 .. -45), uniform beams,
    # 1024 x 10 Hz, 0.5-75 m (80 %), precision ~1.5-5 cm.
    'os0-32': _ouster(
        'os0-32',
        32,
        90.0,
        min_range=0.5,
        max_range=75.0,
        range_noise=0.02,
        source='Ouster OS0 datasheet (Rev 6/7): 90 deg vertical FoV, uniform beam spacing',
    ),
    # Ouster OS0-64 / OS0-128 (the same datasheet: the OS0 family shares its optics): 90 deg
    # vertical FoV, uniform beams, 1024 x 10 Hz, 0.5-75 m; the hand-held mappers' sensor.
    'os0-64': _ouster(
        'os0-64',
        64,
        90.0,
        min_range=0.5,
        max_range=75.0,
        range_noise=0.02,
        source='Ouster OS0 datasheet (Rev 6/7): 90 deg vertical FoV, uniform beam spacing',
    ),
    'os0-128': _ouster(
        'os0-128',
        128,
        90.0,
        min_range=0.5,
        max_range=75.0,
        range_noise=0.02,
        source='Ouster OS0 datasheet (Rev 6/7): 90 deg vertical FoV, uniform beam spacing',
    ),
    # Ouster OS1-64 / OS1-128 datasheet (Rev 6): 45 deg vertical FoV (+22.5 .. -22.5), uniform
    # beams, 1024 x 10 Hz, 0.5-120 m (80 %), precision ~1.5-3 cm.
    'os1-64': _ouster(
        'os1-64',
        64,
        45.0,
        min_range=0.5,
        max_range=120.0,
        range_noise=0.02,
        source='Ouster OS1 datasheet (Rev 6): 45 deg vertical FoV, uniform beam spacing',
    ),
    'os1-128': _ouster(
        'os1-128',
        128,
        45.0,
        min_range=0.5,
        max_range=120.0,
        range_noise=0.02,
        source='Ouster OS1 datasheet (Rev 6): 45 deg vertical FoV, uniform beam spacing',
    ),
    # The first-generation OS-1-64 (firmware 1.x/2.0, the sample in ../shared/data/
    # ouster_samples): +16.6 .. -16.6 deg (33.2 deg), 0.8-120 m, +/- 1.5 cm at high SNR.
    'os1-64-gen1': _ouster(
        'os1-64-gen1',
        64,
        33.2,
        min_range=0.8,
        max_range=120.0,
        range_noise=0.015,
        source='Ouster OS-1 datasheet (gen 1): 64 and 16 channels +16.6 .. -16.6 deg',
    ),
    # Ouster OS2-128 datasheet (Rev 6): 22.5 deg vertical FoV (+11.25 .. -11.25), uniform
    # beams, 1024 x 10 Hz, 1-240 m (80 %), precision ~2.5-8 cm.
    'os2-128': _ouster(
        'os2-128',
        128,
        22.5,
        min_range=1.0,
        max_range=240.0,
        range_noise=0.03,
        source='Ouster OS2 datasheet (Rev 6): 22.5 deg vertical FoV, uniform beam spacing',
    ),
}


def sensor_model(name: str, **overrides: object) -> LidarModel:
    """The model called ``name`` (a key of ``SENSORS``), with fields replaced by ``overrides``.

    Example:
        >>> sensor_model('os1-64', azimuth_steps=2048).num_rays
        131072

    Raises:
        DataError: unknown name or field, or an invalid value.
    """
    import dataclasses

    try:
        model = SENSORS[name]
    except KeyError as err:
        raise DataError(f'unknown sensor {name!r}; use one of {sorted(SENSORS)}') from err
    fields = {f.name for f in dataclasses.fields(LidarModel)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise DataError(f'sensor fields {unknown} do not exist ({sorted(fields)})')
    return dataclasses.replace(model, **overrides) if overrides else model

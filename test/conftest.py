"""Shared fixtures: where the real KITTI data is, and a private ROS domain."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get('RELATO_DATA', ROOT.parent / 'shared' / 'data')).resolve()
KITTI00 = SHARED_DATA / 'kitti_odometry_00'
RAW22 = SHARED_DATA / 'kitti_raw_drive_22frames'


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f'real KITTI data not found at {path} (set RELATO_DATA to ../shared/data)')
    return path


@pytest.fixture(scope='session')
def kitti00() -> Path:
    """``../shared/data/kitti_odometry_00`` (skips with a reason where it is absent)."""
    return _need(KITTI00)


@pytest.fixture(scope='session')
def kitti00_seq() -> Path:
    """The sequence folder ``kitti_odometry_00/sequences/00``."""
    return _need(KITTI00 / 'sequences' / '00')


@pytest.fixture(scope='session')
def raw22() -> Path:
    return _need(RAW22)

"""The config sections each factory declares (``stage_registry.reads``) are the ones it reads.

Each component is built from a config that records which of its sections are read (while it
is built and while it registers a pair or tracks a scan): every section read must be declared,
else a run-time change of it would be accepted and never reach the component.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import fields
from typing import Any

import numpy as np
import pytest

from relato_core.config import RelatoConfig
from relato_core.odometry import get_crosscheck, get_odometry, get_tracking, global_config
from relato_core.registrar import Network, Registrar
from relato_core.stage_registry import reads, sections_read

SECTIONS = frozenset(f.name for f in fields(RelatoConfig))


class _Record:
    seen: set[str] = set()
    paused = 0


@contextmanager
def _paused() -> Iterator[None]:
    _Record.paused += 1
    try:
        yield
    finally:
        _Record.paused -= 1


class RecordingConfig(RelatoConfig):
    """A config that notes each section read (not its own copying or validation)."""

    def __getattribute__(self, name: str) -> Any:
        if name in SECTIONS and not _Record.paused:
            _Record.seen.add(name)
        return super().__getattribute__(name)

    @classmethod
    def of(cls, cfg: RelatoConfig) -> RecordingConfig:
        with _paused():
            return cls(**{name: getattr(cfg, name) for name in SECTIONS})

    def validate(self) -> RecordingConfig:
        with _paused():
            super().validate()
        return self

    def to_dict(self) -> dict[str, Any]:
        with _paused():
            return super().to_dict()

    def replace(self, section: str, **values: Any) -> RecordingConfig:
        with _paused():
            return RecordingConfig.of(super().replace(section, **values))


@contextmanager
def recording() -> Iterator[set[str]]:
    _Record.seen = set()
    yield _Record.seen


def _cloud(seed: int, yaw: float = 0.0) -> np.ndarray:
    """A walled yard with posts (structure in every direction), ~6000 points."""
    rng = np.random.default_rng(seed)
    wall = np.c_[rng.uniform(-20, 20, 3000), np.full(3000, 15.0), rng.uniform(0, 3, 3000)]
    side = np.c_[np.full(2000, -12.0), rng.uniform(-15, 15, 2000), rng.uniform(0, 3, 2000)]
    posts = np.repeat(rng.uniform(-10, 10, (20, 2)), 50, axis=0)
    posts = np.c_[posts + rng.normal(0, 0.1, posts.shape), rng.uniform(0, 2, len(posts))]
    ground = np.c_[rng.uniform(-20, 20, (1500, 2)), np.full(1500, -1.5)]
    pts = np.vstack([wall, side, posts, ground])
    c, s = np.cos(yaw), np.sin(yaw)
    return pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


@pytest.mark.parametrize('coarse', ['network', 'fpfh', 'none'])
def test_the_registrar_reads_only_what_it_declares(coarse):
    cfg = RecordingConfig.of(RelatoConfig().replace('pipeline', coarse=coarse))
    with recording() as seen:
        registrar = Registrar(cfg)
        if registrar.abilities.needs_network:
            registrar.network()
        registrar.register(_cloud(0, 0.3), _cloud(1), initial_guess=np.eye(4))
    assert seen, 'nothing recorded: the recording config is not used'
    assert seen <= sections_read(Registrar), seen - sections_read(Registrar)


def test_the_network_reads_only_what_it_declares():
    cfg = RecordingConfig.of(RelatoConfig())
    with recording() as seen:
        Network(cfg)()
    assert seen and seen <= sections_read(Network), seen - sections_read(Network)


def test_the_odometry_reads_only_what_it_declares():
    cfg = RecordingConfig.of(
        RelatoConfig()
        .replace('tracking', crosscheck_process=False)
        .replace('pipeline', coarse='fpfh')
    )
    declared = sections_read(get_odometry, get_crosscheck, global_config)
    with recording() as seen:
        registrar = Registrar(global_config(cfg))
        crosscheck = get_crosscheck(cfg, registrar.network)
        odometry = get_odometry(cfg, registrar, crosscheck)
        seen.clear()  # the registrar's own reads are checked above: these are the odometry's
        get_tracking(cfg)
        get_odometry(cfg, registrar, crosscheck)
        get_crosscheck(cfg, registrar.network)
        global_config(cfg)
        for i in range(3):
            odometry.process(_cloud(i, 0.02 * i), i * 100_000_000, 'lidar')
    odometry.close()
    assert seen and seen <= declared, seen - declared


def test_a_factory_that_declares_nothing_is_an_error():
    def undeclared(config: RelatoConfig) -> None: ...

    with pytest.raises(TypeError, match='declares no config sections'):
        sections_read(undeclared)
    assert sections_read(reads('verify', 'relato_core.odometry:get_tracking')(undeclared)) == (
        {'verify'} | sections_read(get_tracking)
    )


def test_the_recorder_sees_an_undeclared_read():
    """The check above can fail: a factory reading a section it does not declare is seen."""

    @reads('verify')
    def sloppy(config: RelatoConfig) -> float:
        return config.verify.min_fitness + config.refine.max_correspondence

    with recording() as seen:
        sloppy(RecordingConfig.of(RelatoConfig()))
    assert not seen <= sections_read(sloppy) and seen - sections_read(sloppy) == {'refine'}

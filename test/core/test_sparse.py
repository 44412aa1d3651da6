"""Sparse and near-range clouds: the minimum range and grids derived from the cloud,
the sparse-cloud gates of verify, and the per-point time conventions defined once."""

from __future__ import annotations

import dataclasses

import numpy as np

from relato_core import point_times, pointcloud2
from relato_core.config import HypothesesConfig, RelatoConfig
from relato_core.preprocess import PreparedCloud, derived_min_range, preprocess, ring_spacing
from relato_core.stages.hypotheses import Distinct, Hypothesis
from relato_core.stages.prepare import Cloud
from relato_core.stages.verify import Verify


def _shell(rng: np.random.Generator, n: int, r_lo: float, r_hi: float) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (d * rng.uniform(r_lo, r_hi, size=(n, 1))).astype(np.float32)


def _room(rng: np.random.Generator, n: int = 20000, half: float = 3.0) -> np.ndarray:
    """Points on the walls, floor and ceiling of a ``2 half`` m cube around the sensor."""
    p = rng.uniform(-half, half, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -half, half)
    return p.astype(np.float32)


class TestMinRange:
    def test_a_street_scan_keeps_the_fixed_cut_of_its_ego_returns(self):
        rng = np.random.default_rng(0)
        ego = _shell(rng, 30, 1.2, 1.9)  # a car's own returns: a tiny share of the scan
        scene = _shell(rng, 50000, 4.0, 50.0)
        pts = np.concatenate([ego, scene])
        cfg = RelatoConfig().preprocess
        assert derived_min_range(pts, cfg) == cfg.min_range
        assert preprocess(pts, cfg).num_valid == len(scene)

    def test_an_indoor_scan_keeps_its_near_points(self):
        pts = _room(np.random.default_rng(1), half=1.5)  # every point within 2.6 m
        cfg = RelatoConfig().preprocess
        fixed = RelatoConfig.from_dict({'preprocess': {'adaptive': False}}).preprocess
        cut = derived_min_range(pts, cfg)
        assert cfg.min_range_floor <= cut < cfg.min_range
        kept = preprocess(pts, cfg).num_valid
        assert kept >= (1.0 - cfg.near_fraction) * len(pts) - 1
        assert kept > 2 * preprocess(pts, fixed).num_valid

    def test_fixed_when_not_adaptive(self):
        pts = _room(np.random.default_rng(2), half=1.5)
        cfg = RelatoConfig.from_dict({'preprocess': {'adaptive': False, 'min_range': 1.0}})
        assert derived_min_range(pts, cfg.preprocess) == 1.0


class TestGrids:
    def test_a_small_space_gets_a_finer_refiner_grid(self):
        pts = _room(np.random.default_rng(3), n=40000, half=2.5)
        cfg = RelatoConfig().preprocess
        fixed = RelatoConfig.from_dict({'preprocess': {'adaptive': False}}).preprocess
        a, b = preprocess(pts, cfg), preprocess(pts, fixed)
        assert len(b.refine_points) < cfg.min_refine_points
        assert a.refine_voxel_size < b.refine_voxel_size == fixed.refine_voxel_size
        assert len(a.refine_points) > 2 * len(b.refine_points)

    def test_a_large_sparse_scene_keeps_its_grid(self):
        rng = np.random.default_rng(4)
        pts = _shell(rng, 4000, 8.0, 40.0)  # few points far away: few rings of a street
        cfg = RelatoConfig().preprocess
        out = preprocess(pts, cfg)
        assert out.refine_voxel_size == cfg.refine_voxel_size
        assert out.voxel_size == cfg.voxel_size


def _verify(adaptive: bool = True) -> Verify:
    cfg = RelatoConfig.from_dict({'verify': {'adaptive': adaptive}})
    return Verify(lambda h, s, t: np.eye(6), Distinct(HypothesesConfig()), cfg.verify)


def _cloud(num_valid: int, spacing: float = 0.0) -> Cloud:
    prepared = PreparedCloud(np.zeros((0, 3)), np.zeros((0, 3)), num_valid, ring_spacing=spacing)
    return Cloud(np.zeros((0, 3)), None, num_valid, prepared=prepared)


def _rings(
    rng: np.random.Generator, elevations_deg: np.ndarray, per_ring: int = 1024
) -> np.ndarray:
    """A spinning sensor's scan in a street: every beam at its elevation all round, its
    returns from 3-40 m, 2 cm of range noise, a tenth of the firings missing."""
    az = np.tile(np.linspace(0.0, 2 * np.pi, per_ring, endpoint=False), len(elevations_deg))
    el = np.radians(np.repeat(elevations_deg, per_ring))
    r = rng.uniform(3.0, 40.0, size=az.shape) + rng.normal(0.0, 0.02, size=az.shape)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    return pts[rng.random(len(pts)) > 0.1].astype(np.float32)


class TestRingSpacing:
    """The beams' spacing, read from the points: what tells a sparse sensor from a dense one."""

    def test_the_spacing_of_16_and_64_beams(self):
        rng = np.random.default_rng(5)
        vlp16 = _rings(rng, np.linspace(-15.0, 15.0, 16), per_ring=1800)  # 2.0 deg, ~26k points
        hdl64 = _rings(rng, np.linspace(-24.9, 2.0, 64), per_ring=1800)  # 0.43 deg
        assert abs(ring_spacing(vlp16) - 2.0) < 0.15
        assert abs(ring_spacing(hdl64) - 0.43) < 0.1

    def test_a_cloud_without_rings_reads_as_dense(self):
        rng = np.random.default_rng(6)
        assert ring_spacing(_shell(rng, 50000, 3.0, 40.0)) < 1.0
        assert ring_spacing(np.zeros((10, 3), np.float32)) == 0.0  # too few to tell

    def test_preprocess_records_it(self):
        rng = np.random.default_rng(7)
        out = preprocess(_rings(rng, np.linspace(-15.0, 15.0, 16)), RelatoConfig().preprocess)
        assert abs(out.ring_spacing - 2.0) < 0.15


def _hypothesis(slide: float, fitness: float = 0.6, label: str = 'refined') -> Hypothesis:
    moved = np.eye(4)
    moved[0, 3] = slide
    return Hypothesis(label, np.eye(4), moved, fitness=fitness, rmse=0.1)


class TestFallbackOverrule:
    """The fallback's distinct answer beats the network's only by twice the plain margin."""

    def test_a_fallback_answer_barely_better_than_the_networks_is_ambiguous(self):
        v = _verify()
        dense = _cloud(v.config.sparse_points)
        m = v.config.min_hypothesis_margin
        network = _hypothesis(0.0, 0.4)
        fallback = _hypothesis(7.7, 0.4 + 1.5 * m, 'fallback')  # past 1x, within 2x
        verdict = v([network, fallback], dense, dense)
        assert verdict.best is fallback and verdict.reasons == ['ambiguous']
        # the other way round, the plain margin: the network's answer stands
        network = _hypothesis(0.0, 0.4 + 1.5 * m)
        assert v([network, _hypothesis(7.7, 0.4, 'fallback')], dense, dense).success
        # and a fallback answer clearly better still overrules the network
        fallback = _hypothesis(7.7, 0.4 + 2.5 * m, 'fallback')
        verdict = v([_hypothesis(0.0, 0.4), fallback], dense, dense)
        assert verdict.success and verdict.best is fallback


class TestSparseGates:
    def test_a_sparse_answer_that_slid_is_refused(self):
        v = _verify()
        sparse = _cloud(v.config.sparse_points - 1)
        verdict = v([_hypothesis(v.config.max_slide + 1.0)], sparse, sparse)
        assert not verdict.success and verdict.reasons == ['slid']

    def test_a_dense_answer_that_moved_as_far_passes(self):
        v = _verify()
        dense = _cloud(v.config.sparse_points)
        assert v([_hypothesis(v.config.max_slide + 1.0)], dense, dense).success

    def test_sparse_fitness_gate(self):
        v = _verify()
        c = v.config
        fitness = 0.5 * (c.sparse_min_fitness + c.min_fitness)
        sparse, dense = _cloud(c.sparse_points - 1), _cloud(c.sparse_points)
        assert v([_hypothesis(0.1, fitness)], sparse, dense).success
        assert v([_hypothesis(0.1, fitness)], dense, dense).reasons == ['low_fitness']
        fixed = _verify(adaptive=False)
        assert fixed([_hypothesis(0.1, fitness)], sparse, sparse).reasons == ['low_fitness']

    def test_wide_rings_get_their_fitness_gate_whatever_the_point_count(self):
        v = _verify()
        c = v.config
        many = 2 * c.sparse_points  # a VLP-16's or an OS0-32's spin: more points than the cut
        vlp16, hdl32 = _cloud(many, 2.0), _cloud(many, 1.33)
        assert v.wide_rings(vlp16, hdl32) and v.wide_rings(hdl32, vlp16)
        assert not v.wide_rings(hdl32, hdl32) and not v.sparse(vlp16, vlp16)
        between = 0.5 * (c.ring_min_fitness + c.min_fitness)
        assert v([_hypothesis(0.1, between)], vlp16, vlp16).success
        assert v([_hypothesis(0.1, between)], hdl32, hdl32).reasons == ['low_fitness']
        below = 0.5 * (c.sparse_min_fitness + c.ring_min_fitness)
        assert v([_hypothesis(0.1, below)], vlp16, vlp16).reasons == ['low_fitness']
        # only the fitness gate: refinement converges from afar on 16-32 rings (no slid check)
        assert v([_hypothesis(c.max_slide + 1.0)], vlp16, vlp16).success
        off = Verify(v.covariance, v.distinct, dataclasses.replace(c, sparse_ring_spacing=0.0))
        assert not off.wide_rings(vlp16, vlp16)


def test_time_conventions_are_defined_once():
    assert point_times.CONVENTIONS is pointcloud2.CONVENTIONS
    assert point_times.TIME_FIELDS is pointcloud2.TIME_FIELDS
    assert point_times.TimeConvention is pointcloud2.TimeConvention is pointcloud2.TimeField
    assert list(pointcloud2.TIME_FIELDS) == ['t', 'time', 'timestamp', 'offset_time']
    for name, conv in pointcloud2.CONVENTIONS.items():
        assert pointcloud2.TIME_FIELDS[conv.field] is conv
        assert point_times.field_of(name) == conv.field
    assert pointcloud2.CONVENTIONS['ouster'].kinds == 'u'
    assert pointcloud2.CONVENTIONS['velodyne'].kinds == 'f'

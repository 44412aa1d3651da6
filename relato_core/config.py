"""Typed configuration: the one place where relato's defaults live.

Sections mirror the stages of the system and say their lifetime:

* run time (node parameters, ``section.field``): ``preprocess``, ``model`` (the network's
  run-time settings), ``pipeline`` (which stages, threads, caches), ``hypotheses``, ``refine``,
  ``verify``, ``fpfh``, ``tracking``, ``node``;
* ``architecture``: the network's shape, stored in the checkpoint with the weights (at load the
  checkpoint's values are used; this section serves an untrained network). Offline: not a node
  parameter;
* training: relato_lab's ``TrainingConfig`` (``relato_lab/train_config.py``), not here.

The ROS node declares its parameters from these dataclasses, the YAML files in ``config/`` use
the same names, and nothing else repeats a default. A ``model`` mapping in the old flat layout
(architecture fields in ``model``, as checkpoints and training YAMLs of before store it) is
read by moving those fields into ``architecture`` (:func:`split_model`).

Example:
    >>> cfg = RelatoConfig.from_dict({'pipeline': {'refine': 'point_to_plane'}})
    >>> cfg.pipeline.refine
    'point_to_plane'
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, get_args, get_origin, get_type_hints

import yaml

from relato_core.errors import ConfigError
from relato_core.stage_registry import COARSE_ABILITIES, FALLBACK_NAMES, REFINER_NAMES

__all__ = [
    'MOVED',
    'OFFLINE_SECTIONS',
    'PRESETS',
    'PreprocessConfig',
    'ArchitectureConfig',
    'ModelConfig',
    'PipelineConfig',
    'HypothesesConfig',
    'RefineConfig',
    'VerifyConfig',
    'FpfhConfig',
    'TrackingConfig',
    'LocalMapConfig',
    'TrackChecksConfig',
    'GlobalPathConfig',
    'CrossCheckConfig',
    'DeskewConfig',
    'DESKEW_SOURCES',
    'NodeConfig',
    'MapConfig',
    'RelatoConfig',
    'build_section',
    'flatten',
    'lifetime',
    'load_config',
    'split_model',
]


# Named presets: config overlays by section (data, applied with RelatoConfig.from_dict). The
# paper's training settings are relato_lab's (relato_lab/train_config.py, TRAINING_PRESETS).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # the paper as written
    'paper': {
        'model': {
            'variant': 'paper',
            'consistency_sigma': 0.0,
            'robust_iterations': 0,
            'iterations': 1,
        },
        'architecture': {'similarity': 'dot', 'temperature': 1.0, 'refinement': 'paper'},
        'preprocess': {'ground': 'keep'},
    },
}


def lifetime(section: str) -> str:
    """``'architecture'`` (stored in the checkpoint) or ``'runtime'`` (node parameters) for the
    fields of ``section``. Training settings are relato_lab's, not a section here."""
    cls = get_type_hints(RelatoConfig).get(section)
    return getattr(cls, 'LIFETIME', 'runtime')


@dataclass
class PreprocessConfig:
    """Turning a raw LiDAR scan into the network's input (and the refiner's cloud)."""

    min_range: float = 2.0  # m; drops the ego vehicle and the zero points of KITTI raw
    max_range: float = 60.0  # m
    voxel_size: float = 0.3  # m; voxel grid before sampling (0 disables)
    num_random: int = 7168  # paper: random sample before FPS
    num_points: int = 1024  # paper: FPS to the network's input size
    refine_voxel_size: float = 0.5  # m; the classical refiner's cloud
    seed: int = 0  # random sampling is deterministic per pair
    fps: str = 'quick'  # 'quick': QuickFPS from a library-picked start (~10x faster); 'exact'
    # Derived from the cloud (False: the fixed values above, tuned for KITTI's HDL-64E):
    adaptive: bool = True  # min range from the range distribution, voxels from the density
    near_fraction: float = 0.01  # adaptive: the min range cuts at most this share (the ego)
    min_range_floor: float = 0.3  # m; adaptive: ...and lies in [min_range_floor, min_range]
    min_refine_points: int = 3000  # adaptive: finer grids (down to 1/4) below this many points
    ground: str = 'remove'  # 'remove': the network's input without the ground plane; 'keep'
    ground_above: float = 0.25  # m; 'remove': points less than this over the plane are ground

    def validate(self) -> None:
        _check(self.min_range >= 0.0, 'preprocess.min_range must be >= 0')
        _check(0.0 <= self.near_fraction < 0.5, 'preprocess.near_fraction must be in [0, 0.5)')
        _check(
            0.0 <= self.min_range_floor <= self.min_range,
            'preprocess.min_range_floor must be in [0, min_range]',
        )
        _check(self.min_refine_points >= 0, 'preprocess.min_refine_points must be >= 0')
        _check(self.max_range > self.min_range, 'preprocess.max_range must exceed min_range')
        _check(self.voxel_size >= 0.0, 'preprocess.voxel_size must be >= 0')
        _check(self.num_points >= 64, 'preprocess.num_points must be >= 64')
        _check(self.num_random >= self.num_points, 'preprocess.num_random < num_points')
        _check(self.refine_voxel_size >= 0.0, 'preprocess.refine_voxel_size must be >= 0')
        _check(self.fps in ('quick', 'exact'), "preprocess.fps: 'quick' | 'exact'")
        _check(self.ground in ('remove', 'keep'), "preprocess.ground: 'remove' | 'keep'")
        _check(self.ground_above > 0.0, 'preprocess.ground_above must be > 0')


@dataclass
class ArchitectureConfig:
    """The network's shape: stored in the checkpoint with the weights, whose values are used at
    load (these serve an untrained network, ``model.weights: 'none'``, and training)."""

    LIFETIME: ClassVar[str] = 'architecture'

    scale_to: float = 2.0  # paper: coordinates rescaled into [-scale_to, scale_to]
    rescale_range: float = 60.0  # m mapped to scale_to (one fixed scale; = preprocess.max_range)
    fps_points: list[int] = field(default_factory=lambda: [512, 256])  # paper: 1024->512->256
    radii: list[float] = field(default_factory=lambda: [0.1, 0.2, 0.4])  # in rescaled units
    max_neighbours: int = 16  # neighbours per Ge-Latto radius query
    widths: list[int] = field(default_factory=lambda: [32, 48, 64])  # per encoder block
    attn_groups: int = 8  # Ge-Latto attention weights per group of channels (0: per channel)
    middle_points: int = 128  # paper: middle Ge-Latto layer on 128 points after the last FPS
    middle_radius: float = 0.8  # rescaled units; the middle Ge-Latto layer on 128 points
    denoise_neighbours: int = 15  # paper P
    decoder_dim: int = 32  # width of the decoder features used by the denoising
    # 'paper': the paper's denoiser (source points relocated among their P decoder neighbours;
    # a checkpoint without the field is one); 'local': target-side local re-matching after the
    # coarse alignment (ours, not the paper's)
    refinement: str = 'paper'
    refine_neighbours: int = 8  # 'local': target decoder points re-matched per source point
    refine_source: str = 'selected'  # 'local': 'selected' (the K pairs) | 'dense' (all points)
    similarity: str = 'cosine'  # 'dot' (paper) | 'cosine'
    temperature: float = 0.05  # similarity / temperature before the softmaxes (paper: 1, dot)

    def validate(self) -> None:
        _check(len(self.radii) == len(self.fps_points) + 1, 'architecture.radii: one per block')
        _check(len(self.widths) == len(self.radii), 'architecture.widths: one per encoder block')
        _check(self.denoise_neighbours >= 1, 'architecture.denoise_neighbours must be >= 1')
        _check(self.refinement in ('paper', 'local'), "architecture.refinement: 'paper'|'local'")
        _check(self.refine_neighbours >= 1, 'architecture.refine_neighbours must be >= 1')
        _check(
            self.refine_source in ('selected', 'dense'),
            "architecture.refine_source: 'selected' or 'dense'",
        )
        _check(self.similarity in ('dot', 'cosine'), "architecture.similarity: 'dot'|'cosine'")
        _check(self.temperature > 0.0, 'architecture.temperature must be > 0')
        _check(self.middle_radius > 0.0, 'architecture.middle_radius must be > 0')
        _check(
            self.rescale_range > 0.0 and self.scale_to > 0.0, 'architecture rescaling must be > 0'
        )
        _check(
            self.attn_groups == 0 or all(w % self.attn_groups == 0 for w in self.widths),
            'architecture.widths must be multiples of architecture.attn_groups',
        )
        _check(self.decoder_dim >= 1, 'architecture.decoder_dim must be >= 1')


@dataclass
class ModelConfig:
    """The ReLaTo network at run time. ``variant='paper'`` is the paper as written (with
    ``PRESETS['paper']``); ``'yaw'`` is ours."""

    variant: str = 'yaw'  # 'paper' | 'yaw' (inputs invariant to rotation about z)
    weights: str = 'default'  # 'default' (shipped), 'none' (untrained) or a path to a .pt
    device: str = 'cpu'
    top_k: int = 128  # paper K
    threads: int = 1  # torch intra-op threads at inference (0: torch's; 2: 5x slower here)
    consistency_sigma: float = 1.0  # m; inference: weight pairs by spatial consistency (0: off)
    robust_iterations: int = 2  # inference: re-solves without pairs off by > robust_inlier
    robust_inlier: float = 1.0  # m
    hypotheses: int = 2  # extra transforms from the next-best consensus clusters (inference)
    hypothesis_inlier: float = 1.5  # m; residual under which a pair is explained by a hypothesis
    iterations: int = 3  # inference: passes; each re-runs on the source moved by the estimate
    iterate_min_translation: float = 1.0  # m; another pass only if the last one moved this much
    engine: str = 'eager'  # 'eager' | 'compile' (torch.compile, ~0.8x an encode; first call slow)

    def validate(self) -> None:
        _check(self.variant in ('paper', 'yaw'), "model.variant must be 'paper' or 'yaw'")
        _check(self.top_k >= 3, 'model.top_k must be >= 3')
        _check(self.hypotheses >= 0, 'model.hypotheses must be >= 0')
        _check(self.consistency_sigma >= 0.0, 'model.consistency_sigma must be >= 0')
        _check(self.robust_iterations >= 0, 'model.robust_iterations must be >= 0')
        _check(self.robust_inlier > 0.0, 'model.robust_inlier must be > 0')
        _check(self.iterations >= 1, 'model.iterations must be >= 1')
        _check(self.iterate_min_translation >= 0.0, 'model.iterate_min_translation must be >= 0')
        _check(self.engine in ('eager', 'compile'), "model.engine must be 'eager' or 'compile'")


def split_model(
    values: dict[str, Any],
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """A ``model`` mapping in the old flat layout (one dict of run-time, architecture and
    training fields: the shipped checkpoints, training YAMLs of before) as
    ``(model, architecture, other)``: ``other`` holds what is neither (training fields,
    relato_lab's to read; anything else is the caller's error)."""
    runtime = {f.name for f in fields(ModelConfig)}
    shape = {f.name for f in fields(ArchitectureConfig)}
    model = {k: v for k, v in values.items() if k in runtime}
    arch = {k: v for k, v in values.items() if k in shape}
    other = {k: v for k, v in values.items() if k not in runtime and k not in shape}
    return model, arch, other


@dataclass
class PipelineConfig:
    """How the stages are composed and run: which ones, on how many threads, with what caches."""

    coarse: str = 'network'  # 'network' | 'fpfh' (classical global) | 'none' (identity/guess)
    refine: str = 'gicp'  # 'gicp' (small_gicp) | 'point_to_plane' (open3d) | 'none'
    fallback: str = 'fpfh'  # 'fpfh': FPFH + RANSAC when the network's hypotheses fail; 'none'
    preprocess: bool = True  # False: only drop non-finite/zero points (no range crop, no grid)
    threads: int = 1  # small_gicp OpenMP threads; 2 is ~1.6x slower on a loaded 2-core host
    cold_pair_threads: int = 2  # small_gicp threads, helper-prepared cold pair (core not shared)
    blas_threads: int = 1  # numpy BLAS threads (0: its own); idle ones spin, see runtime.py
    keep_heap: bool = True  # glibc keeps freed memory to reuse (relato_core/runtime.py): faster
    cache_clouds: bool = True  # keep the last 2 prepared scans (odometry prepares each once)
    parallel_prepare: bool = True  # cold pair: one cloud prepared in a helper process (warm_up)

    def validate(self) -> None:
        _check(self.coarse in COARSE_ABILITIES, f'pipeline.coarse: {"|".join(COARSE_ABILITIES)}')
        _check(
            self.refine in REFINER_NAMES,
            'pipeline.refine: ' + ', '.join(repr(n) for n in REFINER_NAMES),
        )
        _check(
            self.fallback in FALLBACK_NAMES,
            'pipeline.fallback: ' + ', '.join(repr(n) for n in FALLBACK_NAMES),
        )
        _check(self.threads >= 1, 'pipeline.threads must be >= 1')
        _check(self.blas_threads >= 0, 'pipeline.blas_threads must be >= 0')
        _check(self.cold_pair_threads >= 1, 'pipeline.cold_pair_threads must be >= 1')


@dataclass
class HypothesesConfig:
    """Stage 3: the distinct transforms worth refining, and where the network starts."""

    alternatives: bool = True  # also the other estimate, the 180-degree flip, the next-best
    use_refined: bool = True  # False: the network's coarse estimate leads (ablation)
    seed_network: bool = True  # an initial guess (odometry: the prediction) is the first start
    seed_max_rotation_deg: float = 30.0  # ...unless it turns more (then a hypothesis only)
    distinct_rotation_deg: float = 5.0  # hypotheses closer than this (and distinct_translation)
    distinct_translation: float = 1.0  # m; are the same one
    lazy_passes: bool = True  # the network's first pass refined first; more only if not clear

    def validate(self) -> None:
        _check(self.seed_max_rotation_deg >= 0.0, 'hypotheses.seed_max_rotation_deg must be >= 0')
        _check(self.distinct_rotation_deg > 0.0, 'hypotheses.distinct_rotation_deg must be > 0')
        _check(self.distinct_translation > 0.0, 'hypotheses.distinct_translation must be > 0')


@dataclass
class RefineConfig:
    """Stage 4: a quick fitness ranks the hypotheses; the best few are refined locally."""

    max_hypotheses: int = 4  # at most this many hypotheses are refined
    max_correspondence: float = 0.5  # m; the schedule's last (finest) step
    max_iterations: int = 30
    schedule: list[float] = field(default_factory=lambda: [2.0, 1.0])  # m; before the final
    fine_start_prescore: float = 0.9  # prescore from which a start skips the schedule (>1: off)
    neighbours: int = 10  # neighbours for GICP covariances / plane normals
    source_points: int = 4000  # GICP's source side is strided down to this (0: all)
    prescore_distance: float = 1.0  # m; quick fitness that ranks hypotheses before refinement
    prescore_keep: float = 0.65  # refine hypotheses whose quick fitness >= this x the best
    min_prescore: float = 0.1  # best quick fitness below this: no overlap, nothing refined

    def validate(self) -> None:
        _check(self.max_hypotheses >= 1, 'refine.max_hypotheses must be >= 1')
        _check(self.max_correspondence > 0, 'refine.max_correspondence must be > 0')
        _check(all(d > 0 for d in self.schedule), 'refine.schedule: all > 0')
        _check(self.fine_start_prescore >= 0.0, 'refine.fine_start_prescore must be >= 0')
        _check(self.neighbours >= 3, 'refine.neighbours must be >= 3')
        _check(self.source_points >= 0, 'refine.source_points must be >= 0')
        _check(self.prescore_distance > 0.0, 'refine.prescore_distance must be > 0')
        _check(0.0 <= self.prescore_keep <= 1.0, 'refine.prescore_keep must be in [0, 1]')
        _check(0.0 <= self.min_prescore <= 1.0, 'refine.min_prescore must be in [0, 1]')


@dataclass
class VerifyConfig:
    """Stages 5-6: whether the best hypothesis can be trusted, and its covariance."""

    enabled: bool = True  # False: no fitness/RMSE/ambiguity/degeneracy checks (success = True)
    min_points: int = 100  # fewer valid points after preprocessing: success = False
    inlier_distance: float = 0.3  # m; fitness = share of source points within this
    min_fitness: float = 0.3  # below: success = False
    max_inlier_rmse: float = 0.25  # m; above: success = False
    min_hypothesis_margin: float = 0.05  # best fitness must beat a distinct rival by this
    max_degeneracy: float = 1e-2  # weakest/strongest eigenvalue of the scaled Hessian below: fail
    confident_fitness: float = 0.45  # a passing answer below this is checked by the fallback
    max_correction: float = 3.0  # m; ...and so is one refinement moved farther than this
    max_correction_deg: float = 10.0  # ...or turned by more than this
    covariance_scale: float = 7.18  # x s^2 H^-1, NEES-calibrated: tools/calibrate_covariance.py
    # Sparse clouds (8-16 beams): the gates scaled to them (adaptive: False: off)
    adaptive: bool = True
    sparse_points: int = 12000  # fewer valid points (either scan): a sparse cloud
    sparse_ring_spacing: float = 1.6  # deg; rings farther apart (either scan): wide rings
    ring_min_fitness: float = 0.24  # the fitness gate of wide rings (0.3 refused 11 % at 8 m)
    sparse_max_degeneracy: float = 1e-3  # their degeneracy gate (ground rings: weak yaw)
    sparse_min_fitness: float = 0.2  # their fitness gate (rings of other beams fit less)
    max_slide: float = 1.5  # m; sparse: refinement moved the network's answer farther: refused
    # Aliases (relato_core/ambiguity.py): a world that repeats (a corridor, a symmetric hall)
    ambiguity: bool = True  # search for aliases of an answer that passed (False: none)
    ambiguity_ratio: float = 0.55  # an alias with this share of the support refuses the answer
    ambiguity_range: float = 12.0  # m; aliases are searched this far in the plan view
    ambiguity_half_turn: bool = True  # also the half turn about the vertical (symmetric halls)
    ambiguity_guess_radius: float = 1.0  # m; an answer this near the guess ignores aliases 2x off
    ambiguity_guess_deg: float = 5.0  # deg; ...and this near it (tracking's prior; radius 0: off)
    max_tilt_deg: float = 60.0  # deg; an answer tilting the vertical more is no motion (180: off)

    def validate(self) -> None:
        _check(self.ambiguity_ratio > 0.0, 'verify.ambiguity_ratio must be > 0')
        _check(self.ambiguity_range > 1.0, 'verify.ambiguity_range must be > 1 m')
        _check(self.ambiguity_guess_radius >= 0.0, 'verify.ambiguity_guess_radius must be >= 0')
        _check(self.ambiguity_guess_deg >= 0.0, 'verify.ambiguity_guess_deg must be >= 0')
        _check(0.0 < self.max_tilt_deg <= 180.0, 'verify.max_tilt_deg must be in (0, 180]')
        _check(self.min_points >= 3, 'verify.min_points must be >= 3')
        _check(self.sparse_points >= 0, 'verify.sparse_points must be >= 0')
        _check(self.sparse_ring_spacing >= 0.0, 'verify.sparse_ring_spacing must be >= 0')
        _check(0.0 <= self.ring_min_fitness <= 1.0, 'verify.ring_min_fitness in [0, 1]')
        _check(self.sparse_max_degeneracy >= 0.0, 'verify.sparse_max_degeneracy must be >= 0')
        _check(self.max_slide > 0.0, 'verify.max_slide must be > 0')
        _check(0.0 <= self.sparse_min_fitness <= 1.0, 'verify.sparse_min_fitness in [0, 1]')
        _check(self.inlier_distance > 0.0, 'verify.inlier_distance must be > 0')
        _check(0.0 <= self.min_fitness <= 1.0, 'verify.min_fitness must be in [0, 1]')
        _check(self.max_inlier_rmse > 0.0, 'verify.max_inlier_rmse must be > 0')
        _check(self.max_degeneracy >= 0.0, 'verify.max_degeneracy must be >= 0')
        _check(0.0 <= self.confident_fitness <= 1.0, 'verify.confident_fitness in [0, 1]')
        _check(self.max_correction > 0.0, 'verify.max_correction must be > 0')
        _check(self.max_correction_deg > 0.0, 'verify.max_correction_deg must be > 0')
        _check(self.covariance_scale > 0.0, 'verify.covariance_scale must be > 0')


@dataclass
class FpfhConfig:
    """FPFH + RANSAC: the classical global stage (``pipeline.coarse: fpfh``, the fallback)."""

    voxel: float = 1.0  # m; FPFH grid (GICP refines)
    ransac_max_iterations: int = 100_000  # RANSAC budget (0.999 confidence)

    def validate(self) -> None:
        _check(self.voxel > 0.0, 'fpfh.voxel must be > 0')
        _check(self.ransac_max_iterations >= 1, 'fpfh.ransac_max_iterations must be >= 1')


@dataclass
class NodeConfig:
    """The ROS 2 node (frames, QoS, failure policy). Read by relato_ros only."""

    odom_frame: str = 'odom'  # frame of the published pose (the base at the first scan)
    base_frame: str = 'base_link'  # child frame of the published pose (the vehicle)
    publish_tf: bool = True  # TF odom_frame -> base_frame on /tf with each odometry (REP 105)
    invert_tf: bool = False  # publish base_frame -> odom_frame instead (map -> odom owner)
    reliable_qos: bool = False  # False: SensorDataQoS (drivers); True: reliable (bag replay)
    queue_depth: int = 5  # depth of the 'points' subscription
    backlog: int = 4  # scans awaiting the worker, oldest first (a full backlog drops its oldest)
    # base_frame <- sensor extrinsic [x, y, z, roll, pitch, yaw] (m, rad); used when TF has none
    sensor_extrinsic: list[float] = field(default_factory=lambda: [0.0] * 6)
    use_tf_extrinsic: bool = True  # look the mounting up in TF (/tf_static) first
    on_failure: str = 'skip'  # 'skip' (keep previous reference) | 'constant_velocity'
    failure_covariance_scale: float = 100.0  # inflation of the covariance for a held guess
    max_scan_age: float = 0.5  # s; a scan older than this when picked up is dropped
    max_consecutive_failures: int = 5  # then the reference is replaced by the current scan
    diagnostics_period: float = 1.0  # s; period of /diagnostics

    def validate(self) -> None:
        _check(bool(self.odom_frame), 'node.odom_frame must not be empty')
        _check(bool(self.base_frame), 'node.base_frame must not be empty')
        _check(self.odom_frame != self.base_frame, 'node.odom_frame must differ from base_frame')
        _check(self.backlog >= 1, 'node.backlog must be >= 1')
        _check(len(self.sensor_extrinsic) == 6, 'node.sensor_extrinsic: [x,y,z,roll,pitch,yaw]')
        _check(
            self.on_failure in ('skip', 'constant_velocity'),
            "node.on_failure: 'skip' or 'constant_velocity'",
        )
        _check(self.queue_depth >= 1, 'node.queue_depth must be >= 1')
        _check(self.failure_covariance_scale >= 1.0, 'node.failure_covariance_scale >= 1')
        _check(self.max_scan_age > 0.0, 'node.max_scan_age must be > 0')
        _check(self.max_consecutive_failures >= 1, 'node.max_consecutive_failures >= 1')
        _check(self.diagnostics_period > 0.0, 'node.diagnostics_period must be > 0')


@dataclass
class _TrackingSwitch:
    enabled: bool = True  # False: every scan goes through the global registration


@dataclass
class LocalMapConfig:
    """The local map and how a scan is prepared for it (``tracking`` fields)."""

    voxel_size: float = 1.0  # m; voxels of the local map (small_gicp GaussianVoxelMap, VGICP)
    source_voxel: float = 0.5  # m; grid of a new scan before it is refined against the map
    wide_ring_neighbours: int = 15  # covariance neighbours on wide rings (VLP-16; 0: refine's)
    max_range: float = 100.0  # m; tracking uses points up to this range
    map_horizon: int = 100  # scans inserted after which an unused voxel is dropped

    def validate_map(self) -> None:
        _check(self.voxel_size > 0.0, 'tracking.voxel_size must be > 0')
        _check(self.source_voxel > 0.0, 'tracking.source_voxel must be > 0')
        _check(self.wide_ring_neighbours >= 0, 'tracking.wide_ring_neighbours must be >= 0')
        _check(self.max_range > 2.0, 'tracking.max_range must be > 2 m')
        _check(self.map_horizon >= 1, 'tracking.map_horizon must be >= 1')


@dataclass
class TrackChecksConfig:
    """When a tracked pose is trusted (``tracking`` fields)."""

    min_fitness: float = 0.35  # a tracked pose with less overlap with the last scan: global
    max_rmse: float = 0.25  # m; ... or a larger inlier RMSE
    max_correction: float = 1.5  # m; ... or a refinement that moved the prediction farther
    max_correction_deg: float = 5.0  # ... or turned it more

    def validate_checks(self) -> None:
        _check(0.0 <= self.min_fitness <= 1.0, 'tracking.min_fitness must be in [0, 1]')
        _check(self.max_rmse > 0.0, 'tracking.max_rmse must be > 0')
        _check(self.max_correction > 0.0, 'tracking.max_correction must be > 0')
        _check(self.max_correction_deg > 0.0, 'tracking.max_correction_deg must be > 0')


@dataclass
class GlobalPathConfig:
    """When a scan takes the global path instead, and how its answer is checked (``tracking``
    fields)."""

    max_predicted_translation: float = 5.0  # m per scan; a larger predicted motion: global
    max_predicted_rotation_deg: float = 30.0  # deg per scan; likewise
    start_correction: float = 5.0  # m; at start (no motion yet) tracking may correct this far
    confident_fitness: float = 0.35  # the global path's answer is checked by the fallback below

    def validate_global(self) -> None:
        _check(self.max_predicted_translation > 0.0, 'tracking.max_predicted_translation > 0')
        _check(self.max_predicted_rotation_deg > 0.0, 'tracking.max_predicted_rotation_deg > 0')
        _check(self.start_correction > 0.0, 'tracking.start_correction must be > 0')
        _check(0.0 <= self.confident_fitness <= 1.0, 'tracking.confident_fitness in [0, 1]')


@dataclass
class CrossCheckConfig:
    """The global re-check of tracked scans (``tracking`` fields)."""

    crosscheck_every: int = 10  # the network re-checks every N-th tracked scan (0: thin only)
    crosscheck_margin: float = 0.1  # ... and any tracked scan verified with a thinner margin
    crosscheck_rotation_deg: float = 2.0  # a disagreement larger than this re-localises
    crosscheck_translation: float = 0.5  # m; ... or than this
    crosscheck_process: bool = True  # the cross-check in a niced child process (False: a thread)

    def validate_crosscheck(self) -> None:
        _check(self.crosscheck_every >= 0, 'tracking.crosscheck_every must be >= 0')
        _check(self.crosscheck_rotation_deg > 0.0, 'tracking.crosscheck_rotation_deg > 0')
        _check(self.crosscheck_translation > 0.0, 'tracking.crosscheck_translation > 0')


@dataclass
class TrackingConfig(
    CrossCheckConfig, GlobalPathConfig, TrackChecksConfig, LocalMapConfig, _TrackingSwitch
):
    """Odometry by scan-to-local-map tracking; the pipeline is the global path.

    One section (``tracking.*`` parameters) made of its concerns, each a class of its own that
    the code reading it names: :class:`LocalMapConfig`, :class:`TrackChecksConfig`,
    :class:`GlobalPathConfig`, :class:`CrossCheckConfig` (fields in that order after
    ``enabled``).
    """

    def validate(self) -> None:
        self.validate_map()
        self.validate_checks()
        self.validate_global()
        self.validate_crosscheck()


DESKEW_SOURCES = ('auto', 'field', 'azimuth')


@dataclass
class DeskewConfig:
    """Motion compensation of each scan before registration (the stage of
    :mod:`relato_core.stages.deskew`): every point moved into the sensor frame at the scan's
    stamp with the last constant-velocity motion."""

    enabled: bool = True  # False: scans are registered as they arrive
    source: str = 'auto'  # 'auto' | 'field' (the time field; warns without) | 'azimuth'
    max_span: float = 1.0  # s; times outside +/- this of the stamp (or spread wider): no deskew
    azimuth_period: float = 0.1  # s per revolution for source 'azimuth' (clockwise, from -x)
    # a deskewed scan is tracked 3-5 times (its own motion, the sweep's two halves): above this
    # many points, every k-th point (firing order) is kept for it (0: all; HDL-64E ~120k)
    max_points: int = 40000

    def validate(self) -> None:
        _check(self.source in DESKEW_SOURCES, f'deskew.source must be one of {DESKEW_SOURCES}')
        _check(self.max_points >= 0, 'deskew.max_points must be >= 0')
        _check(self.max_span > 0.0, 'deskew.max_span must be > 0')
        _check(self.azimuth_period > 0.0, 'deskew.azimuth_period must be > 0')


@dataclass
class MapConfig:
    """Saved maps and relocalisation in them (``relato map build``, ``relato relocalise``, the
    node's ``relocalise`` service; relato_core/localisation)."""

    path: str = ''  # the node's map file ('': no map, odometry only)
    frame: str = 'map'  # the map's TF frame (map -> node.odom_frame is published)
    relocalise_on_start: bool = True  # the node relocalises its first scans until one verifies
    keyframe_distance: float = 4.0  # m; map build: a keyframe every this far ...
    keyframe_angle_deg: float = 30.0  # ... or this much turn (whichever first)
    voxel_size: float = 0.3  # m; the merged map's grid (refinement and verification target)
    retrieval_keys: int = 100  # keyframes nearest by the ring key, re-ranked by Scan Context
    candidates: int = 4  # the best re-ranked keyframes registered against
    extra_candidates: int = 4  # more when none of those verified (0: none)
    max_refinements: int = 12  # answers refined against the map at most; more wanted: refused
    min_fitness: float = 0.55  # share of the query's structure (off the ground) on the map
    inlier_distance: float = 0.3  # m; ... within this of a map point
    max_inlier_rmse: float = 0.2  # m; their RMSE above this: refused (0.3 m map: ~0.12)
    ambiguity_margin: float = 0.08  # a distinct place this close in fitness: refused
    distinct_translation: float = 2.0  # m; answers farther apart are distinct places
    distinct_rotation_deg: float = 10.0  # ...or turned by more than this
    max_initialpose_distance: float = 10.0  # m; /initialpose: candidates within this of it first

    def validate(self) -> None:
        _check(bool(self.frame), 'map.frame must not be empty')
        _check(self.keyframe_distance > 0.0, 'map.keyframe_distance must be > 0')
        _check(self.keyframe_angle_deg > 0.0, 'map.keyframe_angle_deg must be > 0')
        _check(self.voxel_size > 0.0, 'map.voxel_size must be > 0')
        _check(self.retrieval_keys >= 1, 'map.retrieval_keys must be >= 1')
        _check(1 <= self.candidates <= self.retrieval_keys, 'map.candidates in [1, keys]')
        _check(self.extra_candidates >= 0, 'map.extra_candidates must be >= 0')
        _check(self.max_refinements >= 1, 'map.max_refinements must be >= 1')
        _check(0.0 < self.min_fitness <= 1.0, 'map.min_fitness must be in (0, 1]')
        _check(self.inlier_distance > 0.0, 'map.inlier_distance must be > 0')
        _check(self.max_inlier_rmse > 0.0, 'map.max_inlier_rmse must be > 0')
        _check(0.0 <= self.ambiguity_margin <= 1.0, 'map.ambiguity_margin must be in [0, 1]')
        _check(self.distinct_translation > 0.0, 'map.distinct_translation must be > 0')
        _check(self.distinct_rotation_deg > 0.0, 'map.distinct_rotation_deg must be > 0')
        _check(self.max_initialpose_distance > 0.0, 'map.max_initialpose_distance must be > 0')


@dataclass
class RelatoConfig:
    """All sections together (``architecture`` is offline: see :data:`OFFLINE_SECTIONS`)."""

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    architecture: ArchitectureConfig = field(default_factory=ArchitectureConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    hypotheses: HypothesesConfig = field(default_factory=HypothesesConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    fpfh: FpfhConfig = field(default_factory=FpfhConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    deskew: DeskewConfig = field(default_factory=DeskewConfig)
    node: NodeConfig = field(default_factory=NodeConfig)
    map: MapConfig = field(default_factory=MapConfig)

    def validate(self) -> RelatoConfig:
        for f in fields(self):
            getattr(self, f.name).validate()
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> RelatoConfig:
        """Builds a validated config; unknown sections or keys are errors, not ignored.

        A ``model`` mapping may hold architecture fields (the old flat layout): they are read
        as ``architecture``'s (:func:`split_model`).
        """
        data = dict(data or {})
        sections = {f.name: f.type for f in fields(cls)}
        hints = get_type_hints(cls)
        unknown = set(data) - set(sections)
        if unknown:
            hint = ' (training settings: relato train, see relato_lab/train_config.py)'
            raise ConfigError(
                f'unknown config section(s): {sorted(unknown)}'
                + (hint if 'training' in unknown else '')
            )
        if isinstance(data.get('model'), dict):
            data['model'], data['architecture'] = _legacy_model(
                data['model'], data.get('architecture') or {}
            )
        kwargs = {}
        for name in sections:
            kwargs[name] = build_section(hints[name], data.get(name) or {}, name)
        return cls(**kwargs).validate()

    def replace(self, section: str, **values: Any) -> RelatoConfig:
        """A copy with some values of one section changed (validated).

        Raises:
            ConfigError: an unknown section or field, or an invalid value.
        """
        data = self.to_dict()
        if section not in data:
            raise ConfigError(f'unknown config section {section!r} (one of {sorted(data)})')
        data[section].update(values)
        return RelatoConfig.from_dict(data)


# The pipeline section's fields of before and where they are now (for the error messages).
MOVED: dict[str, str] = {
    'pipeline.hypotheses': 'hypotheses.alternatives',
    **{f'pipeline.{k}': f'hypotheses.{k}'
       for k in ('use_refined', 'seed_network', 'seed_max_rotation_deg',
                 'distinct_rotation_deg', 'distinct_translation')},
    'pipeline.max_hypotheses': 'refine.max_hypotheses',
    'pipeline.refine_max_correspondence': 'refine.max_correspondence',
    'pipeline.refine_max_iterations': 'refine.max_iterations',
    'pipeline.refine_schedule': 'refine.schedule',
    'pipeline.refine_neighbours': 'refine.neighbours',
    'pipeline.refine_source_points': 'refine.source_points',
    **{f'pipeline.{k}': f'refine.{k}'
       for k in ('fine_start_prescore', 'prescore_distance', 'prescore_keep', 'min_prescore')},
    'pipeline.verify': 'verify.enabled',
    **{f'pipeline.{k}': f'verify.{k}'
       for k in ('min_points', 'inlier_distance', 'min_fitness', 'max_inlier_rmse',
                 'min_hypothesis_margin', 'max_degeneracy', 'confident_fitness',
                 'max_correction', 'max_correction_deg', 'covariance_scale')},
    'pipeline.fpfh_voxel': 'fpfh.voxel',
    'pipeline.ransac_max_iterations': 'fpfh.ransac_max_iterations',
}  # fmt: skip

# Sections that are not node parameters: stored in the checkpoint (see lifetime).
OFFLINE_SECTIONS: tuple[str, ...] = ('architecture',)


def _legacy_model(
    model: dict[str, Any], arch: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(model, architecture)`` with the architecture fields of an old flat ``model`` moved."""
    model, moved, other = split_model(model)
    if other:
        raise ConfigError(
            f"unknown key(s) in 'model': {sorted(other)} (training settings belong to relato "
            "train's 'training' section, relato_lab/train_config.py)"
        )
    if not isinstance(arch, dict):
        raise ConfigError("config section 'architecture' must be a mapping")
    clash = sorted(k for k in set(moved) & set(arch) if moved[k] != arch[k])
    if clash:
        raise ConfigError(f"'model' and 'architecture' disagree on {clash}")
    return model, {**arch, **moved}


def load_config(path: str | Path | None = None) -> RelatoConfig:
    """Reads a YAML file of sections (or a ROS params file: ``node_name: ros__parameters:``)."""
    if path is None:
        return RelatoConfig().validate()
    try:
        raw = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f'cannot read config {path}: {err}') from err
    if len(raw) == 1:
        (only,) = raw.values()
        if isinstance(only, dict) and 'ros__parameters' in only:
            raw = only['ros__parameters'] or {}
    return RelatoConfig.from_dict(raw)


def flatten(
    cfg: RelatoConfig, sections: tuple[str, ...] | None = None, offline: bool = False
) -> dict[str, Any]:
    """``{'section.field': value}`` of the run-time fields: the node's parameters.

    Args:
        cfg: the config.
        sections: only these sections (default: all).
        offline: also the offline sections (``architecture``, see :func:`lifetime`).
    """
    out: dict[str, Any] = {}
    for name, values in cfg.to_dict().items():
        if sections is not None and name not in sections:
            continue
        if offline or lifetime(name) == 'runtime':
            out.update({f'{name}.{key}': value for key, value in values.items()})
    return out


def build_section(cls: type, values: dict[str, Any], name: str) -> Any:
    """The section ``cls`` (a dataclass) of ``values``, each coerced to its field's type (not
    yet validated).

    Raises:
        ConfigError: not a mapping, an unknown key or a value of the wrong type.
    """
    if not isinstance(values, dict):
        raise ConfigError(f'config section {name!r} must be a mapping')
    hints = get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = set(values) - known
    if unknown:
        moved = [f'{name}.{k} -> {MOVED[f"{name}.{k}"]}' for k in sorted(unknown)
                 if f'{name}.{k}' in MOVED]  # fmt: skip
        hint = f' (moved: {", ".join(moved)})' if moved else ''
        raise ConfigError(f'unknown key(s) in {name!r}: {sorted(unknown)}{hint}')
    kwargs = {k: _coerce(hints[k], v, f'{name}.{k}') for k, v in values.items()}
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, key: str) -> Any:
    origin = get_origin(hint)
    if origin is list:
        (item,) = get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{key} must be a list, got {value!r}')
        return [_coerce(item, v, key) for v in value]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f'{key} must be true or false, got {value!r}')
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f'{key} must be an integer, got {value!r}')
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{key} must be a number, got {value!r}')
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f'{key} must be a string, got {value!r}')
        return value
    return value


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)

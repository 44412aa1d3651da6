"""relato_core.geometry: rigid transforms, SE(3) twists, Procrustes, metrics, sampling and
neighbours."""

from relato_core.geometry.metrics import rotation_error_deg, transform_errors, translation_error
from relato_core.geometry.neighbours import (
    ball_query,
    finite_mask,
    gather,
    knn,
    range_mask,
    voxel_downsample,
)
from relato_core.geometry.procrustes import WeightedProcrustes, weighted_procrustes
from relato_core.geometry.sampling import farthest_point_sampling, random_subsample
from relato_core.geometry.se3 import (
    adjoint,
    hat,
    is_rigid,
    orthonormalize,
    rigid_inverse,
    se3_exp,
    se3_log,
)
from relato_core.geometry.transforms import (
    apply_transform,
    compose,
    inverse_transform,
    make_transform,
    matrix_from_quaternion,
    quaternion_from_matrix,
    rot_z,
    transform_to_xyzrpy,
    xyzrpy_to_transform,
)

__all__ = [
    'make_transform',
    'apply_transform',
    'inverse_transform',
    'compose',
    'rot_z',
    'xyzrpy_to_transform',
    'transform_to_xyzrpy',
    'quaternion_from_matrix',
    'matrix_from_quaternion',
    'weighted_procrustes',
    'WeightedProcrustes',
    'rotation_error_deg',
    'translation_error',
    'transform_errors',
    'farthest_point_sampling',
    'random_subsample',
    'knn',
    'ball_query',
    'gather',
    'voxel_downsample',
    'range_mask',
    'finite_mask',
    'se3_log',
    'se3_exp',
    'adjoint',
    'hat',
    'rigid_inverse',
    'orthonormalize',
    'is_rigid',
]

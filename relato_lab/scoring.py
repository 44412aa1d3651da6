"""Trajectory scoring against ground truth, and ``relato score OUT_BAG --gt BAG``.

Metrics, for an estimate (odometry poses and, optionally, the per-scan relative transforms a
node published) against a ground truth (``nav_msgs/Odometry`` per scan, as ``relato kitti2bag``
writes it), both stamped with the scans' header stamps:

- **Per-scan relative errors** ``RE`` (deg, geodesic) and ``TE`` (m) of each relative motion
  ``T_ref_cur``: ``cur`` is a ground-truth scan, ``ref`` the latest earlier scan the estimate
  has a pose for (a node that skips a scan registers the next one to its last reference).
  A ground-truth scan the estimate has nothing for counts as a failure.
- **Success rate**: share of scan pairs with ``RE < RE_THRESHOLD_DEG`` and
  ``TE < TE_THRESHOLD_M`` (the thresholds of the benchmark too; defined here only).
- **ATE**: RMSE of positions after an SE(3) Umeyama alignment (``evo``: PoseTrajectory3D.align,
  metrics.APE on the translation part), and the RMSE without alignment (both trajectories
  start at the first scan's pose).
- **KITTI odometry metrics**: translation error (%) and rotation error (deg / 100 m) averaged
  over all sub-sequences of 100, 200, ..., 800 m of ground-truth path (the KITTI devkit's
  definition, every estimated scan a start), or ``n/a: too short`` below 100 m.
- **Latency** (a replay's, stored in the output bag): publish -> odometry arrival, median / p95.
- **Bias** (:func:`signed_step_error`, :func:`bias`): per scan pair, the translation error of the
  estimated increment in the ground-truth increment's frame, split into the component along
  the direction of travel and the horizontal one across it (left positive); their means with
  sign (mm) over the successful pairs, and the path length ratio (estimated / true) of the
  same pairs. A tracker that is 1 % short every scan shows -1 % of the step along, 0 across.

Example:
    relato score /tmp/run/estimate --gt /tmp/seq00_bag --json score.json --png traj.png
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from relato_core.errors import DataError

__all__ = [
    'KITTI_SEGMENTS_M',
    'RE_THRESHOLD_DEG',
    'REPLAY_METADATA_KEY',
    'TE_THRESHOLD_M',
    'Bias',
    'Counts',
    'Latency',
    'PairErrors',
    'Score',
    'TrajectoryErrors',
    'Trajectory',
    'bias',
    'configure',
    'format_table',
    'independent_scores',
    'kitti_errors',
    'plot_trajectories',
    'read_custom_data',
    'read_odometry',
    'read_transforms',
    'relative_errors',
    'run',
    'score_trajectory',
    'signed_step_error',
    'speed_path_m',
]

RE_THRESHOLD_DEG = 5.0  # a registration is a success below both thresholds
CLOSE_RE_DEG = 1.0  # the score table also counts the pairs off by more than this
TE_THRESHOLD_M = 0.6
KITTI_SEGMENTS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
REPLAY_METADATA_KEY = 'relato.replay'
_NS = 1_000_000_000


@dataclass
class Trajectory:
    """Stamped poses.

    Attributes:
        stamps_ns: ``(N,)`` int64 header stamps.
        poses: ``(N, 4, 4)`` float64 (``T_frame_child``).
        frame_id: the poses' frame.
        child_frame_id: the moving frame.
    """

    stamps_ns: np.ndarray
    poses: np.ndarray
    frame_id: str = ''
    child_frame_id: str = ''

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @classmethod
    def from_poses(cls, stamps_ns: Any, poses: Any, frame_id: str = '', child: str = ''):
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(stamps) != len(poses):
            raise DataError(f'{len(stamps)} stamps for {len(poses)} poses')
        order = np.argsort(stamps, kind='stable')
        return cls(stamps[order], poses[order], frame_id, child)


@dataclass
class Counts:
    """What was scored (the first fields of a :class:`Score`)."""

    name: str
    num_scans: int  # ground-truth scans
    num_pairs: int  # scan pairs scored (num_scans - 1)
    num_estimated: int  # pairs with an estimate
    num_success: int
    success_rate: float


@dataclass
class PairErrors:
    """Per-pair (relative) rotation and translation errors of a :class:`Score`."""

    re_median_deg: float
    te_median_m: float
    re_mean_deg: float
    te_mean_m: float
    re_max_deg: float
    te_max_m: float


@dataclass
class TrajectoryErrors:
    """Errors of the whole trajectory of a :class:`Score` (ATE, KITTI's drift)."""

    ate_rmse_m: float  # after SE(3) alignment
    ate_rmse_unaligned_m: float
    path_length_m: float
    kitti_t_pct: float | None
    kitti_r_deg_per_100m: float | None
    kitti_note: str


@dataclass
class Latency:
    """Latency figures of a :class:`Score` (the per-scan list is ``Score.latencies_ms``)."""

    latency_median_ms: float | None = None
    latency_p95_ms: float | None = None


@dataclass
class Bias:
    """Signed per-scan errors of a :class:`Score`: a drift along or across the travel."""

    along_mean_mm: float = math.nan  # mean signed per-scan error along travel (successful pairs)
    across_mean_mm: float = math.nan  # ... across travel, horizontal, left positive
    path_ratio: float = math.nan  # estimated / true path length over the same pairs
    # standard errors of the two means (std / sqrt(n)): a mean within ~2 of them is noise
    along_se_mm: float = math.nan
    across_se_mm: float = math.nan


@dataclass
class Score(Bias, Latency, TrajectoryErrors, PairErrors, Counts):
    """The scores of one estimate (``to_dict`` for JSON), by concern: :class:`Counts`,
    :class:`PairErrors`, :class:`TrajectoryErrors`, :class:`Latency`, :class:`Bias` (their
    fields in that order, then these)."""

    extra: dict[str, Any] = field(default_factory=dict)
    per_scan: list[dict[str, Any]] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)  # per answered scan, in order

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(asdict(self))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


# ----------------------------------------------------------------------------- bag reading


def _pose_matrix(position: Any, orientation: Any) -> np.ndarray:
    from relato_core.geometry.transforms import matrix_from_quaternion

    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise DataError('pose with a zero or non-finite quaternion')
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(q / norm)
    T[:3, 3] = [position.x, position.y, position.z]
    return T


def _messages(bag: str | Path, topic: str, msgtype: str):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    topic = topic if topic.startswith('/') else '/' + topic
    try:
        reader = Reader(Path(bag))
    except (FileNotFoundError, Exception) as err:  # rosbags raises its own ReaderError
        raise DataError(f'cannot open bag {bag}: {err}') from err
    with reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if conns and conns[0].msgtype != msgtype:
            raise DataError(f'{bag}: {topic} is {conns[0].msgtype}, expected {msgtype}')
        if not conns:
            return
        for conn, _t, raw in reader.messages(connections=conns):
            yield store.deserialize_cdr(raw, conn.msgtype)


def read_odometry(bag: str | Path, topic: str) -> Trajectory:
    """``nav_msgs/Odometry`` messages of ``topic`` as a trajectory (empty when absent).

    Raises:
        DataError: unreadable bag or a topic of another type.
    """
    stamps, poses, frame, child = [], [], '', ''
    for msg in _messages(bag, topic, 'nav_msgs/msg/Odometry'):
        stamps.append(msg.header.stamp.sec * _NS + msg.header.stamp.nanosec)
        poses.append(_pose_matrix(msg.pose.pose.position, msg.pose.pose.orientation))
        frame, child = msg.header.frame_id, msg.child_frame_id
    return Trajectory.from_poses(stamps, np.reshape(poses, (-1, 4, 4)), frame, child)


def read_transforms(bag: str | Path, topic: str) -> Trajectory:
    """``geometry_msgs/TransformStamped`` messages of ``topic`` (empty when absent)."""
    stamps, poses, frame, child = [], [], '', ''
    for msg in _messages(bag, topic, 'geometry_msgs/msg/TransformStamped'):
        stamps.append(msg.header.stamp.sec * _NS + msg.header.stamp.nanosec)
        poses.append(_pose_matrix(msg.transform.translation, msg.transform.rotation))
        frame, child = msg.header.frame_id, msg.child_frame_id
    return Trajectory.from_poses(stamps, np.reshape(poses, (-1, 4, 4)), frame, child)


def read_custom_data(bag: str | Path, key: str) -> Any:
    """A JSON value stored under ``custom_data[key]`` of a bag's metadata.yaml, or None."""
    try:
        meta = yaml.safe_load((Path(bag) / 'metadata.yaml').read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise DataError(f'{bag}: not a rosbag2 folder ({err})') from err
    custom = (meta.get('rosbag2_bagfile_information') or {}).get('custom_data') or {}
    return None if key not in custom else json.loads(custom[key])


# ----------------------------------------------------------------------------- metrics


def _errors(T_pred: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """Geodesic rotation error (deg) and translation error (m) of one ``(4, 4)`` pair."""
    from relato_core.geometry.metrics import transform_errors

    re, te = transform_errors(T_pred, T_gt)
    return float(re), float(te)


def signed_step_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float, float, float]:
    """The translation error of an estimated increment along and across the true travel.

    Both ``(4, 4)`` are ``T_ref_cur``. The error ``R_gt^T (t_est - t_gt)`` and the direction of
    travel ``R_gt^T t_gt`` are taken in the ground-truth increment's frame (``cur``); across is
    horizontal (that frame's ``z`` cross the travel direction: left positive).

    Returns:
        ``(along_m, across_m, est_step_m, gt_step_m)``; along and across are NaN for a true
        step under 1 mm or a vertical one (no direction of travel).
    """
    R = T_gt[:3, :3]
    t_gt, t_est = T_gt[:3, 3], T_est[:3, 3]
    err = R.T @ (t_est - t_gt)
    travel = R.T @ t_gt
    gt_step, est_step = float(np.linalg.norm(t_gt)), float(np.linalg.norm(t_est))
    left = np.array([-travel[1], travel[0], 0.0])  # z x travel
    if gt_step < 1e-3 or np.linalg.norm(left) < 1e-3 * gt_step:
        return math.nan, math.nan, est_step, gt_step
    along = float(err @ travel) / gt_step
    across = float(err @ left) / float(np.linalg.norm(left))
    return along, across, est_step, gt_step


def bias(rows: list[dict[str, Any]]) -> tuple[float, float, float]:
    """``(along_mean_mm, across_mean_mm, path_ratio)`` over the successful rows of
    :func:`relative_errors` (NaN when there are none)."""
    ok = [r for r in rows if r['success']]
    along = np.array([r['along_m'] for r in ok], dtype=np.float64)
    across = np.array([r['across_m'] for r in ok], dtype=np.float64)
    est = sum(r['est_step_m'] for r in ok)
    gt = sum(r['gt_step_m'] for r in ok)
    finite = np.isfinite(along)
    if not finite.any():
        return math.nan, math.nan, (est / gt if gt > 0 else math.nan)
    return (
        1e3 * float(np.mean(along[finite])),
        1e3 * float(np.mean(across[finite])),
        est / gt if gt > 0 else math.nan,
    )


def bias_standard_errors(rows: list[dict[str, Any]]) -> tuple[float, float]:
    """``(along_se_mm, across_se_mm)``: the standard errors of :func:`bias`'s two means
    (sample std / sqrt(n) over the same rows; NaN below two). A 300-scan drive whose per-scan
    error has a std of 6 mm resolves a mean to ~0.35 mm: a smaller "bias" is not one."""
    ok = [r for r in rows if r['success']]
    out = []
    for key in ('along_m', 'across_m'):
        x = np.array([r[key] for r in ok], dtype=np.float64)
        x = x[np.isfinite(x)]
        out.append(1e3 * float(np.std(x, ddof=1)) / np.sqrt(len(x)) if len(x) > 1 else math.nan)
    return out[0], out[1]


def relative_errors(
    estimate: Trajectory, gt: Trajectory, relative: Trajectory | None = None
) -> list[dict[str, Any]]:
    """Per-scan relative errors of the estimate against the ground truth.

    Args:
        estimate: poses per estimated scan (stamps among the ground truth's).
        gt: ground-truth poses, one per scan.
        relative: optional ``T_ref_cur`` per scan as published (else from the poses).

    Returns:
        One dict per ground-truth scan after the first: ``stamp_ns``, ``ref_stamp_ns``
        (None when missing), ``re_deg``, ``te_m`` (NaN when missing), ``success``, ``status``
        (``'ok'``, ``'failed'`` (above a threshold) or ``'missing'``), and
        :func:`signed_step_error`'s ``along_m``, ``across_m``, ``est_step_m``, ``gt_step_m``
        (NaN when missing).
    """
    est = {int(s): T for s, T in zip(estimate.stamps_ns, estimate.poses, strict=True)}
    rel = {}
    if relative is not None:
        rel = {int(s): T for s, T in zip(relative.stamps_ns, relative.poses, strict=True)}
    gt_of = {int(s): T for s, T in zip(gt.stamps_ns, gt.poses, strict=True)}
    rows = []
    ref = int(gt.stamps_ns[0]) if len(gt) and int(gt.stamps_ns[0]) in est else None
    for stamp in (int(s) for s in gt.stamps_ns[1:]):
        row: dict[str, Any] = {'stamp_ns': stamp, 'ref_stamp_ns': ref}
        if stamp not in est or ref is None:
            row.update(re_deg=math.nan, te_m=math.nan, success=False, status='missing',
                       along_m=math.nan, across_m=math.nan, est_step_m=math.nan,
                       gt_step_m=math.nan)  # fmt: skip
            rows.append(row)
            if stamp in est:
                ref = stamp
            continue
        T_est = rel.get(stamp)
        if T_est is None:
            T_est = np.linalg.inv(est[ref]) @ est[stamp]
        T_gt = np.linalg.inv(gt_of[ref]) @ gt_of[stamp]
        re, te = _errors(T_est, T_gt)
        ok = re < RE_THRESHOLD_DEG and te < TE_THRESHOLD_M
        along, across, est_step, gt_step = signed_step_error(T_est, T_gt)
        row.update(re_deg=re, te_m=te, success=ok, status='ok' if ok else 'failed')
        row.update(along_m=along, across_m=across, est_step_m=est_step, gt_step_m=gt_step)
        rows.append(row)
        ref = stamp
    return rows


def speed_path_m(seconds: np.ndarray, speed: np.ndarray, first: int, last: int) -> float:
    """The path from record ``first`` to ``last`` (inclusive) by integrating a forward speed
    (m/s, e.g. OXTS ``vf``) over its records' times (trapezoids)."""
    t = np.asarray(seconds[first : last + 1], np.float64)
    v = np.asarray(speed[first : last + 1], np.float64)
    return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)))


def independent_scores(
    estimate: Trajectory, orientation: Trajectory, speed_path: np.ndarray
) -> dict[str, float]:
    """An estimate against references that are no ICP answer: the rotation of each scan step
    against an independent orientation (``orientation``: poses at the scored stamps whose
    rotations are trusted, e.g. GPS/IMU; their positions are not used) and the path length
    against the integrated speed over the same span.

    Args:
        estimate: the estimated poses.
        orientation: the independent poses, one per scored stamp.
        speed_path: ``(len(orientation),)`` the path by integrated speed from the first scored
            stamp to each (m).

    Returns:
        ``re_orient_median_deg``, ``re_orient_mean_deg`` (over the steps the estimate has),
        ``path_m`` (the estimate's, over its poses at the scored stamps), ``speed_path_m`` (the
        integrated speed over the span from its first to its last such pose) and
        ``path_vs_speed`` (their ratio).
    """
    rows = [r for r in relative_errors(estimate, orientation) if r['status'] != 'missing']
    re = np.array([r['re_deg'] for r in rows]) if rows else np.array([math.nan])
    at = {int(s): k for k, s in enumerate(orientation.stamps_ns)}
    mine = [(at[int(s)], T) for s, T in zip(estimate.stamps_ns, estimate.poses, strict=True)
            if int(s) in at]  # fmt: skip
    path = speed = math.nan
    if len(mine) >= 2:
        path = float(_path_lengths(np.stack([T for _, T in mine]))[-1])
        speed = float(speed_path[mine[-1][0]] - speed_path[mine[0][0]])
    return {
        're_orient_median_deg': float(np.median(re)),
        're_orient_mean_deg': float(np.mean(re)),
        'path_m': path,
        'speed_path_m': speed,
        'path_vs_speed': path / speed if speed > 0 else math.nan,
    }


def _path_lengths(poses: np.ndarray) -> np.ndarray:
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def kitti_errors(
    est_poses: np.ndarray, gt_poses: np.ndarray, lengths: tuple[float, ...] = KITTI_SEGMENTS_M
) -> tuple[float | None, float | None, str]:
    """KITTI's relative translation (%) and rotation (deg / 100 m) errors.

    For every start scan and every length L, the first scan at least L metres of ground-truth
    path further on closes a segment; its error is ``inv(T_gt_seg) @ T_est_seg``, translation
    over L and rotation angle over L, averaged over all segments (as the KITTI devkit does).

    Args:
        est_poses: ``(N, 4, 4)`` estimated poses at the same scans as ``gt_poses``.
        gt_poses: ``(N, 4, 4)``.
        lengths: segment lengths (m).

    Returns:
        ``(t_pct, r_deg_per_100m, note)``; ``(None, None, 'n/a: too short ...')`` when the
        path is shorter than the shortest segment.
    """
    if len(gt_poses) < 2:
        return None, None, 'n/a: too short (fewer than 2 scans)'
    dist = _path_lengths(gt_poses)
    if dist[-1] < min(lengths):
        return None, None, f'n/a: too short ({dist[-1]:.1f} m < {min(lengths):.0f} m)'
    t_errs, r_errs = [], []
    for first in range(len(gt_poses)):
        for length in lengths:
            last = int(np.searchsorted(dist, dist[first] + length))
            if last >= len(gt_poses):
                continue
            d_gt = np.linalg.inv(gt_poses[first]) @ gt_poses[last]
            d_est = np.linalg.inv(est_poses[first]) @ est_poses[last]
            r_deg, t_m = _errors(d_est, d_gt)
            t_errs.append(t_m / length)
            r_errs.append(r_deg / length)
    used = sorted({L for L in lengths if L <= dist[-1]})
    note = f'{len(t_errs)} segments of {", ".join(f"{L:.0f}" for L in used)} m'
    return 100.0 * float(np.mean(t_errs)), 100.0 * float(np.mean(r_errs)), note


def _ate(est_poses: np.ndarray, gt_poses: np.ndarray, stamps_s: np.ndarray) -> tuple[float, float]:
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    unaligned = float(np.sqrt(np.mean(np.sum((est_poses - gt_poses)[:, :3, 3] ** 2, axis=1))))
    if len(gt_poses) < 3:
        return unaligned, unaligned
    ref = PoseTrajectory3D(poses_se3=list(gt_poses), timestamps=stamps_s)
    est = PoseTrajectory3D(poses_se3=list(est_poses), timestamps=stamps_s)
    try:
        est.align(ref, correct_scale=False)
    except Exception:  # noqa: BLE001 (evo raises GeometryException on degenerate input)
        return unaligned, unaligned
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse)), unaligned


def _sensor_frame(traj: Trajectory, extrinsic: np.ndarray | None) -> Trajectory:
    """Base-frame poses ``M T M^-1`` -> sensor frame ``M^-1 T M`` (``M = T_base_sensor``)."""
    if extrinsic is None or np.allclose(extrinsic, np.eye(4)):
        return traj
    inv = np.linalg.inv(extrinsic)
    return Trajectory(traj.stamps_ns, inv @ traj.poses @ extrinsic, traj.frame_id, 'sensor')


def score_trajectory(
    name: str,
    estimate: Trajectory,
    gt: Trajectory,
    *,
    relative: Trajectory | None = None,
    latencies_ms: list[float] | None = None,
    extrinsic: np.ndarray | None = None,
    extra: dict[str, Any] | None = None,
) -> Score:
    """All the metrics of one estimate.

    Args:
        name: label (``'relato'``, ``'kiss-icp'``).
        estimate: estimated poses (stamped like the ground-truth scans).
        gt: ground-truth poses of every scan.
        relative: the relative transforms as published, ``T_prev_cur`` in the sensor frame
            (optional).
        latencies_ms: per-scan latencies (optional).
        extrinsic: ``(4, 4)`` ``T_base_sensor`` when the estimate is of the base frame.
        extra: anything to carry into the JSON (timeouts, node parameters).

    Raises:
        DataError: no ground truth.
    """
    if len(gt) < 2:
        raise DataError(f'ground truth has {len(gt)} poses; need at least 2 scans')
    estimate = _sensor_frame(estimate, extrinsic)  # relative transforms are sensor-frame
    rows = relative_errors(estimate, gt, relative)
    done = [r for r in rows if r['status'] != 'missing']
    re = np.array([r['re_deg'] for r in done]) if done else np.array([math.nan])
    te = np.array([r['te_m'] for r in done]) if done else np.array([math.nan])
    # absolute metrics on the scans both have
    index = {int(s): k for k, s in enumerate(estimate.stamps_ns)}
    common = [k for k, s in enumerate(gt.stamps_ns) if int(s) in index]
    gt_common = gt.poses[common]
    est_common = estimate.poses[[index[int(gt.stamps_ns[k])] for k in common]]
    if len(common) >= 2:
        # the estimate's odometry frame is its first pose: express both from there
        first = common[0]
        est_rel = np.linalg.inv(est_common[0]) @ est_common
        gt_rel = np.linalg.inv(gt.poses[first]) @ gt_common
        stamps_s = (gt.stamps_ns[common] - gt.stamps_ns[0]) / _NS
        ate, ate_raw = _ate(est_rel, gt_rel, stamps_s)
        kt, kr, note = kitti_errors(est_rel, gt_rel)
    else:
        ate = ate_raw = math.nan
        kt, kr, note = None, None, 'n/a: fewer than 2 estimated scans'
    lat = np.asarray(latencies_ms or [], dtype=np.float64)
    along_mm, across_mm, path_ratio = bias(rows)
    along_se, across_se = bias_standard_errors(rows)
    num_success = sum(bool(r['success']) for r in rows)
    return Score(
        name=name,
        num_scans=len(gt),
        num_pairs=len(rows),
        num_estimated=len(done),
        num_success=num_success,
        success_rate=num_success / len(rows) if rows else math.nan,
        re_median_deg=float(np.median(re)),
        te_median_m=float(np.median(te)),
        re_mean_deg=float(np.mean(re)),
        te_mean_m=float(np.mean(te)),
        re_max_deg=float(np.max(re)),
        te_max_m=float(np.max(te)),
        ate_rmse_m=ate,
        ate_rmse_unaligned_m=ate_raw,
        path_length_m=float(_path_lengths(gt.poses)[-1]),
        kitti_t_pct=kt,
        kitti_r_deg_per_100m=kr,
        kitti_note=note,
        latency_median_ms=float(np.median(lat)) if lat.size else None,
        latency_p95_ms=float(np.percentile(lat, 95)) if lat.size else None,
        along_mean_mm=along_mm,
        across_mean_mm=across_mm,
        path_ratio=path_ratio,
        along_se_mm=along_se,
        across_se_mm=across_se,
        extra=dict(extra or {}),
        per_scan=rows,
        latencies_ms=[float(x) for x in lat],
    )


# ----------------------------------------------------------------------------- reporting


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return 'n/a'
    if isinstance(value, float):
        return 'n/a' if not math.isfinite(value) else f'{value:.{digits}f}'
    return str(value)


def _pm(mean: float | None, se: float | None, digits: int = 2) -> str:
    """``mean ± se`` (the mean alone when the error is unknown)."""
    if se is None or not math.isfinite(se):
        return _fmt(mean, digits)
    return f'{_fmt(mean, digits)} ± {_fmt(se, digits)}'


def _off_pairs(score: Score, shown: int = 6) -> str:
    """How many scored pairs have ``RE > CLOSE_RE_DEG`` (successes or not), and which: the
    number of each pair's later scan (1 = the second scan)."""
    off = [k + 1 for k, r in enumerate(score.per_scan) if r['re_deg'] > CLOSE_RE_DEG]
    if not off:
        return '0'
    listed = ', '.join(str(k) for k in off[:shown]) + (', ...' if len(off) > shown else '')
    return f'{len(off)} ({listed})'


def format_table(scores: list[Score]) -> str:
    """The scores side by side as a plain-text table."""
    rows = [
        ('scan pairs', lambda s: str(s.num_pairs)),
        ('estimated', lambda s: str(s.num_estimated)),
        (
            f'success (RE<{RE_THRESHOLD_DEG:g}deg, TE<{TE_THRESHOLD_M:g}m)',
            lambda s: f'{s.num_success}/{s.num_pairs} ({100 * s.success_rate:.1f}%)',
        ),
        (f'pairs off by > {CLOSE_RE_DEG:g} deg (scan numbers)', _off_pairs),
        ('RE median / max (deg)', lambda s: f'{_fmt(s.re_median_deg)} / {_fmt(s.re_max_deg)}'),
        ('TE median / max (m)', lambda s: f'{_fmt(s.te_median_m)} / {_fmt(s.te_max_m)}'),
        (
            'mean signed error along / across (mm, ± standard error)',
            lambda s: (
                f'{_pm(s.along_mean_mm, s.along_se_mm)} / {_pm(s.across_mean_mm, s.across_se_mm)}'
            ),
        ),
        ('path length ratio (est / true)', lambda s: _fmt(s.path_ratio, 4)),
        ('ATE RMSE, SE(3)-aligned (m)', lambda s: _fmt(s.ate_rmse_m)),
        ('ATE RMSE, unaligned (m)', lambda s: _fmt(s.ate_rmse_unaligned_m)),
        ('KITTI t_err (%)', lambda s: _fmt(s.kitti_t_pct, 2) if s.kitti_t_pct else s.kitti_note),
        ('KITTI r_err (deg/100m)', lambda s: _fmt(s.kitti_r_deg_per_100m, 3)),
        (
            'latency median / p95 (ms)',
            lambda s: f'{_fmt(s.latency_median_ms, 0)} / {_fmt(s.latency_p95_ms, 0)}',
        ),
    ]
    extras = sorted({k for s in scores for k, v in s.extra.items() if isinstance(v, (int, float))})
    for key in extras:
        rows.append((key, lambda s, key=key: _fmt(s.extra.get(key))))
    header = ['metric'] + [s.name for s in scores]
    body = [[label] + [fn(s) for s in scores] for label, fn in rows]
    widths = [max(len(r[c]) for r in [header, *body]) for c in range(len(header))]
    line = '  '.join('-' * w for w in widths)
    out = ['  '.join(h.ljust(w) for h, w in zip(header, widths, strict=True)), line]
    out += ['  '.join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in body]
    if scores:
        out.append(f'path length of the ground truth: {scores[0].path_length_m:.1f} m')
    for s in scores:
        if isinstance(s.extra.get('note'), str):
            out.append(f'{s.name} latency: {s.extra["note"]}')
    return '\n'.join(out)


def plot_trajectories(
    path: str | Path, gt: Trajectory, estimates: dict[str, Trajectory], title: str = ''
) -> None:
    """Top view (x, y) of the ground truth and the estimates, each from its first pose."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    g = np.linalg.inv(gt.poses[0]) @ gt.poses
    ax.plot(g[:, 0, 3], g[:, 1, 3], 'k-', lw=2, label='ground truth')
    ax.plot(g[0, 0, 3], g[0, 1, 3], 'ko')
    for name, traj in estimates.items():
        if len(traj) == 0:
            continue
        e = np.linalg.inv(traj.poses[0]) @ traj.poses
        ax.plot(e[:, 0, 3], e[:, 1, 3], '.-', lw=1, label=name)
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(title or 'trajectory, top view (first scan at the origin)', fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI


def score_bags(
    out_bag: str | Path,
    gt_bag: str | Path,
    *,
    gt_topic: str = '/ground_truth',
    estimates: tuple[tuple[str, str, str | None], ...] = (
        ('relato', '/odom', '/relative_transform'),
        ('kiss-icp', '/kiss_icp/odom', None),
    ),
) -> tuple[list[Score], Trajectory, dict[str, Trajectory]]:
    """Scores every estimate found in ``out_bag`` against ``gt_bag``'s ground truth.

    Args:
        out_bag: a replay's output bag.
        gt_bag: the bag with ``gt_topic``.
        gt_topic: the ground truth topic.
        estimates: ``(name, odometry topic, relative-transform topic or None)``.

    Returns:
        ``(scores, ground truth, estimated trajectories by name)``.

    Raises:
        DataError: no ground truth, or no estimate at all.
    """
    gt = read_odometry(gt_bag, gt_topic)
    if len(gt) < 2:
        raise DataError(f'{gt_bag}: no ground truth on {gt_topic} (need >= 2 poses)')
    replay = read_custom_data(out_bag, REPLAY_METADATA_KEY) or {}
    extrinsic = None
    if replay.get('extrinsic') is not None:
        extrinsic = np.asarray(replay['extrinsic'], dtype=np.float64).reshape(4, 4)
    scores, trajs = [], {}
    for name, odom_topic, rel_topic in estimates:
        traj = read_odometry(out_bag, odom_topic)
        if len(traj) == 0:
            continue
        rel = read_transforms(out_bag, rel_topic) if rel_topic else None
        info = dict(replay.get(name, {}))
        lat = info.pop('latencies_ms', None)
        trajs[name] = _sensor_frame(traj, extrinsic if name == 'relato' else None)
        scores.append(
            score_trajectory(
                name,
                traj,
                gt,
                relative=rel if rel is not None and len(rel) else None,
                latencies_ms=lat,
                extrinsic=extrinsic if name == 'relato' else None,
                extra=info,
            )
        )
    if not scores:
        raise DataError(f'{out_bag}: no estimate on {[e[1] for e in estimates]}')
    return scores, gt, trajs


def write_report(
    scores: list[Score],
    gt: Trajectory,
    trajs: dict[str, Trajectory],
    json_path: str | Path | None,
    png_path: str | Path | None,
    title: str = '',
) -> None:
    """Writes the JSON (all scores, per-scan rows) and the PNG (top view)."""
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        payload = {s.name: s.to_dict() for s in scores}
        payload['thresholds'] = {'re_deg': RE_THRESHOLD_DEG, 'te_m': TE_THRESHOLD_M}
        Path(json_path).write_text(json.dumps(payload, indent=1))
    if png_path:
        plot_trajectories(png_path, gt, trajs, title)


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``relato score`` arguments."""
    parser.add_argument('out_bag', type=Path, help="a replay's output bag (relato replay)")
    parser.add_argument(
        '--gt',
        type=Path,
        default=None,
        help='bag with /ground_truth (default: the output bag, which carries a copy)',
    )
    parser.add_argument('--gt-topic', default='/ground_truth')
    parser.add_argument('--json', type=Path, default=None, help='write the scores here')
    parser.add_argument('--png', type=Path, default=None, help='write the top view here')


def run(args: argparse.Namespace) -> int:
    """Scores an output bag and prints the table."""
    try:
        scores, gt, trajs = score_bags(
            args.out_bag, args.gt or args.out_bag, gt_topic=args.gt_topic
        )
    except DataError as err:
        print(f'relato score: error: {err}', file=sys.stderr)
        return 2
    print(format_table(scores))
    write_report(scores, gt, trajs, args.json, args.png)
    for label, path in (('JSON', args.json), ('PNG', args.png)):
        if path:
            print(f'score: {label} written to {path}')
    return 0

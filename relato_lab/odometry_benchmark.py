"""``relato benchmark-odometry``: the live node vs KISS-ICP and GenZ-ICP, per scan rate.

For every case (a real KITTI sequence or raw drive in the data root, ``RELATO_DATA`` or
../shared/data, or a simulated long drive; every N-th frame, an optional added yaw per scan):

1. the scans are written as a bag (:func:`relato_lab.data.kitti2bag.convert`, dense-ICP
   reference ground truth for the real data, the simulator's exact poses for a simulated
   drive);
2. the bag is replayed at its recorded pace through a freshly started ``registration_node``
   (:func:`relato_lab.replay.replay`, default parameters plus ``--param``): the node drops
   what it cannot keep up with, so "scans with odometry" is what a robot would get;
3. KISS-ICP 1.3 and GenZ-ICP run in this process on the same scans (no deskew, 100 m range;
   their latency is their compute time per scan, they never drop a scan); where the clouds
   carry per-point times (a simulated drive with rolling acquisition) KISS-ICP runs a second
   time with its own deskewing on those times, as ``kiss-icp+deskew``
   (:func:`relato_lab.replay.baseline.run_kiss_icp`, scored at the stamp);
4. all three are scored alike (:mod:`relato_lab.scoring`: success = RE < 5 deg and
   TE < 0.6 m per scan pair, ATE after SE(3) alignment, RE/TE medians, the mean signed
   per-scan error along and across travel in mm and the path length ratio, which show a
   bias), and the node's own counters say which path produced each pose (tracking / global /
   fallback / cross-check).

The 154-scan drive ``raw0005`` (KITTI raw 0005, held out: no default was chosen on it) is in the
default set where its scans are built (``RELATO_RAW0005`` or ``DATA/kitti_raw_0005``; skipped with
a line otherwise). Its rows add two references that are no ICP answer: the per-scan rotation
against the car's GPS/IMU orientation and the path length against the integrated forward speed
(:data:`RESOLUTION` says what each reference resolves).

Simulated long drives (``simSS-SENSOR`` with rolling acquisition, ``simSS-SENSOR-norolling``
without; SENSOR any of :data:`relato_lab.data.sensors.SENSORS`): ``SIM_FRAMES`` scans at 10 Hz
along the real trajectory of KITTI odometry sequence SS (``poses/SS.txt``, 00-10 in
../shared): from frame ``SIM_START`` of 00 (211 m with turns), from frame 0 of the others
(:func:`sim_start`), simulated once and cached under ``OUT/sequences/``. Not in the default set
(~1.5 min to simulate and ~2 min to run per case on 2 cores).

Hand-held walks (``building-SENSOR``, ``building-SENSOR-gaps``): ``SIM_FRAMES`` scans at 10 Hz
of a sensor carried through the simulator's building (:mod:`relato_lab.data.building`: the
aliased corridors and hall, stairs, yaw swings up to 90 deg/s), rolling acquisition; ``-gaps``
drops the scans of ``WALK_GAPS`` (2 s each), so that the node starts cold after each gap. Run
them at 10, 5 and 2 Hz: ``building-os0-32@1,building-os0-32@2,building-os0-32@5``.

Every method's "wrong" counts the scans it posed whose pair is not a success (RE >= 5 deg or
TE >= 0.6 m): an answer given with confidence that is wrong; a scan without an answer is not.

Writes ``OUT/odometry.json``, ``OUT/odometry.md`` (the table) and ``OUT/odometry.png``.

Example:
    relato benchmark-odometry --out /tmp/odo           # every case (~4 min on 2 cores)
    relato benchmark-odometry --cases kitti00@1,kitti00@5+90
    relato benchmark-odometry --cases sim00-hdl64@1,sim00-vlp16@1,sim00-hdl64-norolling@1
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.errors import DataError

__all__ = [
    'Case',
    'DEFAULT_CASES',
    'PATH_COUNTERS',
    'SIM_FRAMES',
    'SIM_START',
    'configure',
    'parse_cases',
    'run',
    'run_case',
    'sim_start',
    'simulated_drive',
    'simulated_walk',
]

# name -> folder under the data root (a set built elsewhere: relato_lab.data.real)
DATASETS = {
    'kitti00': 'kitti_odometry_00/sequences/00',
    'raw': 'kitti_raw_drive_22frames',
    'raw0005': 'kitti_raw_0005/sequences/00',
}
# sets whose scans are built apart from their references (skipped with a line where not built),
# and scored against their GPS/IMU too
BUILT = {'raw0005': 'raw0005'}
# simulated long drives: SIM_FRAMES scans at 10 Hz along poses/SS.txt (simSS-SENSOR) from
# frame SIM_START of sequence 00 (its first 1,200 frames are a loop the others repeat), frame
# 0 of the others
SIM_FRAMES = 300
SIM_START = 1200
SIM_POSES_DIR = 'kitti_odometry_00/poses'
SIM_SEED = 0
# the frames a '-gaps' walk leaves out: [start, stop) at 10 Hz
WALK_GAPS = ((100, 120), (200, 220))
# every N-th frame of 10 Hz recordings: 10, 5, 2 and 1 Hz; then 2 Hz with +90 deg per scan
DEFAULT_CASES = (
    'kitti00@1,kitti00@2,kitti00@5,kitti00@10,kitti00@5+90,raw@1,raw@2,raw@5,raw@10,raw@5+90,'
    'raw0005@1,raw0005@5,raw0005@5+90'
)
# what each reference of the long drive can resolve (its README, measured on its files)
RESOLUTION = (
    'References (raw0005): ATE against the dense-ICP chain (locally the most precise, but an '
    'ICP answer: an ICP-style odometry agrees with it for reasons that are not accuracy; the two '
    'ICP references differ by 0.09 m ATE); RE per scan against the GPS/IMU orientation (OXTS '
    'RT3003, heading accuracy ~0.1 deg: differences of a few hundredths of a degree in the '
    'median rank, single steps do not); path against the integrated forward speed vf '
    '(71.32 m over the drive, +-~0.1 %; at 2 Hz the estimate sums chords of a curved path, '
    '<0.05 % shorter). OXTS positions (posacc 0.3-0.5 m, not RTK-fixed) are not used.'
)
# the node's /diagnostics counters of the paths (see relato_ros.node.NodeStats)
PATH_COUNTERS = ('path_tracking', 'path_global', 'path_fallback', 'crosscheck_runs',
                 'crosscheck_disagreed', 'relocalised')  # fmt: skip
PEERS = ('kiss-icp', 'genz-icp')
DESKEWING_PEER = 'kiss-icp+deskew'  # where the clouds carry per-point times


@dataclass(frozen=True)
class Case:
    """One benchmark case: ``dataset@every[+yaw]``."""

    dataset: str
    every: int
    yaw_deg: float = 0.0

    @property
    def name(self) -> str:
        yaw = f'+{self.yaw_deg:g}' if self.yaw_deg else ''
        return f'{self.dataset}@{self.every}{yaw}'

    @property
    def hz(self) -> float:
        return 10.0 / self.every


def parse_cases(text: str) -> list[Case]:
    """``'kitti00@1,raw@5+90'`` -> cases.

    Raises:
        DataError: an unknown dataset or a malformed entry.
    """
    cases = []
    for item in filter(None, (t.strip() for t in text.split(','))):
        try:
            dataset, rest = item.split('@')
            every, _, yaw = rest.partition('+')
            case = Case(dataset, int(every), float(yaw) if yaw else 0.0)
        except ValueError as err:
            raise DataError(f'case {item!r}: expected dataset@every[+yaw_deg]') from err
        known = case.dataset in DATASETS or _walk_parts(case.dataset) is not None
        if not known and _sim_sensor(case.dataset) is None:
            raise DataError(
                f'case {item!r}: dataset must be one of {sorted(DATASETS)}, '
                f'simSS-SENSOR[-norolling] (SS: a KITTI trajectory 00-10) or '
                f'building-SENSOR[-gaps] (SENSOR: {", ".join(_sensor_names())})'
            )
        if case.yaw_deg and _walk_parts(case.dataset) is not None:
            raise DataError(f'case {item!r}: a hand-held walk turns by itself (no +yaw)')
        if case.every < 1:
            raise DataError(f'case {item!r}: every must be >= 1')
        cases.append(case)
    return cases


def _sensor_names() -> list[str]:
    from relato_lab.data.sensors import SENSORS

    return list(SENSORS)


def _sim_parts(dataset: str) -> tuple[str, str, bool] | None:
    """``'sim05-vlp16'`` -> ``('05', 'vlp16', True)`` (``simSS-SENSOR[-norolling]``, SS the
    two digits of a KITTI odometry trajectory); None for anything else."""
    seq, _, name = dataset.partition('-')
    if len(seq) != 5 or not seq.startswith('sim') or not seq[3:].isdigit():
        return None
    rolling = not name.endswith('-norolling')
    name = name.removesuffix('-norolling')
    return (seq[3:], name, rolling) if name in _sensor_names() else None


def _sim_sensor(dataset: str) -> tuple[str, bool] | None:
    """``'sim00-vlp16'`` -> ``('vlp16', True)``, ``'sim00-hdl64-norolling'`` -> ``('hdl64',
    False)``; None for anything else."""
    parts = _sim_parts(dataset)
    return None if parts is None else parts[1:]


def _walk_parts(dataset: str) -> tuple[str, bool] | None:
    """``'building-os0-32-gaps'`` -> ``('os0-32', True)``; None for anything else."""
    if not dataset.startswith('building-'):
        return None
    name = dataset.removeprefix('building-')
    gaps = name.endswith('-gaps')
    name = name.removesuffix('-gaps')
    return (name, gaps) if name in _sensor_names() else None


def simulated_walk(dataset: str, cache: Path) -> Path:
    """The sequence folder of a hand-held walk (``building-SENSOR[-gaps]``), simulated into
    ``cache`` once; ``-gaps``: the same walk without the scans of ``WALK_GAPS`` (links)."""
    from relato_lab.data.synth import sensor_model, simulate_sequence

    parsed = _walk_parts(dataset)
    if parsed is None:
        raise DataError(f'{dataset!r} is not a hand-held walk')
    sensor, gaps = parsed
    folder = cache / f'building-{sensor}'
    seq_dir = folder / 'sequences' / '00'
    if not (folder / 'complete').exists():
        simulate_sequence(folder, SIM_FRAMES, seed=SIM_SEED, hz=10.0, progress=False,
                          sensor=sensor_model(sensor), rolling=True, scene='building')  # fmt: skip
        (folder / 'complete').write_text(json.dumps({'sensor': sensor, 'seed': SIM_SEED}))
    if not gaps:
        return seq_dir
    gapped = cache / f'{dataset}' / 'sequences' / '00'
    if not (gapped / 'poses.txt').exists():
        _link_without(seq_dir, gapped, WALK_GAPS)
    return gapped


def _link_without(seq_dir: Path, out: Path, gaps: tuple[tuple[int, int], ...]) -> None:
    """A copy of a sequence folder without the frames in ``gaps`` (scans linked)."""
    import shutil

    dropped = {f for a, b in gaps for f in range(a, b)}
    for sub in ('velodyne', 'point_times'):
        if not (seq_dir / sub).is_dir():
            continue
        (out / sub).mkdir(parents=True, exist_ok=True)
        for file in sorted((seq_dir / sub).iterdir()):
            if file.stem.isdigit() and int(file.stem) not in dropped:
                (out / sub / file.name).symlink_to(file.resolve())
    for file in seq_dir.iterdir():
        if file.is_file():
            shutil.copy(file, out / file.name)


def sim_start(sequence: str) -> int:
    """The first frame of ``simSS``'s stretch of ``poses/SS.txt``."""
    return SIM_START if sequence == '00' else 0


def simulated_drive(
    dataset: str, data_root: Path, cache: Path, yaw_per_frame: float = 0.0
) -> Path:
    """The sequence folder of a simulated long drive, simulated into ``cache`` once.

    ``SIM_FRAMES`` scans at 10 Hz along ``poses/00.txt`` from frame ``SIM_START`` (the stretch
    is written to ``cache`` as the trajectory file, one pose more for the last revolution).
    ``yaw_per_frame`` (deg per 10 Hz frame): the sensor also spins about its z axis, at a
    constant rate during every sweep as well (with rolling acquisition each column is taken
    where the spin has turned it): an added turn the scans' per-point times agree with. A
    turn added to finished scans afterwards (``kitti2bag``'s ``yaw_per_scan_deg``) would
    leave their times describing a sweep that did not turn, which no deskewing can match.

    Raises:
        DataError: not a simulated dataset, or the pose file is missing or too short.
    """
    from relato_lab.data.synth import sensor_model, simulate_sequence

    parsed = _sim_parts(dataset)
    if parsed is None:
        raise DataError(f'{dataset!r} is not a simulated drive')
    sequence, sensor, rolling = parsed
    start = sim_start(sequence)
    folder = cache / (dataset + (f'_spin{yaw_per_frame:g}' if yaw_per_frame else ''))
    seq_dir = folder / 'sequences' / '00'
    done = folder / 'complete'
    if done.exists():
        return seq_dir
    poses = data_root / SIM_POSES_DIR / f'{sequence}.txt'
    if not poses.is_file():
        raise DataError(f'{poses} not found (the KITTI trajectories of ../shared/data)')
    lines = poses.read_text().splitlines()[start : start + SIM_FRAMES + 2]
    if len(lines) < SIM_FRAMES + 2:
        raise DataError(f'{poses}: fewer than {start + SIM_FRAMES + 2} poses')
    folder.mkdir(parents=True, exist_ok=True)
    stretch = folder / f'poses_{start}.txt'
    stretch.write_text('\n'.join(lines) + '\n')
    simulate_sequence(folder, SIM_FRAMES, seed=SIM_SEED, trajectory=stretch, hz=10.0,
                      progress=False, sensor=sensor_model(sensor), rolling=rolling,
                      yaw_per_scan=yaw_per_frame)  # fmt: skip
    done.write_text(json.dumps({'sensor': sensor, 'rolling': rolling, 'start': start,
                                'sequence': sequence,
                                'frames': SIM_FRAMES, 'seed': SIM_SEED,
                                'yaw_per_frame': yaw_per_frame}))  # fmt: skip
    return seq_dir


def _peer(name: str) -> Any:
    if name == 'kiss-icp':
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        config = KISSConfig()
        config.data.deskew = False
        config.data.max_range = 100.0
        config.mapping.voxel_size = config.data.max_range / 100.0  # kiss_icp's own rule
        return KissICP(config)
    if name == 'genz-icp':
        from genz_icp.config import GenZConfig
        from genz_icp.genz_icp import GenZICP

        config = GenZConfig()
        config.data.deskew = False
        config.data.max_range = 100.0
        return GenZICP(config)
    raise DataError(f'unknown peer {name!r}')


def run_peer(name: str, bag: str | Path) -> tuple[Any, list[float]]:
    """A peer over the bag's scans in this process: ``(Trajectory, compute ms per scan)``."""
    from relato_core.pointcloud2 import cloud_to_numpy
    from relato_lab.replay.bag import bag_clouds
    from relato_lab.scoring import Trajectory

    method = _peer(name)
    stamps, poses, times = [], [], []
    for msg in bag_clouds(bag):
        cloud = cloud_to_numpy(msg)
        t = time.perf_counter()
        # empty timestamps: zero per-point stamps make KISS-ICP abort the process
        xyz = np.ascontiguousarray(cloud.xyz, np.float64)
        method.register_frame(xyz, timestamps=np.array([]))
        times.append(1e3 * (time.perf_counter() - t))
        stamps.append(cloud.stamp_ns)
        poses.append(np.asarray(method.last_pose, np.float64).copy())
    return Trajectory.from_poses(stamps, np.stack(poses), 'odom', 'velodyne'), times


def _has_point_times(bag: str | Path) -> bool:
    """Whether the bag's first cloud carries a per-point time field a driver writes."""
    from relato_core.pointcloud2 import CloudFormatError, cloud_to_numpy
    from relato_lab.replay.bag import bag_clouds

    clouds = bag_clouds(bag)
    try:
        msg = next(clouds, None)
    finally:
        clouds.close()
    if msg is None:
        return False
    try:
        return cloud_to_numpy(msg, with_times=True).times is not None
    except CloudFormatError:
        return False


def _node_counters(out_bag: Path) -> dict[str, float]:
    """The node's counters in its last ``/diagnostics`` message of the replay, and its own
    times there (``*_ms``: the latency from a scan's arrival in the node to its publication,
    median and max, and the registrar's median, over the node's last 50 scans)."""
    from relato_lab.scoring import _messages

    last: dict[str, float] = {}
    for msg in _messages(out_bag, '/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'):
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if 'received' in values:
                last = {k: int(v) for k, v in values.items() if v.lstrip('-').isdigit()}
                last.update({k: _float(v) for k, v in values.items() if k.endswith('_ms')})
    return last


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return float('nan')


def run_case(case: Case, data_root: Path, out: Path, params: list[str], progress: bool) -> dict:
    """Converts, replays and scores one case; returns its row (all methods)."""
    from relato_lab.data.kitti2bag import convert
    from relato_lab.replay import replay
    from relato_lab.scoring import score_bags, score_trajectory, write_report

    simulated = case.dataset not in DATASETS
    added_yaw = case.yaw_deg  # real scans: turned afterwards (they carry no per-point times)
    if _walk_parts(case.dataset) is not None:
        seq_dir = simulated_walk(case.dataset, out / 'sequences')
        added_yaw = 0.0
    elif simulated:  # the spin simulated, so that the sweeps turn with it (simulated_drive)
        spin = case.yaw_deg / case.every
        seq_dir = simulated_drive(case.dataset, data_root, out / 'sequences', spin)
        added_yaw = 0.0
    else:
        seq_dir = dataset_dir(case.dataset, data_root)
    if not seq_dir.is_dir():
        raise DataError(f'{seq_dir} not found (the real KITTI data of ../shared/data)')
    folder = out / case.name.replace('@', '_at_').replace('+', '_yaw')
    bag = folder / 'input'
    if not bag.exists():
        convert(seq_dir, bag, every=case.every, yaw_per_scan_deg=added_yaw,
                ground_truth='poses' if simulated else 'reference', progress=False)  # fmt: skip
    result = replay(bag, folder / 'run', rate='recorded', params=params, progress=progress)
    scores, gt, trajs = score_bags(result.out_bag, bag, estimates=(
        ('relato', '/odom', '/relative_transform'),))  # fmt: skip
    counters = _node_counters(result.out_bag)
    methods: dict[str, dict[str, Any]] = {}
    rel = scores[0]
    methods['relato'] = _row(rel, result.odometry, result.published, counters)
    for peer in PEERS:
        traj, times = run_peer(peer, bag)
        s = score_trajectory(peer, traj, gt, latencies_ms=times)
        trajs[peer] = traj
        methods[peer] = _row(s, len(traj), len(traj), {})
        scores.append(s)
    if _has_point_times(bag):
        from relato_lab.replay.baseline import run_kiss_icp

        traj, times = run_kiss_icp(bag)  # its own deskew, from the clouds' times
        s = score_trajectory(DESKEWING_PEER, traj, gt, latencies_ms=times)
        trajs[DESKEWING_PEER] = traj
        methods[DESKEWING_PEER] = _row(s, len(traj), len(traj), {})
        scores.append(s)
    if case.dataset in BUILT:
        _add_independent(case, seq_dir, data_root, gt, trajs, methods)
    write_report(scores, gt, trajs, folder / 'score.json', folder / 'trajectory.png', case.name)
    return {'case': case.name, 'hz': case.hz, 'yaw_deg': case.yaw_deg, 'scans': len(gt),
            'methods': methods, 'node_counters': counters}  # fmt: skip


def dataset_dir(dataset: str, data_root: Path) -> Path:
    """The sequence folder of a real dataset (:data:`DATASETS`; a :data:`BUILT` one where
    ``RELATO_RAW0005`` or the data root holds its built scans).

    Raises:
        DataError: a built set that is not built (how to build it).
    """
    if dataset in BUILT:
        from relato_lab.data.real import real_set

        return real_set(BUILT[dataset]).sequence(data_root)
    return data_root / DATASETS[dataset]


def _add_independent(
    case: Case, seq_dir: Path, data_root: Path, gt: Any, trajs: dict, methods: dict
) -> None:
    """Adds to each method's row its per-scan rotation against the GPS/IMU orientation and its
    path against the integrated forward speed (:func:`relato_lab.scoring.independent_scores`),
    and the ICP chain's path beside them."""
    from relato_lab.data.kitti import OXTS_VF, KittiSequence, read_oxts, read_poses
    from relato_lab.data.kitti2bag import select_frames
    from relato_lab.data.real import real_set
    from relato_lab.scoring import Trajectory, _path_lengths, independent_scores, speed_path_m

    refs = real_set(BUILT[case.dataset]).references(data_root)
    frames, _ = select_frames(KittiSequence(seq_dir), every=case.every)
    if len(frames) != len(gt):
        raise DataError(f'{case.name}: {len(frames)} frames for {len(gt)} ground-truth poses')
    oxts = read_poses(refs / 'poses_oxts.txt')
    records, seconds = read_oxts(refs)
    spin = [np.eye(4) for _ in frames]
    for k, T in enumerate(spin):  # the added yaw, as ground_truth_poses applies it
        c, s = np.cos(np.radians(-k * case.yaw_deg)), np.sin(np.radians(-k * case.yaw_deg))
        T[:2, :2] = [[c, -s], [s, c]]
    first = np.linalg.inv(oxts[frames[0]])
    orient = Trajectory(gt.stamps_ns, np.stack([first @ oxts[f] @ z for f, z in
                                                zip(frames, spin, strict=True)]))  # fmt: skip
    speed = np.array([speed_path_m(seconds, records[:, OXTS_VF], frames[0], f) for f in frames])
    for name, traj in trajs.items():
        if name in methods:
            methods[name].update(independent_scores(traj, orient, speed))
    methods['relato']['icp_chain_path_m'] = float(_path_lengths(gt.poses)[-1])


def _row(score: Any, with_odometry: int, scans: int, counters: dict[str, float]) -> dict:
    row = {
        'scans_with_odometry': with_odometry,
        'scans': scans,
        'success': score.num_success,
        'pairs': score.num_pairs,
        'wrong': sum(r['status'] == 'failed' for r in score.per_scan),
        'ate_m': score.ate_rmse_m,
        're_median_deg': score.re_median_deg,
        'te_median_m': score.te_median_m,
        'latency_median_ms': score.latency_median_ms,
        'latency_p95_ms': score.latency_p95_ms,
        'along_mean_mm': score.along_mean_mm,
        'across_mean_mm': score.across_mean_mm,
        'along_se_mm': score.along_se_mm,
        'across_se_mm': score.across_se_mm,
        'path_ratio': score.path_ratio,
    }
    posed = sum(counters.get(k, 0) for k in ('path_tracking', 'path_global', 'path_fallback'))
    for key in PATH_COUNTERS:
        row[key] = counters.get(key)
    row['posed_by_a_path'] = posed
    # the node's own view (its last 50 scans): arrival in the node -> publication, and the
    # registrar's share of it; the end-to-end latency above adds the transport both ways
    row['node_latency_median_ms'] = counters.get('latency_median_ms')
    row['node_registration_median_ms'] = counters.get('registration_median_ms')
    return row


def format_markdown(rows: list[dict]) -> str:
    """The README table: one line per case and method."""
    from relato_lab.scoring import _fmt, _pm  # the score table's formatting, one rule for both

    head = ('| case | method | scans with odometry | success | ATE (m) | RE / TE median '
            '(deg / m) | mean signed error along / across (mm, ± SE) | path ratio | '
            'latency median / p95 (ms) | RE per scan vs GPS/IMU, median (deg) | '
            'path (m) / vs integrated speed | paths: tracking / global / fallback; '
            'cross-checks (disagreed) |')  # fmt: skip
    lines = [head, '|' + '---|' * 12]
    for row in rows:
        for name, m in row['methods'].items():
            paths = ''
            if name == 'relato' and m.get('path_tracking') is not None:
                paths = (
                    f'{m["path_tracking"]} / {m["path_global"]} / {m["path_fallback"]}; '
                    f'{m["crosscheck_runs"]} ({m["crosscheck_disagreed"]})'
                )
            wrong = f' ({m["wrong"]} wrong)' if m.get('wrong') else ''
            label = f'{row["case"]} ({row["hz"]:g} Hz' + (
                f', +{row["yaw_deg"]:g} deg/scan)' if row['yaw_deg'] else ')'
            )
            lines.append(
                f'| {label if name == "relato" else ""} | {name} | '
                f'{m["scans_with_odometry"]}/{m["scans"]} | {m["success"]}/{m["pairs"]}{wrong} | '
                f'{_fmt(m["ate_m"])} | {_fmt(m["re_median_deg"])} / {_fmt(m["te_median_m"])} | '
                f'{_pm(m["along_mean_mm"], m.get("along_se_mm"))} / '
                f'{_pm(m["across_mean_mm"], m.get("across_se_mm"))} | '
                f'{_fmt(m["path_ratio"], 4)} | '
                f'{_fmt(m["latency_median_ms"], 0)} / {_fmt(m["latency_p95_ms"], 0)} | '
                f'{_fmt(m.get("re_orient_median_deg"))} | {_path_cell(m)} | {paths} |'
            )
    if any('re_orient_median_deg' in m for row in rows for m in row['methods'].values()):
        lines += ['', RESOLUTION]
    return '\n'.join(lines)


def _path_cell(m: dict) -> str:
    """``path m / ratio to the integrated speed`` (and the ICP chain's path on relato's row)."""
    if 'path_m' not in m:
        return 'n/a'
    chain = f' (ICP chain {m["icp_chain_path_m"]:.2f})' if 'icp_chain_path_m' in m else ''
    return f'{m["path_m"]:.2f} / {m["path_vs_speed"]:.4f}{chain}'


def plot(rows: list[dict], path: Path) -> None:
    """Success, ATE and latency p95 per case and method (bars)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = ['relato', *PEERS]
    if any(DESKEWING_PEER in r['methods'] for r in rows):
        names.append(DESKEWING_PEER)
    labels = [r['case'] for r in rows]
    x = np.arange(len(rows))
    w = 0.8 / len(names)
    fig, axes = plt.subplots(3, 1, figsize=(max(8, 0.9 * len(rows)), 9), sharex=True)
    panels = (
        ('success (%)', lambda m: 100.0 * m['success'] / max(m['pairs'], 1)),
        ('ATE (m, log)', lambda m: m['ate_m']),
        ('latency p95 (ms)', lambda m: m['latency_p95_ms'] or 0.0),
    )
    for ax, (title, get) in zip(axes, panels, strict=True):
        for k, name in enumerate(names):
            vals = [get(r['methods'][name]) if name in r['methods'] else 0.0 for r in rows]
            ax.bar(x + (k - (len(names) - 1) / 2) * w, vals, w, label=name)
        ax.set_ylabel(title)
        ax.grid(True, axis='y', alpha=0.3)
    axes[1].set_yscale('log')
    axes[2].axhline(100.0, color='k', lw=0.8, ls='--')
    axes[0].legend(ncol=3, fontsize=8)
    axes[-1].set_xticks(x, labels, rotation=30, ha='right', fontsize=8)
    axes[0].set_title('odometry: the live node (recorded pace) vs KISS-ICP and GenZ-ICP',
                      fontsize=10)  # fmt: skip
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--data', type=Path, default=None, help='root of the real data '
                        '(default RELATO_DATA, else ../shared/data; raw0005\'s built scans: '
                        'RELATO_RAW0005 or DATA/kitti_raw_0005)')  # fmt: skip
    parser.add_argument('--cases', default=DEFAULT_CASES, help='dataset@every[+yaw], ... '
                        f'(datasets: {", ".join(DATASETS)}, simSS-SENSOR[-norolling], '
                        'building-SENSOR[-gaps] (hand-held); '
                        f'default {DEFAULT_CASES})')  # fmt: skip
    parser.add_argument('--out', type=Path, default=Path('odometry_benchmark'))
    parser.add_argument('--param', action='append', default=[], metavar='SECTION.FIELD:=VALUE',
                        help='node parameter (repeatable)')  # fmt: skip
    parser.add_argument('--no-progress', action='store_true')


def run(args: argparse.Namespace) -> int:
    from relato_lab.data.real import data_root

    root = Path(args.data) if args.data else data_root()
    rows = []
    for case in parse_cases(args.cases):
        if case.dataset in BUILT:
            try:
                dataset_dir(case.dataset, root)
            except DataError as err:
                print(f'benchmark-odometry: {case.name} skipped: {err}', flush=True)
                continue
        print(f'benchmark-odometry: {case.name}', flush=True)
        rows.append(run_case(case, Path(root), args.out, args.param, not args.no_progress))
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / 'odometry.json').write_text(json.dumps(rows, indent=1, default=float))
    if not rows:
        print('benchmark-odometry: no case ran')
        return 1
    table = format_markdown(rows)
    (args.out / 'odometry.md').write_text(table + '\n')
    plot(rows, args.out / 'odometry.png')
    print(table)
    return 0

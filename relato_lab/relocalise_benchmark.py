"""``relato benchmark-relocalise``: relocalisation in saved maps, relato against peers.

Maps:

* ``sim``: a simulated drive along a real KITTI trajectory (``--trajectory``, default sequence
  00's ground truth, the first ``--frames`` poses: 1.34 km with 1800, revisiting its start), the
  map built from one simulation (HDL-64E, ``--map-sensor``) at the map's keyframe spacing;
  queries from another sensor (``--query-sensor``) and another noise stream, anywhere along
  the drive (a random pose between frames, up to 1 m off the path) at a uniform random yaw;
  queries from outside the map: another scene (another seed's layout, another trajectory).
* ``building`` (``--building``): a simulated two-storey building (relato_lab/data/building.py:
  aliased corridors whose doors repeat at one period, a hall that is its own 180-degree image)
  and a long hand-held walk through it that revisits them lap after lap (``--walk-seconds``,
  900: ~1.1 km), the map from one sensor (``--building-map-sensor``, an OS0-64), queries from
  another (``--building-query-sensor``, an OS1-64) and another noise stream anywhere along the
  walk at a uniform random yaw; outside: another building (of the same design, corridors and a
  hall like these, but another door period and corridor width: two seeds can draw the same
  corridors to a few mm; queries from its floors, two door periods or more from its stairwell,
  which is the same module in every layout) and a street.
* ``real`` (``--real SEQ``): a real KITTI-format sequence with poses, its map every
  ``map.keyframe_distance``; queries: its scans at a random yaw; outside: the real scans of
  ``--outside-real`` folders (another drive).

Methods, on the same queries and maps: ``relato`` (relato_core.localisation.Relocaliser);
``fpfh_retrieved`` (FPFH + RANSAC + ICP against the map around the Scan Context's best
keyframe); ``fpfh_map`` (against the whole map, 1 m FPFH grid, the map's features computed
once, outside the timing); ``kiss_matcher`` (KISS-Matcher against the retrieved map, when it
is installed); ``sc_icp`` (Scan Context retrieval and its yaw, then GICP against the map).
The peers' own success is the shared fitness check (``verify.min_fitness``, RMSE) against the
map. Peers run on the first ``--peer-queries`` queries of each kind (they are slow).

Scored: success (claimed and RE < 2 deg, TE < 0.3 m), refused, confident-wrong (claimed and
wrong, or any claim for a query from outside), RE/TE of the successes, ms median and p95.
Writes ``OUT/relocalise.md`` (the table), ``OUT/relocalise.json`` and ``OUT/relocalise.png``.

Example:
    OMP_NUM_THREADS=1 relato benchmark-relocalise --out /tmp/reloc --queries 100 \\
        --real /work/data/kitti_raw_0005/sequences/00 \\
        --outside-real ../shared/data/kitti_odometry_00/sequences/00
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig, load_config
from relato_core.errors import DataError
from relato_core.geometry import rot_z, transform_errors
from relato_core.localisation import MapBuilder, MapData, Relocaliser, load_map, save_map

__all__ = ['configure', 'run']

_TRAJECTORY = Path(__file__).resolve().parents[1] / '../shared/data/kitti_odometry_00/poses/00.txt'
_RE_OK, _TE_OK = 2.0, 0.3
PEERS = ('fpfh_retrieved', 'fpfh_map', 'kiss_matcher', 'sc_icp')


@dataclass
class Query:
    points: np.ndarray
    truth: np.ndarray | None  # (4, 4) map <- sensor; None: from outside the map
    label: str = ''


@dataclass
class Outcome:
    method: str
    scenario: str
    inside: bool
    claimed: bool
    re: float
    te: float
    ms: float

    @property
    def right(self) -> bool:
        return self.inside and self.claimed and self.re < _RE_OK and self.te < _TE_OK

    @property
    def wrong(self) -> bool:
        return self.claimed and not self.right


@dataclass
class Scenario:
    name: str
    data: MapData
    inside: list[Query]
    outside: list[Query]
    notes: dict[str, Any] = field(default_factory=dict)


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the benchmark's arguments."""
    parser.add_argument('--out', type=Path, required=True, help='folder for table, JSON, PNG')
    parser.add_argument('--config', type=Path, help='YAML config (sections as config.py)')
    parser.add_argument('--trajectory', type=Path, default=_TRAJECTORY, help='KITTI pose file')
    parser.add_argument('--frames', type=int, default=1800, help='poses of it used (10 Hz)')
    parser.add_argument('--map-sensor', default='hdl64', help='the simulated map sensor')
    parser.add_argument('--query-sensor', default='os1-64', help='the simulated query sensor')
    parser.add_argument('--queries', type=int, default=100, help='in-map queries per map')
    parser.add_argument('--outside', type=int, default=20, help='out-of-map queries per map')
    parser.add_argument('--real', type=Path, help='a real KITTI-format sequence with poses')
    parser.add_argument('--outside-real', type=Path, nargs='*', default=[],
                        help='real sequences from elsewhere (velodyne/ folders)')  # fmt: skip
    parser.add_argument('--no-sim', action='store_true', help='skip the simulated drive')
    parser.add_argument('--building', action='store_true', help='also the simulated building')
    parser.add_argument('--walk-seconds', type=float, default=900.0, help='building walk (s)')
    parser.add_argument('--building-map-sensor', default='os0-64', help='building map sensor')
    parser.add_argument('--building-query-sensor', default='os1-64', help='its query sensor')
    parser.add_argument('--peers', default=','.join(PEERS), help='comma list (or none)')
    parser.add_argument('--peer-queries', type=int, default=20, help='queries per kind for peers')
    parser.add_argument('--peer-limit', action='append', default=[], metavar='PEER=N',
                        help='fewer queries per kind for one (slow) peer')  # fmt: skip
    parser.add_argument('--map-cache', type=Path, help='keep built maps here (reused)')
    parser.add_argument('--seed', type=int, default=0, help='scene and query seed')


def run(args: argparse.Namespace) -> int:
    """Builds the maps, runs every method on every query, writes the table and the figure."""
    config = load_config(args.config)
    peers = [p for p in args.peers.split(',') if p and p != 'none']
    unknown = set(peers) - set(PEERS)
    if unknown:
        raise DataError(f'--peers: unknown {sorted(unknown)} (of {PEERS})')
    limits = _peer_limits(args.peer_limit, peers, args.peer_queries)
    args.out.mkdir(parents=True, exist_ok=True)
    scenarios: list[Scenario] = []
    outcomes: list[Outcome] = []
    for sc in _scenarios(args, config):
        scenarios.append(sc)
        head = f'[{sc.name}] {len(sc.data)} keyframes over {sc.data.path_length():.0f} m'
        print(f'{head}, {len(sc.inside)} in-map, {len(sc.outside)} outside queries', flush=True)
        outcomes += _run_scenario(sc, config, peers, limits)
        _write(args.out, outcomes, scenarios)  # after each map: a crash loses no table
    table = _write(args.out, outcomes, scenarios)
    print(table)
    print(f'wrote {args.out / "relocalise.md"}, .json, .png')
    return 0


def _peer_limits(specs: list[str], peers: list[str], default: int) -> dict[str, int]:
    limits = dict.fromkeys(peers, default)
    for spec in specs:
        name, _, n = spec.partition('=')
        if name not in limits or not n.isdigit():
            raise DataError(f'--peer-limit: expected PEER=N with PEER of {peers}, got {spec!r}')
        limits[name] = int(n)
    return limits


def _write(out: Path, outcomes: list[Outcome], scenarios: list[Scenario]) -> str:
    table = _table(outcomes, scenarios)
    (out / 'relocalise.md').write_text(table)
    rows = [o.__dict__ | {'right': o.right, 'wrong': o.wrong} for o in outcomes]
    notes = {sc.name: sc.notes for sc in scenarios}
    (out / 'relocalise.json').write_text(json.dumps({'notes': notes, 'rows': rows}))
    _figure(out / 'relocalise.png', outcomes, scenarios)
    return table


# -- scenarios ---------------------------------------------------------------------------------


def _scenarios(args: argparse.Namespace, config: RelatoConfig) -> Iterator[Scenario]:
    if not args.no_sim:
        yield _sim_scenario(args, config)
    if args.building:
        yield _building_scenario(args, config)
    if args.real is not None:
        yield _real_scenario(args, config)


def _cached(cache: Path | None, name: str, build: Callable[[], MapData]) -> MapData:
    if cache is not None and (cache / f'{name}.npz').is_file():
        return load_map(cache / f'{name}.npz')
    data = build()
    if cache is not None:
        save_map(cache / f'{name}.npz', data)
    return data


def _sim_scenario(args: argparse.Namespace, config: RelatoConfig) -> Scenario:
    from relato_lab.data.synth import SceneSimulator, sensor_model

    tic = time.perf_counter()
    sim = SceneSimulator(args.seed, str(args.trajectory), args.frames, 10.0,
                         sensor=sensor_model(args.map_sensor))  # fmt: skip

    def build() -> MapData:
        builder = MapBuilder(config, source=f'sim {args.trajectory.name} seed {args.seed}')
        for k in range(len(sim)):
            if builder.wants(sim.poses[k]):
                builder.add(sim.scan(k), sim.poses[k], k)
            else:
                builder.add(np.zeros((0, 3), np.float32), sim.poses[k], k)
        return builder.finish()

    name = f'sim_{args.trajectory.stem}_{args.frames}_{args.seed}_{args.map_sensor}'
    data = _cached(args.map_cache, name, build)
    built = time.perf_counter() - tic
    rng = np.random.default_rng(args.seed + 1)
    sim.sensor = sensor_model(args.query_sensor)
    inside = []
    for i in range(args.queries):
        k = rng.uniform(0, len(sim) - 1)
        pose = sim.poses_at(np.array([k / 10.0]))[0] @ rot_z(rng.uniform(-np.pi, np.pi))
        pose[:2, 3] += rng.uniform(-1.0, 1.0, 2)
        inside.append(Query(sim.scan_at(pose, key=(args.seed + 1000, i)), pose, f'{k:.0f}'))
    other = SceneSimulator(args.seed + 1, 'drive', 600, 10.0, sensor=sim.sensor)
    outside = []
    for i in range(args.outside):
        pose = other.poses[int(rng.integers(0, len(other)))] @ rot_z(rng.uniform(-np.pi, np.pi))
        outside.append(Query(other.scan_at(pose, key=(args.seed + 2000, i)), None, 'other'))
    notes = {'map_sensor': args.map_sensor, 'query_sensor': args.query_sensor,
             'frames': args.frames, 'build_s': round(built, 1)}  # fmt: skip
    return Scenario(f'sim {args.trajectory.stem} {data.path_length():.0f} m', data, inside,
                    outside, notes)  # fmt: skip


def _building_scenario(args: argparse.Namespace, config: RelatoConfig) -> Scenario:
    from relato_lab.data.synth import SceneSimulator, sensor_model

    hz = 1.0
    frames = int(args.walk_seconds * hz) + 1
    sim = SceneSimulator(args.seed, 'walk', frames, hz, scene='building',
                         sensor=sensor_model(args.building_map_sensor))  # fmt: skip

    def build() -> MapData:
        builder = MapBuilder(config, source=f'sim building seed {args.seed} walk {frames} s')
        for k in range(len(sim)):
            scan = sim.scan(k) if builder.wants(sim.poses[k]) else np.zeros((0, 3), np.float32)
            builder.add(scan, sim.poses[k], k)
        return builder.finish()

    name = f'building_{args.seed}_{frames}_{args.building_map_sensor}'
    data = _cached(args.map_cache, name, build)
    rng = np.random.default_rng(args.seed + 5)
    sim.sensor = sensor_model(args.building_query_sensor)
    inside = []
    for i in range(args.queries):
        t = rng.uniform(0, (len(sim) - 1) / hz)
        pose = sim.poses_at(np.array([t]))[0] @ rot_z(rng.uniform(-np.pi, np.pi))
        inside.append(Query(sim.scan_at(pose, key=(args.seed + 3000, i)), pose, f'{t:.0f} s'))
    other_seed = _other_building(sim.scene.layout)
    other = SceneSimulator(other_seed, 'walk', 300, hz, scene='building', sensor=sim.sensor)
    street = SceneSimulator(args.seed + 2, 'drive', 300, 10.0, sensor=sim.sensor)
    # the stairwell is one module in every layout (relato_lab/data/building.py): a scan taken
    # in or at the other building's is the same place as this map's, not one from elsewhere
    floors = [
        k for k in range(len(other)) if _away_from_stairs(other.poses[k], other.scene.layout)
    ]
    outside = []
    for i in range(args.outside):
        where = other if i % 2 == 0 else street
        frames = floors if where is other else range(len(street))
        pose = where.poses[int(rng.choice(frames))] @ rot_z(rng.uniform(-np.pi, np.pi))
        label = 'other building' if where is other else 'street'
        outside.append(Query(where.scan_at(pose, key=(args.seed + 4000, i)), None, label))
    notes = {'map_sensor': args.building_map_sensor, 'walk_s': args.walk_seconds,
             'query_sensor': args.building_query_sensor, 'other_seed': other_seed}  # fmt: skip
    return Scenario(f'building {data.path_length():.0f} m', data, inside, outside, notes)


def _other_building(layout: Any) -> int:
    """The first seed after the map's whose building differs from it: another door period and
    a corridor at least 0.2 m wider or narrower (two seeds may draw the same corridors to a few
    mm: a scan there is the same place, not one from elsewhere)."""
    from relato_lab.data.building import BuildingLayout

    seed = layout.seed + 1
    while True:
        other = BuildingLayout.random(seed)
        if other.period != layout.period and abs(other.width - layout.width) >= 0.2:
            return seed
        seed += 1


def _away_from_stairs(pose: np.ndarray, layout: Any, tolerance: float = 0.4) -> bool:
    """Whether a hand-held pose is over one of the two floors (not on the stairs between them)
    and two door periods or more from the stairwell (whose opening it would look through)."""
    from relato_lab.data.building import HAND_HEIGHT

    z = float(pose[2, 3]) - HAND_HEIGHT
    on_floor = min(abs(z), abs(z - layout.floor_height)) <= tolerance
    return on_floor and float(pose[0, 3]) < layout.xs - 2.0 * layout.period


def _real_scenario(args: argparse.Namespace, config: RelatoConfig) -> Scenario:
    from relato_lab.data.kitti import KittiSequence
    from relato_lab.map_cli import build_map, kitti_scans

    seq = KittiSequence(args.real)
    name = f'real_{seq.path.parent.parent.name}_{seq.name}'
    data = _cached(args.map_cache, name, lambda: build_map(kitti_scans(args.real), config))
    rng = np.random.default_rng(args.seed + 3)
    keyframes = set(int(f) for f in data.kf_frames)
    frames = [f for f in seq.frames if f not in keyframes and f < len(seq.poses_cam)]
    chosen = rng.choice(frames, min(args.queries, len(frames)), replace=False)
    inside = []
    for f in sorted(int(v) for v in chosen):
        yaw = rot_z(rng.uniform(-np.pi, np.pi))
        inside.append(Query(_turned(seq.scan(f), yaw), seq.pose_velo(f) @ np.linalg.inv(yaw)))
    outside = []
    for folder in args.outside_real:
        other = KittiSequence(folder)
        for f in other.frames[: args.outside]:
            outside.append(Query(_turned(other.scan(f), rot_z(rng.uniform(-np.pi, np.pi))), None))
    return Scenario(f'real {seq.path.name} {data.path_length():.0f} m', data, inside, outside)


def _turned(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    out = np.array(points, copy=True)
    out[:, :3] = out[:, :3] @ T[:3, :3].T.astype(out.dtype)
    return out


# -- methods -----------------------------------------------------------------------------------


def _run_scenario(
    sc: Scenario, config: RelatoConfig, peers: list[str], limits: dict[str, int]
) -> list[Outcome]:
    from relato_lab.relocalise_peers import make_peer

    reloc = Relocaliser(sc.data, config)
    tic = time.perf_counter()
    reloc.warm_up(keyframes=True)
    sc.notes['relato_load_s'] = round(time.perf_counter() - tic, 1)
    sc.notes['retrieval'] = _recall(reloc, sc)
    print(f'  Scan Context retrieval: {sc.notes["retrieval"]}', flush=True)
    methods: list[tuple[str, Callable[[np.ndarray], tuple[np.ndarray, bool]], int]] = [
        ('relato', lambda p: _relato(reloc, p), 10**9)
    ]
    for name in peers:
        peer = make_peer(name, sc.data, reloc)
        if peer is None:
            print(f'  {name}: not available, skipped')
            continue
        methods.append((name, peer, limits[name]))
    out = []
    for method, call, limit in methods:
        for inside, queries in ((True, sc.inside), (False, sc.outside)):
            for q in queries[:limit]:
                tic = time.perf_counter()
                T, claimed = call(q.points)
                ms = (time.perf_counter() - tic) * 1e3
                re, te = transform_errors(T, q.truth) if q.truth is not None else (np.nan,) * 2
                out.append(Outcome(method, sc.name, inside, claimed, float(re), float(te), ms))
        mine = [o for o in out if o.method == method]
        print(f'  {method}: {sum(o.right for o in mine)} right, {sum(o.wrong for o in mine)} '
              f'wrong of {len(mine)}, median {np.median([o.ms for o in mine]):.0f} ms',
              flush=True)  # fmt: skip
    return out


def _recall(reloc: Relocaliser, sc: Scenario, near: float = 8.0) -> dict[str, float]:
    """The share of in-map queries with a keyframe within ``near`` m of the truth among the
    first 1, the first ``map.candidates`` and all ``map.retrieval_keys`` retrieved."""
    hits = {1: 0, reloc.config.map.candidates: 0, 'any': 0}
    xyz = sc.data.kf_poses[:, :3, 3]
    for q in sc.inside:
        order = [kf for kf, _ in reloc.retrieve(q.points)]
        close = np.linalg.norm(xyz[order] - q.truth[:3, 3], axis=1) <= near
        for n in hits:
            hits[n] += bool(close.any() if n == 'any' else close[:n].any())
    n = max(len(sc.inside), 1)
    return {f'recall@{k}': round(v / n, 3) for k, v in hits.items()}


def _relato(reloc: Relocaliser, points: np.ndarray) -> tuple[np.ndarray, bool]:
    res = reloc.relocalise(points)
    return res.transform, res.success


# -- report ------------------------------------------------------------------------------------


def _stats(rows: list[Outcome]) -> dict[str, Any]:
    inside = [o for o in rows if o.inside]
    outside = [o for o in rows if not o.inside]
    right = [o for o in inside if o.right]

    def pct(items: list[Outcome], q: float) -> float:
        return float(np.percentile([o.ms for o in items], q)) if items else float('nan')

    return {
        'n_in': len(inside),
        'right': len(right),
        'refused_in': sum(not o.claimed for o in inside),
        'wrong_in': sum(o.wrong for o in inside),
        'n_out': len(outside),
        'refused_out': sum(not o.claimed for o in outside),
        're': float(np.median([o.re for o in right])) if right else float('nan'),
        'te': float(np.median([o.te for o in right])) if right else float('nan'),
        'ms50': pct(rows, 50),
        'ms50_in': pct(inside, 50),
        'ms50_out': pct(outside, 50),
        'ms95_in': pct(inside, 95),
        'ms95_out': pct(outside, 95),
    }


def _table(outcomes: list[Outcome], scenarios: list[Scenario]) -> str:
    lines = [
        '| map | method | in-map right | refused | confident-wrong (in / out) | outside refused | '
        'RE / TE median | ms median (in / out) | ms p95 (in / out) | median vs relato |',
        '|---|---|---|---|---|---|---|---|---|---|',
    ]
    for sc in scenarios:
        methods = dict.fromkeys(o.method for o in outcomes if o.scenario == sc.name)
        base = None
        for method in methods:
            s = _stats([o for o in outcomes if o.scenario == sc.name and o.method == method])
            wrong_out = s['n_out'] - s['refused_out']
            base = base or s['ms50']
            lines.append(
                f'| {sc.name} | {method} | {s["right"]}/{s["n_in"]} | {s["refused_in"]} | '
                f'{s["wrong_in"]} / {wrong_out} | {s["refused_out"]}/{s["n_out"]} | '
                f'{s["re"]:.2f} deg / {s["te"]:.3f} m | '
                f'{s["ms50_in"]:.0f} / {s["ms50_out"]:.0f} | '
                f'{s["ms95_in"]:.0f} / {s["ms95_out"]:.0f} | {s["ms50"] / base:.1f}x |'
            )
    return '\n'.join(lines) + '\n'


def _figure(path: Path, outcomes: list[Outcome], scenarios: list[Scenario]) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(scenarios), 2, figsize=(13, 3.6 * len(scenarios)), squeeze=False)
    for row, sc in zip(axes, scenarios, strict=True):
        methods = list(dict.fromkeys(o.method for o in outcomes if o.scenario == sc.name))
        stats = [_stats([o for o in outcomes if o.scenario == sc.name and o.method == m])
                 for m in methods]  # fmt: skip
        y = np.arange(len(methods))
        right, wrong = _share(stats, 'right', 'n_in'), _share(stats, 'wrong_in', 'n_in')
        row[0].barh(y, right, color='tab:green', label='in-map right')
        row[0].barh(y, wrong, left=right, color='tab:red', label='in-map confident-wrong')
        row[0].barh(y, 1 - right - wrong, left=right + wrong, color='0.8', label='refused')
        out_wrong = 1 - _share(stats, 'refused_out', 'n_out')
        row[0].scatter(out_wrong, y, marker='x', c='k', zorder=3, label='outside: claimed')
        row[0].set_yticks(y, methods)
        row[0].set_xlim(0, 1)
        row[0].set_title(f'{sc.name}: outcomes (share of queries)')
        row[0].legend(fontsize=7, loc='lower right')
        data = [[o.ms for o in outcomes if o.scenario == sc.name and o.method == m]
                for m in methods]  # fmt: skip
        row[1].boxplot(data, vert=False, tick_labels=methods, showfliers=True)
        row[1].set_xscale('log')
        row[1].set_xlabel('ms per query')
        row[1].set_title('latency')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _share(stats: list[dict[str, Any]], key: str, total: str) -> np.ndarray:
    return np.array([s[key] / max(s[total], 1) for s in stats])

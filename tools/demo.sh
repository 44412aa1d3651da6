#!/usr/bin/env bash
# The README's first command (`make demo`, after tools/setup.sh): LiDAR odometry on a drive,
# end to end, the way a ROS 2 user would run it.
#
#   1. a KITTI-format sequence: simulated (default) or a real one (SEQ=/path/to/sequences/NN)
#   2. converted to a ROS 2 bag (PointCloud2 scans, ground truth, static TF)
#   3. replayed over DDS into the live registration_node from the colcon install
#   4. what the node published is recorded and scored against the ground truth
#      (KISS-ICP runs on the same scans for comparison)
#
# Settings (environment variables):
#   SEQ=DIR      a real KITTI sequence folder instead of the simulator
#                (e.g. SEQ=../shared/data/kitti_odometry_00/sequences/00)
#   STEP=N       keep every N-th scan (a lower frame rate: 10 Hz / N for KITTI)   [1]
#   YAW=DEG      add DEG of yaw per scan, as if the sensor spun                   [0]
#   FRAMES=N HZ=H SEED=S TRAJ=KIND   the simulated drive                  [36, 2, 4, drive]
#                                    (drive, turns, straight, spin: steered smoothly, as a
#                                    vehicle; drive-step, turns-step: the yaw rate jumps, a
#                                    stress case for deskewing and prediction)
#   SCENE=street|building SENSOR=S   building: a hand-held walk through a building (corridors
#                                    that repeat, a symmetric hall, stairs) [street, hdl64;
#                                    building: os0-32]
#   START=I END=J                    frame range of the sequence            [all]
#   GT=poses|reference               ground truth: KITTI's poses.txt or the dense-ICP pairs of
#                                    reference_pairs_icp.txt [reference where it covers the
#                                    frames, else poses]
#   PARAMS="k:=v k2:=v2"             node parameters (e.g. pipeline.coarse:=fpfh)
#   RATE=fast|recorded               replay pace                            [fast]
#   STORAGE=sqlite3|mcap             recorded bag (mcap: with the clouds, for Foxglove) [sqlite3]
#   KISS=0                           skip the KISS-ICP comparison
#   OUT=DIR                          where everything goes                  [out/demo]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
say() { printf '\n\033[1m[demo] %s\033[0m\n' "$*"; }
note() { printf '[demo]   %s\n' "$*"; }

if [ ! -x .venv/bin/python ] || [ ! -x install/relato_ros/lib/relato_ros/registration_node ]; then
  echo '[demo] the environment is not set up yet: run tools/setup.sh (or make demo) first'
  exit 1
fi
# shellcheck disable=SC1091
source tools/env.sh
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
# a private DDS domain, held for the demo (tools/domains.sh), so that other ROS 2 runs on this
# machine (a test suite, a second demo) do not interfere
# shellcheck disable=SC1091
source tools/domains.sh
if [ -z "${ROS_DOMAIN_ID:-}" ]; then reserve_domains 1; fi

OUT="${OUT:-$ROOT/out/demo}"
STEP="${STEP:-1}"
YAW="${YAW:-0}"
RATE="${RATE:-fast}"
BAG="$OUT/bag"
RUN="$OUT/replay"
t0=$(date +%s)
mkdir -p "$OUT"
rm -rf "$BAG" "$RUN"

SIMULATED=0
if [ -z "${SEQ:-}" ]; then
  SIMULATED=1
  FRAMES="${FRAMES:-36}" HZ="${HZ:-2}" SEED="${SEED:-4}" SCENE="${SCENE:-street}"
  rm -rf "$OUT/sim"
  if [ "$SCENE" = building ]; then
    SENSOR="${SENSOR:-os0-32}"
    say "1/4  Simulating a hand-held walk: $FRAMES scans of a $SENSOR at $HZ Hz (seed $SEED)"
    note 'a procedural building (corridors whose doors repeat, a hall symmetric under a half'
    note 'turn, stairs, glass), walked through at 1-1.5 m/s with yaw swings up to 90 deg/s,'
    note 'written in the KITTI odometry layout (velodyne/*.bin, poses.txt, calib.txt, times.txt)'
    relato synth "$OUT/sim" --scene building --sensor "$SENSOR" --frames "$FRAMES" --hz "$HZ" \
      --seed "$SEED" --quiet
  else
    TRAJ="${TRAJ:-drive}" SENSOR="${SENSOR:-hdl64}"
    say "1/4  Simulating a drive: $FRAMES scans of a $SENSOR at $HZ Hz ($TRAJ, seed $SEED)"
    note 'a procedural street scene, ray-cast like the KITTI car'"'"'s sensor (steered as a'
    note 'vehicle: continuous curvature), written in the KITTI odometry layout'
    note '(velodyne/*.bin, poses.txt, calib.txt, times.txt)'
    relato synth "$OUT/sim" --sensor "$SENSOR" --frames "$FRAMES" --hz "$HZ" --trajectory "$TRAJ" \
      --seed "$SEED" --quiet
  fi
  SEQ="$OUT/sim/sequences/00"
else
  say "1/4  Using the KITTI sequence $SEQ"
  [ -d "$SEQ/velodyne" ] || { echo "[demo] $SEQ has no velodyne/ folder (not a KITTI sequence)"; exit 1; }
fi

say "2/4  Converting it to a ROS 2 bag: $BAG"
note "every $STEP scan(s), $YAW deg of extra yaw per scan; clouds on /points, ground truth on"
note '/ground_truth, mounting on /tf_static (no ROS tools needed: rosbags)'
range_args=()
[ -n "${START:-}" ] && range_args+=(--start "$START")
[ -n "${END:-}" ] && range_args+=(--end "$END")
k2b=(relato kitti2bag "$SEQ" "$BAG" --every "$STEP" --yaw-per-scan "$YAW" "${range_args[@]}" --no-progress)
if [ -n "${GT:-}" ]; then
  "${k2b[@]}" --ground-truth "$GT"
elif [ "$SIMULATED" = 0 ] && "${k2b[@]}" --ground-truth reference > "$OUT/kitti2bag.txt" 2>&1; then
  cat "$OUT/kitti2bag.txt"
  note 'ground truth: the dense-ICP reference pairs next to the sequence (accurate to a few cm;'
  note "KITTI's own poses of sequence 00, frames 0-13, are off by ~0.15 m per frame). GT=poses"
  note 'uses poses.txt instead.'
else
  rm -rf "$BAG"
  "${k2b[@]}" --ground-truth poses
fi

param_args=()
for p in ${PARAMS:-}; do param_args+=(--param "$p"); done
if ! ls relato_core/weights/relato_*.pt >/dev/null 2>&1 && [[ "${PARAMS:-}" != *pipeline.coarse* ]]; then
  note 'no trained network weights in relato_core/weights yet: the node uses its classical'
  note 'global stage instead (pipeline.coarse:=fpfh); results are labelled accordingly'
  param_args+=(--param pipeline.coarse:=fpfh)
fi
kiss_args=(--compare-kiss)
[ "${KISS:-1}" = 0 ] && kiss_args=()

say "3/4  Replaying the bag through the live node (install/relato_ros/lib/relato_ros/registration_node)"
note "ROS_DOMAIN_ID=$ROS_DOMAIN_ID, rate=$RATE: each scan is published over DDS to 'points';"
note "the node's odom, /tf, relative_transform and /diagnostics are recorded into $RUN/bag"
note '(STORAGE=mcap: an MCAP with the clouds too, which Foxglove opens as is)'
say '4/4  Scoring against the ground truth (RE/TE per scan, success rate, ATE, KITTI metrics)'
note 'a pair is a success at RE < 5 deg and TE < 0.6 m; the table also counts (and numbers) the'
note 'pairs off by more than 1 deg'
relato replay "$BAG" --out "$RUN" --rate "$RATE" --storage "${STORAGE:-sqlite3}" \
  "${param_args[@]}" "${kiss_args[@]}" --no-progress

say "Done in $(( $(date +%s) - t0 )) s. Files:"
note "scores (JSON)          $RUN/score.json"
note "top view (PNG)         $RUN/trajectory.png"
note "map (PNG, top view)    $RUN/map.png    (the registered scans, coloured by height)"
note "map (PLY)              $RUN/map.ply    (open3d, CloudCompare, MeshLab)"
note "recorded bag           $RUN/bag    (re-score with: relato score $RUN/bag)"
note "node log               $RUN/node.log"
note 'Try a real KITTI sequence at 2 Hz with a spinning sensor (any KITTI-format folder;'
note '  RELATO_DATA, default ../shared/data, is where the shared scans live):'
note '  SEQ=${RELATO_DATA:-../shared/data}/kitti_odometry_00/sequences/00 STEP=5 YAW=90 make demo'

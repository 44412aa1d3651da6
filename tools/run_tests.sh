#!/usr/bin/env bash
# Runs the test suite inside the project's environment (after tools/setup.sh).
set -eo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
# shellcheck disable=SC1091
source tools/env.sh
# A private DDS domain per run, so parallel runs and other ROS systems do not interfere.
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 101 ))}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
t0=$(date +%s)
# Paths among the arguments run those tests only; otherwise the whole suite.
targets=(test)
for a in "$@"; do case "$a" in test/*|./test/*) targets=(); break;; esac; done
python -m pytest "${targets[@]}" -q -rs "$@"
echo "[tests] finished in $(( $(date +%s) - t0 )) s"

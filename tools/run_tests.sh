#!/usr/bin/env bash
# Runs the test suite inside the project's environment (after tools/setup.sh).
#
#   tools/run_tests.sh [PYTEST ARGS]      the suite (what `make test` and CI run); paths among
#                                         the arguments run those tests only
#   tools/run_tests.sh --random [SEED]    the suite in a random order (pytest-randomly; the
#                                         seed is printed: `--random SEED` repeats an order)
#   tools/run_tests.sh --cpu-matrix [--full] [PYTEST ARGS]
#                                         the numerics-sensitive tests (or, with --full, the
#                                         whole suite) under every torch kernel set this CPU
#                                         has (ATEN_CPU_CAPABILITY=default, avx2, avx512) x 1
#                                         and 2 torch threads (each test begins on them:
#                                         RELATO_TEST_THREADS); prints a table with the threads
#                                         the tests began on, fails if any leg did
#   tools/run_tests.sh --jobs N [...]     N pytest-xdist workers, each its own ROS domain
#                                         (default: one per core, at most 2; RELATO_TEST_JOBS
#                                         sets it too; --jobs 1: one process, as before)
set -eo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
# shellcheck disable=SC1091
source tools/env.sh
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"

# The tests whose outcome rests on float arithmetic (torch kernels, summation orders).
NUMERICS=(
  test/core/test_geometry_procrustes.py test/core/test_geometry_metrics.py
  test/core/test_geometry_sampling.py test/core/test_geometry_transforms.py
  test/core/test_geometry_neighbours.py test/core/test_model.py test/core/test_refine_local.py
  test/core/test_train_ddp.py test/core/test_runtime.py test/core/test_pipeline.py
  test/core/test_scoring.py test/core/test_odometry.py test/core/test_tracking.py
  test/core/test_tracking_odometry.py test/core/test_covariance_calibration.py
)

cores=$(nproc 2>/dev/null || echo 1)
mode=suite full=0 jobs="${RELATO_TEST_JOBS:-$(( cores < 2 ? 1 : 2 ))}" order=(-p no:randomly)
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu-matrix) mode=matrix ;;
    --full) full=1 ;;
    --random)
      seed=$(( RANDOM * 32768 + RANDOM ))
      if [[ "${2:-}" =~ ^[0-9]+$ ]]; then seed="$2"; shift; fi
      echo "[tests] random order: --random $seed repeats it"
      order=(-p randomly "--randomly-seed=$seed") ;;
    --jobs) jobs="$2"; shift ;;
    *) args+=("$1") ;;
  esac
  shift
done
par=()
[ "$jobs" -gt 1 ] && par=(-n "$jobs" --dist loadfile)

# Private DDS domains (tools/domains.sh): this run uses ROS_DOMAIN_ID, under xdist the next $jobs
# ids, and as many spares after them (test/conftest.py: SPARE_DOMAIN), each held with a lock for
# the whole run.
# shellcheck disable=SC1091
source tools/domains.sh
if [ -z "${ROS_DOMAIN_ID:-}" ]; then reserve_domains $(( 2 * (jobs + 1) )); fi
echo "[tests] ROS_DOMAIN_ID $ROS_DOMAIN_ID (+$(( 2 * jobs + 1 )) for the workers and their spares)"

targets=(test)
for a in "${args[@]}"; do case "$a" in test/*|./test/*) targets=(); break;; esac; done

t0=$(date +%s)
if [ "$mode" = suite ]; then
  python -m pytest "${targets[@]}" -q -rs "${order[@]}" "${par[@]}" "${args[@]}"
  echo "[tests] finished in $(( $(date +%s) - t0 )) s"
  exit 0
fi

# --cpu-matrix
caps=(default avx2)
grep -q avx512f /proc/cpuinfo 2>/dev/null && caps+=(avx512)
grep -q avx2 /proc/cpuinfo 2>/dev/null || caps=(default)
files=("${NUMERICS[@]}")
[ "$full" = 1 ] && files=(test)
[ ${#targets[@]} -eq 0 ] && files=()
declare -a rows
status=0
for cap in "${caps[@]}"; do
  for threads in 1 2; do
    ts=$(date +%s)
    log="$ROOT/log/cpu-matrix-$cap-$threads.txt"
    mkdir -p log
    set +e
    # RELATO_TEST_THREADS: every test begins on $threads torch threads (test/conftest.py),
    # whatever a module fixture (an estimator's model.threads) set; the log's [threads] line
    # counts the tests by the threads they began on
    ATEN_CPU_CAPABILITY=$cap OMP_NUM_THREADS=$threads RELATO_TEST_THREADS=$threads \
      python -m pytest "${files[@]}" -q -p no:randomly "${par[@]}" "${args[@]}" >"$log" 2>&1
    rc=$?
    set -e
    [ $rc -ne 0 ] && status=1
    summary=$(grep -E '^[0-9]+ (passed|failed)|^=+ .*(passed|failed|error)' "$log" | tail -1 | tr -d '=')
    began=$(grep -m1 '^\[threads\]' "$log" | sed 's/.*began[^:]*: //')
    rows+=("$(printf '%-8s %-7s %-6s %s (%d s); tests began on: %s' "$cap" "$threads" "$([ $rc -eq 0 ] && echo ok || echo FAIL)" "$summary" $(( $(date +%s) - ts )) "${began:-?}")")
    echo "[cpu-matrix] $cap, $threads thread(s): rc $rc  ($log)"
  done
done
echo
echo "[cpu-matrix] CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'); torch picks by default: $(python -c 'import torch; print(torch.backends.cpu.get_cpu_capability())')"
printf '%-8s %-7s %-6s %s\n' kernels threads result pytest
printf '%s\n' "${rows[@]}"
echo "[tests] cpu matrix finished in $(( $(date +%s) - t0 )) s"
exit $status

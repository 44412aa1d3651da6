#!/usr/bin/env bash
# One idempotent set-up step for relato: venv, pinned dependencies, CMake path patch,
# colcon build of relato_interfaces + relato_ros (+ tf2_msgs where the system has none) into
# install/. Re-running when nothing changed takes a few seconds. Usage: tools/setup.sh
# (or: make setup)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
PY_BIN="${PYTHON:-python3.11}"
say() { printf '[setup] %s\n' "$*"; }
hash_of() { local f; for f in "$@"; do [ -f "$f" ] && cat "$f"; done | sha256sum | cut -d' ' -f1; }
t0=$(date +%s)

# 1. Debian's libusb-1.0-0 (open3d needs libusb-1.0.so.0).
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say 'installing Debian package libusb-1.0-0 (open3d needs it)'
    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 \
      || (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q libusb-1.0-0 >/dev/null))
  else
    say 'ERROR: libusb-1.0.so.0 is missing and this user cannot install it.'
    say '       Ask an administrator to run: sudo apt-get install -y libusb-1.0-0'
    exit 1
  fi
fi

# 2. The virtual environment on Python 3.11.
if [ ! -x "$VENV/bin/python" ]; then
  command -v "$PY_BIN" >/dev/null || { say "ERROR: $PY_BIN not found (Python 3.11 is required)"; exit 1; }
  say "creating $VENV with $($PY_BIN --version)"
  "$PY_BIN" -m venv "$VENV"
fi
PY="$VENV/bin/python"

# 3. Pinned dependencies (torch==2.13.0 takes the CPU wheel on disk). requirements.lock holds
#    every distribution's exact version, requirements.txt resolved once (`uv pip compile`;
#    `tools/setup.sh --relock` redoes it). uv installs the lock in ~30 s where pip took ~150 s
#    (most of it resolving the unpinned ROS wheels); pip is the fallback when uv is unavailable.
find_links=()
for d in /opt/wheels; do [ -d "$d" ] && find_links+=(--find-links "$d"); done
uv_args=("${find_links[@]}" --index-strategy unsafe-best-match)
# pip's configured extra indexes (local mirrors) apply to uv too; uv does not read pip.conf.
for u in $("$PY" -m pip config get global.extra-index-url 2>/dev/null || true); do
  uv_args+=(--extra-index-url "$u")
done
have_uv() {
  [ -x "$VENV/bin/uv" ] || "$PY" -m pip install -q --disable-pip-version-check 'uv==0.13.15' \
    >/dev/null 2>&1
}
if [ "${1:-}" = --relock ]; then
  have_uv || { say 'ERROR: --relock needs uv (pip install uv)'; exit 1; }
  say 'resolving requirements.txt into requirements.lock'
  { sed -n 1,2p requirements.lock; "$VENV/bin/uv" pip compile -q requirements.txt --python "$PY" \
      "${uv_args[@]}" --no-header --no-annotate; } > requirements.lock.new
  mv requirements.lock.new requirements.lock
fi
req_hash=$(hash_of requirements.txt requirements.lock)
if [ "$(cat "$VENV/.relato-req" 2>/dev/null)" != "$req_hash" ]; then
  ts=$(date +%s)
  if have_uv; then
    say 'installing the locked dependencies with uv'
    "$VENV/bin/uv" pip install -q --python "$PY" "${uv_args[@]}" -r requirements.lock
  else
    say 'installing the locked dependencies with pip (uv unavailable: a few minutes)'
    "$PY" -m pip install -q --disable-pip-version-check "${find_links[@]}" -r requirements.lock
  fi
  say "dependencies installed in $(( $(date +%s) - ts )) s"
  echo "$req_hash" > "$VENV/.relato-req"
  rm -f "$VENV/.relato-patched" "$VENV/.relato-build"
fi

# 4. The wheels' CMake exports name the wheel builder's Python: point them at ours.
if [ ! -f "$VENV/.relato-patched" ]; then
  PYINC=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
  NPINC=$("$PY" -c 'import numpy; print(numpy.get_include())')
  { grep -rl /opt/python/cp311-cp311 "$VENV/share" --include='*.cmake' 2>/dev/null || true; } | xargs -r sed -i \
    -e "s#/opt/python/cp311-cp311/include/python3.11#$PYINC#g" \
    -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$NPINC#g"
  touch "$VENV/.relato-patched"
fi

# 5. The `relato` CLI in the venv (editable, so the source tree is what runs).
if [ "$(cat "$VENV/.relato-editable" 2>/dev/null)" != "$(hash_of setup.py setup.cfg)" ]; then
  "$PY" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
  hash_of setup.py setup.cfg > "$VENV/.relato-editable"
fi

# 6. tf2_msgs (TFMessage for /tf, /tf_static): the system's where there is one (a full ROS 2
#    install), else third_party/tf2_msgs, built with the rest (the PyPI wheels have none).
#    Our own install/ does not count: PYTHONPATH is taken without it.
own_pp=$(printf '%s' "${PYTHONPATH:-}" | tr ':' '\n' | grep -v "^$ROOT/install" | paste -sd: - || true)
packages=(--base-paths "$ROOT" "$ROOT/relato_interfaces")
tf2_note=''
if ! PYTHONPATH="$own_pp" "$PY" -c 'import tf2_msgs.msg' >/dev/null 2>&1; then
  packages+=("$ROOT/third_party/tf2_msgs")
  tf2_note=', tf2_msgs'
elif [ -d install/tf2_msgs ]; then  # the system has one now: ours must not shadow it
  say 'tf2_msgs is installed on the system: removing the one built here'
  rm -rf install/tf2_msgs build/tf2_msgs
fi

# 7. colcon build (the root package is not crawled into: name each).
build_hash=$( { hash_of package.xml setup.py setup.cfg config/* launch/* resource/*; \
  echo "${packages[*]}"; find relato_interfaces third_party -type f | sort | xargs cat; \
  ls relato_core/weights 2>/dev/null || true; } | sha256sum)
if [ "$(cat "$VENV/.relato-build" 2>/dev/null)" != "$build_hash" ] \
   || [ ! -x install/relato_ros/lib/relato_ros/registration_node ]; then
  say "colcon build (relato_interfaces, relato_ros$tf2_note)"
  ts=$(date +%s)
  mkdir -p log
  (
    export CMAKE_PREFIX_PATH="$VENV" AMENT_PREFIX_PATH="$VENV" PATH="$VENV/bin:$PATH"
    "$VENV/bin/colcon" --log-base log build "${packages[@]}" \
      --symlink-install \
      --cmake-args -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF > log/colcon-last.txt 2>&1 \
      || { mkdir -p log; cat log/colcon-last.txt; exit 1; }
  ) || { say 'ERROR: colcon build failed (output above)'; exit 1; }
  echo "$build_hash" > "$VENV/.relato-build"
  say "built in $(( $(date +%s) - ts )) s"
fi
# 8. numba's kernels (relato_core/jit.py) compiled into their on-disk cache once (~2 s each),
#    so that neither the first node started on this clone nor a timed test pays for it.
kernels_hash=$(hash_of relato_core/jit.py relato_core/geometry/voxel.py \
  relato_core/geometry/sampling.py relato_core/model/kernels.py requirements.lock)
if [ "$(cat "$VENV/.relato-kernels" 2>/dev/null)" != "$kernels_hash" ]; then
  ts=$(date +%s)
  "$PY" -c 'from relato_core.config import PreprocessConfig
from relato_core.model import kernels
from relato_core.preprocess import warm_up
warm_up(PreprocessConfig())
kernels.warm_up()' || { say 'ERROR: compiling the numba kernels failed'; exit 1; }
  echo "$kernels_hash" > "$VENV/.relato-kernels"
  say "numba kernels compiled in $(( $(date +%s) - ts )) s"
fi
say "ready in $(( $(date +%s) - t0 )) s  (activate with: source tools/env.sh)"

# Source this file (bash): the venv, the colcon install, and DDS settings for big clouds.
_RELATO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
source "$_RELATO_ROOT/.venv/bin/activate"
if [ -f "$_RELATO_ROOT/install/setup.bash" ]; then
  # colcon's setup scripts read unset variables; relax nounset while sourcing.
  _relato_u=$([[ $- == *u* ]] && echo 1 || true); set +u
  # shellcheck disable=SC1091
  source "$_RELATO_ROOT/install/setup.bash"
  [ -n "$_relato_u" ] && set -u
fi
export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$_RELATO_ROOT/.venv"
# KITTI-sized clouds over best-effort DDS need a bigger shared-memory segment (README, DDS).
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$_RELATO_ROOT/config/fastdds_big_shm.xml}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export RELATO_ROOT="$_RELATO_ROOT"

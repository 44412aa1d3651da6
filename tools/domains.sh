# Sourced by tools/run_tests.sh and tools/demo.sh: private DDS domains for one run.
#
#   reserve_domains N    exports ROS_DOMAIN_ID=B where B..B+N-1 are free, holding a lock on each
#                        (/tmp/relato-test-domain-ID.lock) until the calling shell exits
#
# A random pick alone let two runs started together on one machine share an id about one time in
# twenty, and one run's /tf_static then reached the other's nodes (a sensor mount read as the
# identity). With the locks, runs on this machine cannot overlap; other ROS systems on the network
# are avoided only by the ids being unusual (101..232).
reserve_domains() {
  local n="${1:-1}" base d fd held
  for base in $(seq 101 $(( 233 - n )) | shuf); do
    held=()
    for d in $(seq "$base" $(( base + n - 1 ))); do
      exec {fd}>"/tmp/relato-test-domain-$d.lock" || break
      if ! flock -n "$fd"; then exec {fd}>&-; break; fi
      held+=("$fd")
    done
    if [ ${#held[@]} -eq "$n" ]; then export ROS_DOMAIN_ID=$base; return 0; fi
    for fd in "${held[@]}"; do exec {fd}>&-; done
  done
  echo "every DDS domain 101..232 is held by another run on this machine" >&2
  return 1
}

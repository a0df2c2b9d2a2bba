#!/usr/bin/env bash
# The README's test command beside a CPU hog that keeps every core busy: the suite must pass on a machine
# that other jobs load (issue 14).
#
#   tools/ci_under_load.sh [--hogs N] [PYTEST_ARGS...]
#
# No PYTEST_ARGS: the whole suite, `MUJOCO_GL=osmesa python -m pytest tests -q`. With them, they replace
# `tests` (the short form), e.g. `tools/ci_under_load.sh tests/test_bridge.py -k faults`.
# --hogs N: busy-looping processes, started here (default: 2 per core); they are killed however this
# script ends (trap), and each one also quits by itself once this script is gone.
# Prints the hogs, pytest's output, then one line: pytest's result, its exit status and the wall time.
# Exits with pytest's status.
set -uo pipefail
cd "$(dirname "$0")/.."

cores=$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)  # nproc alone obeys those two
hogs=$((2 * cores))
if [ "${1:-}" = "--hogs" ]; then
  hogs=${2:?--hogs needs a number}
  shift 2
fi
[ $# -gt 0 ] || set -- tests

pids=()
out=$(mktemp)
cleanup() {
  [ ${#pids[@]} -gt 0 ] && kill "${pids[@]}" 2>/dev/null
  wait 2>/dev/null
  rm -f "$out"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# a hog spins until its parent (this script) is gone
hog='import os
parent = os.getppid()
while os.getppid() == parent:
    for _ in range(1_000_000):
        pass'
for _ in $(seq "$hogs"); do
  python -c "$hog" &
  pids+=($!)
done
echo "ci_under_load: $hogs CPU hogs on $cores cores (pids ${pids[*]}), then: MUJOCO_GL=osmesa python -m pytest $* -q"

start=$SECONDS
MUJOCO_GL=osmesa python -m pytest "$@" -q 2>&1 | tee "$out"
status=${PIPESTATUS[0]}
wall=$((SECONDS - start))
printf 'ci_under_load: pytest exit status %d (%s) in %d:%02d wall beside %d hogs, load average %s\n' \
  "$status" "$(tail -n 1 "$out")" $((wall / 60)) $((wall % 60)) "$hogs" "$(cut -d' ' -f1-3 /proc/loadavg)"
exit "$status"

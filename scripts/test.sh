#!/usr/bin/env bash
# The whole test suite against the colcon build (set-up included). Extra args go to pytest
# (a path under tests/ runs just that part).
set -eo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/setup.sh"
cd "$PAM_ROOT"
targets=(tests)
for a in "$@"; do case "$a" in tests/*|tests) targets=() ;; esac; done
# Re-runs are off: a test that needs one to pass is a failing test that got lucky. PAM_RERUNS=N turns
# them on for a local investigation (pytest-rerunfailures stays installed).
reruns=(-p no:rerunfailures)
[ -n "${PAM_RERUNS:-}" ] && reruns=(--reruns "$PAM_RERUNS" --reruns-delay 2)
# The fast lane (-m "not ros": no test in it starts a process or a DDS participant, tests/conftest.py)
# runs on every core (pytest-xdist, a module to a worker, so that its module fixtures run once); the
# whole suite runs in one process, as its process tests measure the loop on these cores.
parallel=()
args=("$@")
for ((i = 0; i + 1 < ${#args[@]}; i++)); do
  [ "${args[i]}" = "-m" ] && [ "${args[i+1]}" = "not ros" ] && parallel=(-n auto --dist loadfile)
done
# pytest dumps its own threads' stacks on a native crash; this does it for every process a test
# starts too (the nodes' logs), should rclpy, Fast DDS or numba crash one of them.
export PYTHONFAULTHANDLER=1
exec python -m pytest "${reruns[@]}" "${parallel[@]}" "${targets[@]}" "$@"

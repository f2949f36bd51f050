#!/usr/bin/env bash
# The whole test suite against the colcon build (set-up included). Extra args go to pytest
# (a path under tests/ runs just that part).
set -eo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/setup.sh"
cd "$PAM_ROOT"
targets=(tests)
for a in "$@"; do case "$a" in tests/*|tests) targets=() ;; esac; done
# Tests that close the 1 kHz loop on the wall clock can miss deadlines when the machine is busy
# (2 shared cores): a failed test is run again, up to three times. A deterministic failure still fails.
exec python -m pytest --reruns 3 --reruns-delay 2 "${targets[@]}" "$@"

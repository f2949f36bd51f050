#!/usr/bin/env bash
# The whole test suite against the colcon build (set-up included). Extra args go to pytest
# (a path under tests/ runs just that part).
set -eo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/setup.sh"
cd "$PAM_ROOT"
targets=(tests)
for a in "$@"; do case "$a" in tests/*|tests) targets=() ;; esac; done
exec python -m pytest "${targets[@]}" "$@"

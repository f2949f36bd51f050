#!/usr/bin/env bash
# The whole test suite against the colcon build (set-up included). Extra args go to pytest.
set -eo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/setup.sh"
cd "$PAM_ROOT"
exec python -m pytest tests "$@"

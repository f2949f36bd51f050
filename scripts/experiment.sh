#!/usr/bin/env bash
# The main job (set-up included): the paper's Section VI experiment, its summary and plots.
# Extra args go to the experiment command.
set -eo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/setup.sh"
cd "$PAM_ROOT"
exec pam_offline --controller barrier --trials 30 --seed 0 --out results/paper "$@"

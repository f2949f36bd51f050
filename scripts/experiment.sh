#!/usr/bin/env bash
# The main job (set-up included): the paper's Section VI experiment over the three ROS 2 node
# processes (realtime, 1 kHz, 30 trials of the barrier ILC), the two Section VI baselines on the same
# seed, and the report with the paper's figures.  Output: results/paper/ (rewritten on each run).
# Extra args go to pam_experiment (e.g. --mode lockstep, --trials 10, --controller barrier_rim).
set -eo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/setup.sh"
cd "$PAM_ROOT"
OUT="${PAM_RESULTS:-results/paper}"
TRIALS="${PAM_TRIALS:-30}"
SEED="${PAM_SEED:-0}"
rm -rf "$OUT"
echo "== 1/3 three-node experiment (pam_experiment) -> $OUT"
# SCHED_FIFO for the plant and ILC loops, as a rig runs them, and idle CPUs that poll instead of halting
# (a CPU wake-up latency request of 0 us, held while the run lasts); each applied where permitted, else
# a warning (README "Loop headroom")
pam_experiment --trials "$TRIALS" --controller barrier --mode realtime --seed "$SEED" --rt-priority 50 --cpu-latency-us 0 \
  --out "$OUT" "$@"
echo "== 2/3 Section VI baselines, same seed and references (offline runner: the same core code)"
pam_offline --controller pid --trials "$TRIALS" --seed "$SEED" --out "$OUT/pid" --quiet
pam_offline --controller pd_ilc --trials "$TRIALS" --seed "$SEED" --out "$OUT/pd_ilc" --quiet
echo "== 3/3 report"
last=$((TRIALS - 1)); prev=$((TRIALS - 2)); [ "$prev" -ge 0 ] || prev=$last
pam_report "$OUT" --trials "$prev,$last"
echo "results: $OUT/summary.json, report: $OUT/report/index.html"

"""pam_study_bench: how a study's wall time and peak memory grow with seeds x trials.

    pam_study_bench [--seeds 10 100 1000 10000] [--trials 2] [--controller barrier] [--workers 0]

Each size runs a whole study (no grid: one point) in a fresh process: chunks on local processes,
the table written, no report.  Printed per size: trials, wall time, trials/s, and peak resident
memory of the main process and of the largest worker process (ru_maxrss).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from pam_core import durable

_ONE = """
import json, resource, sys, time
from pam_study.run import run_study
from pam_study.spec import load_study
study = load_study(sys.argv[1])
t0 = time.perf_counter()
run_study(study, sys.argv[2], workers=int(sys.argv[3]) or None, quiet=True)
wall = time.perf_counter() - t0
print(json.dumps({"wall": wall, "main_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "worker_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
                  "rows": sum(1 for _ in open(sys.argv[2] + '/results.csv')) - 1}))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_study_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[10, 100, 1000, 10000])
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--controller", default="barrier")
    ap.add_argument("--workers", type=int, default=0, help="local processes (0: one per core)")
    ap.add_argument("--chunk", type=int, default=50)
    args = ap.parse_args(argv)
    workers = args.workers or os.cpu_count() or 1
    print(f"| seeds | trials | wall s | trials/s | peak RSS main MB | peak RSS largest worker MB |  ({workers} "
          f"process(es), {args.controller}, chunk {args.chunk})")
    print("|---|---|---|---|---|---|")
    for seeds in args.seeds:
        with tempfile.TemporaryDirectory() as d:
            study = os.path.join(d, "study.yaml")
            durable.write_atomic(study, f"controllers: [{args.controller}]\ntrials: {args.trials}\nseeds: {seeds}\n"
                                        f"chunk: {args.chunk}\n")
            out = subprocess.run([sys.executable, "-c", _ONE, study, os.path.join(d, "out"), str(args.workers)],
                                 capture_output=True, text=True)
            if out.returncode:
                print(out.stderr, file=sys.stderr)
                return 1
            r = json.loads(out.stdout.strip().splitlines()[-1])
            n = seeds * args.trials
            assert r["rows"] == n
            print(f"| {seeds} | {n} | {r['wall']:.1f} | {n / r['wall']:.0f} | {r['main_mb']:.0f} | "
                  f"{r['worker_mb']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

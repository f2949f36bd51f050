"""pam_study: a study over seeds and parameters, on the batch/kernel path (docs/study.md).

    pam_study STUDY.yaml --out DIR [--workers N] [--scheduler tcp://HOST:8786] [--quiet]

Writes DIR/results.csv (one row per controller, point, seed, trial), DIR/index.html with its
figures, DIR/aggregate.json; DIR/chunks/ holds the finished chunks: the same command again resumes.
Exit status 0; 2 for a bad study or option (one line, nothing run); 4 when a write fails (a full
disk: one line naming the file; every chunk written before it is whole and counts on a resume).
"""
from __future__ import annotations

import argparse
import sys

from pam_core import durable, results_folder
from pam_study.spec import StudyError, load_study


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_study", description=__doc__.split("\n\n")[0])
    ap.add_argument("study", help="study YAML (format in docs/study.md)")
    ap.add_argument("--out", required=True, help="output folder (resumable)")
    ap.add_argument("--workers", type=int, default=0, help="local processes (0: one per core)")
    ap.add_argument("--scheduler", default=None, help="a Dask distributed scheduler, e.g. tcp://HOST:8786")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    client = None
    try:
        if args.workers < 0:
            raise StudyError(f"--workers must be >= 0, got {args.workers}")
        study = load_study(args.study)
        for claim_it in (False, True):      # checked, then (the scheduler reached) claimed: nothing written before
            why = results_folder.refusal(args.out, "pam_study", claim_it=claim_it)
            if why is not None:
                raise StudyError(why)
            if args.scheduler and client is None:
                from pam_study.run import connect
                client = connect(args.scheduler)
        from pam_study.report import write_report
        from pam_study.run import run_study
        table = run_study(study, args.out, workers=args.workers or None, client=client, quiet=args.quiet)
        index = write_report(study, args.out, table)
    except StudyError as exc:
        print(f"pam_study: {exc}", file=sys.stderr)
        return 2
    except durable.WriteFailed as exc:
        print(f"[pam_study] stopped: {exc}", file=sys.stderr, flush=True)
        return durable.EXIT_WRITE_FAILED
    finally:
        if client is not None:
            client.close()
    print(f"table: {table}\nreport: {index}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

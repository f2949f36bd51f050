"""Running a study: chunks of (controller, point, seeds) on the batch/kernel path (an arm's on the
exact path: pam_study.arm_study), on local processes
(one per core) or a Dask distributed cluster; each finished chunk written atomically, so that a
restarted study skips what is done; the tidy table assembled from the chunks in a fixed order.
Every file goes through pam_core.durable: a write that fails raises
:class:`~pam_core.durable.WriteFailed` naming it, and the chunks written before it stay whole.
"""
from __future__ import annotations

import csv
import io
import json
import os
import sys
import time

from pam_core import durable
from pam_offline.kernel import KERNEL_CONTROLLERS, run_kernel_batch, warm_up
from pam_offline.runner import run_batch
from pam_study import arm_study
from pam_study.spec import METRICS, Study, StudyError, configure, spread_values

ENTRY_COLUMNS = ("seed", "k", "x1_0") + METRICS + ("constraint_ok", "status", "saturated", "reference", "reason")


def columns(study: Study) -> list:
    """results.csv's header; an arm's has ``joint`` before the entry (pam_study.arm_study)."""
    joint = ["joint"] if arm_study.is_arm(study.base) else []
    return ["controller", "point", *study.params, *sorted(study.spread), *joint, *ENTRY_COLUMNS]


def tasks(study: Study) -> list:
    """Every unit of work, in table order: (task id, controller, point index, seeds)."""
    out = []
    for c in study.controllers:
        for p_i in range(len(study.points)):
            for lo in range(0, len(study.seeds), study.chunk):
                out.append((f"{c}_p{p_i:04d}_s{lo // study.chunk:05d}", c, p_i, study.seeds[lo:lo + study.chunk]))
    return out


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def run_chunk(job: dict) -> str:
    """One chunk: its rows as CSV text (no header).  ``job`` carries everything (a cluster's
    workers need no study file): base config, controller, point, seeds, trials, spread.  An arm's
    runs on the exact path, a row per joint and one for the arm (pam_study.arm_study.run_rows)."""
    if arm_study.is_arm(job["base"]):
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(arm_study.run_rows(job, ENTRY_COLUMNS, _fmt))
        return buf.getvalue()
    cfg = configure(job["base"], job["controller"], job["point"])
    run = run_kernel_batch if job["controller"] in KERNEL_CONTROLLERS else run_batch
    summaries = []
    if job["spread"]:                  # one run per seed (its own parameters), the references sampled once
        refs = {}
        for seed in job["seeds"]:
            values = spread_values(job["spread"], job["spread_seed"], cfg, seed)
            seed_cfg = configure(job["base"], job["controller"], {**job["point"], **values})
            one = (run_kernel_batch(seed_cfg, [seed], job["trials"], refs) if run is run_kernel_batch
                   else run(seed_cfg, [seed], job["trials"]))
            summaries.append((values, one[0]))
    else:
        summaries = [({}, s) for s in run(cfg, job["seeds"], job["trials"])]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for values, summ in summaries:
        head = [job["controller"], job["point_index"], *(job["point"][n] for n in job["params"]),
                *(values[n] for n in sorted(job["spread"]))]
        for t in summ["trials"]:
            w.writerow([_fmt(v) for v in head + [summ["seed"]] + [t[c] for c in ENTRY_COLUMNS[1:]]])
    return buf.getvalue()


def _job(study: Study, task) -> dict:
    tid, c, p_i, seeds = task
    return {"id": tid, "base": study.base, "controller": c, "point": study.points[p_i], "point_index": p_i,
            "params": study.params, "seeds": seeds, "trials": study.trials, "spread": study.spread,
            "spread_seed": study.spread_seed}


class Progress:
    """A progress bar with the estimated time left, on stderr."""

    def __init__(self, total_chunks: int, done: int, stream=sys.stderr):
        self.total, self.done, self.stream = total_chunks, done, stream
        self.t0 = time.perf_counter()
        self.trials = 0
        self.last = 0.0
        self.tty = stream.isatty()
        self.start_done = done

    def update(self, trials: int, force: bool = False) -> None:
        self.done += 1
        self.trials += trials
        now = time.perf_counter()
        if not force and not self.tty and now - self.last < 2.0 and self.done < self.total:
            return
        self.last = now
        el = now - self.t0
        rate = self.trials / el if el > 0 else 0.0
        left = self.total - self.done
        per_chunk = el / max(1, self.done - self.start_done)
        eta = per_chunk * left
        width = 30
        fill = int(width * self.done / max(1, self.total))
        line = (f"pam_study [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} chunks, "
                f"{rate:.0f} trials/s, elapsed {_hms(el)}, ETA {_hms(eta)}")
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        if self.tty and self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def connect(address: str):
    """A Dask client for ``address``; a StudyError (one line) when it cannot be reached."""
    try:
        from distributed import Client
        return Client(address, timeout="5s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise StudyError(f"--scheduler {address}: cannot reach the scheduler ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else 'timed out'})") from None


def run_study(study: Study, out: str, workers: int | None = None, client=None, quiet: bool = False) -> str:
    """Run (or resume) ``study`` into ``out``; returns the path of the tidy table (results.csv)."""
    durable.make_folder(os.path.join(out, "chunks"))
    meta_path = os.path.join(out, "study.json")
    digest = study.digest()
    if os.path.exists(meta_path):
        with open(meta_path) as fh:
            if json.load(fh).get("digest") != digest:
                raise StudyError(f"{out} holds the results of another study (digest differs); use another --out")
    else:
        durable.write_atomic(meta_path, json.dumps({"digest": digest, "study": os.path.abspath(study.path),
                                                    "columns": columns(study)}, indent=1))
    for name in os.listdir(os.path.join(out, "chunks")):    # half-written chunks of a killed run
        if ".csv.tmp" in name:          # (pam_core.durable.temp_path: .<name>.tmp-<pid>-<random>)
            os.remove(os.path.join(out, "chunks", name))
    all_tasks = tasks(study)
    chunk_path = {t[0]: os.path.join(out, "chunks", t[0] + ".csv") for t in all_tasks}
    todo = [t for t in all_tasks if not os.path.exists(chunk_path[t[0]])]
    progress = Progress(len(all_tasks), len(all_tasks) - len(todo), stream=open(os.devnull, "w") if quiet
                        else sys.stderr)

    def done(tid: str, text: str, n_seeds: int) -> None:
        durable.write_atomic(chunk_path[tid], text)
        progress.update(n_seeds * study.trials)

    jobs = [_job(study, t) for t in todo]
    if client is not None:
        _run_dask(client, jobs, done)
    elif jobs:
        _run_local(jobs, workers or os.cpu_count() or 1, done)
    return assemble(study, out, all_tasks, chunk_path)


def _run_local(jobs, workers: int, done) -> None:
    import concurrent.futures
    import multiprocessing

    warm_up()                                   # load the kernel once, before the fork
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        for job in jobs:
            done(job["id"], run_chunk(job), len(job["seeds"]))
        return
    pending = list(reversed(jobs))
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        running = {}
        while pending or running:
            while pending and len(running) < 2 * workers:    # bounded: results are written, not kept
                job = pending.pop()
                running[pool.submit(run_chunk, job)] = job
            finished, _ = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
            for f in finished:
                job = running.pop(f)
                done(job["id"], f.result(), len(job["seeds"]))


def _run_dask(client, jobs, done) -> None:
    from distributed import as_completed

    pending = list(reversed(jobs))
    limit = max(2, 2 * sum(client.nthreads().values()))
    by_key = {}
    first = []
    while pending and len(by_key) < limit:
        job = pending.pop()
        f = client.submit(run_chunk, job, pure=False)
        by_key[f.key] = job
        first.append(f)
    if not first:
        return
    ac = as_completed(first)
    for f in ac:
        job = by_key.pop(f.key)
        done(job["id"], f.result(), len(job["seeds"]))
        f.release()
        if pending:
            nxt = pending.pop()
            g = client.submit(run_chunk, nxt, pure=False)
            by_key[g.key] = nxt
            ac.add(g)


def assemble(study: Study, out: str, all_tasks, chunk_path) -> str:
    """results.csv: header, then every chunk in task order (streamed: memory stays one chunk)."""
    def write(fh) -> None:
        fh.write((",".join(columns(study)) + "\n").encode())
        for t in all_tasks:
            with open(chunk_path[t[0]], "rb") as part:
                fh.write(part.read())
    return durable.write_atomic(os.path.join(out, "results.csv"), write)

"""A failed write anywhere in a whole lockstep experiment loses nothing that was written before it.

One short ``pam_experiment`` (lockstep, two trials of 1.5 s, no bag) runs first with
``PAM_WRITE_LOG``, which every process of the run inherits: the log lists every write the run
starts, in order, each with the writing process's pid.  A write site is then a path under
``--out`` and the how-many-th write of that path its process makes (``<glob>#<n>``, the count
``PAM_WRITE_FAULTS`` keeps per process).  Hypothesis picks sites and the experiment runs again
with ``ENOSPC`` injected at that one write.  Afterwards:

* the run stopped with exit status 4 (``durable.EXIT_WRITE_FAILED``) and one line naming the
  file it could not write, every node stopped;
* every file under ``--out`` is whole: JSON parses (strict: no NaN), an ``.npz`` loads (a weights
  file through the store: zip, header and sha256 verified), a CSV parses, a YAML loads; no
  temporary file, no empty file but a node's log (a node that said nothing);
* summary.json holds exactly the trials recorded before the failed write: 0 .. m-1, each with its
  trace; a weights write that failed for trial j leaves trials 0 .. j, j marked ``not_stored``;
* the weights on disk equal an offline replay (pam_core.ilc.replay) of the trials summary.json
  marks as having taught: every stored trial in it against the replay up to that trial, and
  every trial that taught has its file.  Only the trial whose own record could not be written
  (its trace, or summary.json after it) may have a file beyond summary.json: the node stored it
  before the record failed.

Derandomized, a handful of examples, no shrinking (each example is a whole run, about 9 s here):
with 12 examples about two minutes.
"""
from __future__ import annotations

import collections
import csv
import json
import os
import re
import subprocess
import tempfile

import numpy as np
import pytest
import yaml
from hypothesis import Phase, given, settings, strategies as st

from pam_bringup.processes import executable, leftover_nodes
from pam_core import durable
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.replay import recorded_trial, replay
from pam_core.ilc.trial import learns_from
from pam_core.ilc.weights_store import FILE_RE, WeightStore, file_name
from pam_offline.config import load_config
from pam_offline.runner import load_trace

pytestmark = pytest.mark.ros

TRIALS, T, SEED = 2, 1.5, 23
EXAMPLES = 12           # a whole run each; the sites of this run number about a dozen once every tool
                        # writes through the write layer, and hypothesis stops when it has tried them all
TEMP_RE = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]+$|^\.probe-\d+-[0-9a-f]+$")
SUMMARY = "summary.json"
WEIGHTS_RE = re.compile(r"^weights/trial_(\d+)\.weights\.npz$")
TRACE_RE = re.compile(r"^traces/trial_(\d+)\.npz$")


def config():
    cfg = load_config(None, controller="barrier", trials=TRIALS, seed=SEED)
    cfg.spec = TrialSpec(T=T, dt=cfg.spec.dt, t_delta=cfg.spec.t_delta, b_eps=cfg.spec.b_eps)
    cfg.validate()
    return cfg


def experiment(out: str, **env_over) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in (durable.FAULTS_ENV, durable.WRITE_LOG_ENV)}
    env.update(env_over)
    cmd = [executable("pam_bringup", "pam_experiment"), "--mode", "lockstep", "--trials", str(TRIALS), "--T", str(T),
           "--seed", str(SEED), "--no-record", "--quiet", "--out", out]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env, stdin=subprocess.DEVNULL)


Site = collections.namedtuple("Site", "rel n pid order")     # order: its place among the writer's own writes


def write_sites(log_path: str, out: str) -> list[Site]:
    """Every write under ``out`` the log lists, as (path relative to out, the n-th write of that
    path by its process, pid, its place among that process's writes)."""
    root = os.path.realpath(out)
    seen, order, sites = collections.Counter(), collections.Counter(), []
    with open(log_path) as fh:
        for line in fh:
            pid, path = line.rstrip("\n").split(" ", 1)
            order[pid] += 1
            full = os.path.realpath(path)
            if not full.startswith(root + os.sep):
                continue
            rel = os.path.relpath(full, root)
            seen[(pid, rel)] += 1
            sites.append(Site(rel, seen[(pid, rel)], pid, order[pid]))
    return sites


def check_whole(out: str) -> None:
    """Every file under ``out`` whole (module docstring)."""
    for folder, _, names in os.walk(out):
        for name in names:
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, out)
            assert not TEMP_RE.match(name), f"temporary file left: {rel}"
            if name.endswith(".log"):
                with open(path, encoding="utf-8") as fh:
                    fh.read()
                continue
            assert os.path.getsize(path) > 0, f"empty file: {rel}"
            if name.endswith(".json"):
                with open(path) as fh:
                    json.load(fh, parse_constant=lambda c: pytest.fail(f"{rel}: {c} in strict JSON"))
            elif WEIGHTS_RE.match(rel):
                WeightStore(folder, writable=False).load(name)
            elif name.endswith(".npz"):
                with np.load(path, allow_pickle=False) as z:
                    [z[f] for f in z.files]
            elif name.endswith(".csv"):
                with open(path, newline="") as fh:
                    rows = list(csv.reader(fh))
                assert rows and len({len(r) for r in rows}) == 1, f"{rel}: ragged CSV"
                np.asarray(rows[1:], dtype=float)
            elif name.endswith(".yaml"):
                with open(path) as fh:
                    yaml.safe_load(fh)
            else:
                pytest.fail(f"a file this test does not know how to check: {rel}")


def recorded_trials(out: str, cfg) -> list:
    """summary.json's trials and their traces (with the reference the run used), ready to replay."""
    path = os.path.join(out, SUMMARY)
    if not os.path.exists(path):
        return []
    with open(path) as fh:
        return records_of(out, json.load(fh)["trials"], cfg)


def records_of(out: str, entries: list, cfg) -> list:
    """The summary entries ``entries`` and their traces in ``out`` (with the reference the run used),
    ready to replay."""
    trials = []
    for entry in entries:
        trace = load_trace(os.path.join(out, "traces", f"trial_{entry['k']:03d}.npz"))
        n = len(trace["x1"])
        ref = cfg.trajectories.samples(entry["k"], cfg.spec.T, cfg.spec.dt)
        columns = {**{f: trace[f] for f in ("x1", "x2", "u", "x1d", "x2d")}, "dx2d": ref.dx2d[:n]}
        trials.append(recorded_trial(entry, columns, cfg.spec))
    return trials


def check_weights_equal_replay(out: str, cfg, trials: list, extra_allowed: set) -> None:
    wdir = os.path.join(out, "weights")
    stored = sorted(int(FILE_RE.match(n).group(1)) for n in (os.listdir(wdir) if os.path.isdir(wdir) else [])
                    if FILE_RE.match(n))
    store = WeightStore(wdir, writable=False) if stored else None
    in_summary = {tr.k for tr in trials}
    ctrl = make_controller(cfg.controller, cfg.controller_params, cfg.spec)
    for k, taught, memory in replay(cfg.controller, cfg.controller_params, cfg.spec, trials):
        status = next(tr.status for tr in trials if tr.k == k)
        assert taught == bool(learns_from(ctrl, status))
        if taught:
            assert k in stored, f"trial {k} taught, its weights are not on disk"
        if k in stored:
            on_disk = store.load(file_name(k)).memory
            assert sorted(on_disk) == sorted(memory)
            for name in memory:
                np.testing.assert_array_equal(on_disk[name], memory[name], err_msg=f"trial {k}: {name}")
        if status == "not_stored":
            assert k not in stored
    beyond = set(stored) - in_summary
    assert beyond <= extra_allowed, f"weights of trials {sorted(beyond)} that summary.json does not hold"


@pytest.fixture(scope="module")
def baseline(tmp_path_factory, ros_domain_id):
    """The run without a fault: its write sites, and what a clean run leaves."""
    base = tmp_path_factory.mktemp("write_sites")
    out, log = str(base / "exp"), str(base / "writes.log")
    done = experiment(out, **{durable.WRITE_LOG_ENV: log})
    assert done.returncode == 0, done.stderr[-3000:]
    check_whole(out)
    trials = recorded_trials(out, config())
    assert [(tr.k, tr.status) for tr in trials] == [(k, "ok") for k in range(TRIALS)]
    check_weights_equal_replay(out, config(), trials, set())
    sites = write_sites(log, out)
    assert {s.rel for s in sites} >= {SUMMARY, *(f"weights/{file_name(k)}" for k in range(TRIALS))}
    assert leftover_nodes(ros_domain_id) == []
    return base, sites


def expected_trials(site: Site, sites: list[Site]) -> tuple:
    """(m, extra): the trials summary.json must hold after a failure at ``site``, and the trials
    beyond it that may have weights.  None for m when this test cannot tell (a write of another
    process than the experiment's or the ILC's weights)."""
    m = WEIGHTS_RE.match(site.rel)
    if m:
        return int(m.group(1)) + 1, set()                    # the trial is recorded, not stored
    writer = [s for s in sites if s.pid == site.pid]
    if SUMMARY not in {s.rel for s in writer}:
        return None, set(range(TRIALS))
    summaries_before = sum(1 for s in writer if s.rel == SUMMARY and s.order < site.order)
    recorded = min(summaries_before, TRIALS)                  # each summary.json write holds one more trial
    return recorded, {recorded} if recorded < TRIALS else set()


@settings(max_examples=EXAMPLES, derandomize=True, deadline=None, phases=(Phase.explicit, Phase.generate))
@given(data=st.data())
def test_enospc_at_any_write_of_a_lockstep_experiment_leaves_whole_files_the_recorded_trials_and_their_weights(
        baseline, ros_domain_id, data):
    base, sites = baseline
    site = data.draw(st.sampled_from(sites), label="write site")
    out = tempfile.mkdtemp(prefix="fault_", dir=base)
    rule = f"*/{site.rel}#{site.n}=ENOSPC"
    done = experiment(os.path.join(out, "exp"), **{durable.FAULTS_ENV: rule})
    out = os.path.join(out, "exp")
    assert done.returncode == durable.EXIT_WRITE_FAILED, (rule, done.stderr[-3000:])
    said = [line for line in done.stderr.splitlines() if "cannot write " in line]
    assert len(said) == 1 and os.path.basename(site.rel) in said[0], (rule, done.stderr[-3000:])
    assert leftover_nodes(ros_domain_id) == []
    check_whole(out)
    cfg = config()
    trials = recorded_trials(out, cfg)
    m, extra = expected_trials(site, sites)
    ks = [tr.k for tr in trials]
    assert ks == list(range(len(ks))), (rule, ks)
    if m is not None:
        assert len(ks) == m, (rule, ks)
    if WEIGHTS_RE.match(site.rel):
        assert [tr.status for tr in trials] == ["ok"] * (m - 1) + ["not_stored"], rule
    else:
        assert all(tr.status == "ok" for tr in trials), rule
    folder = os.path.join(out, "traces")
    traces = {int(m.group(1)) for m in (TRACE_RE.match(f"traces/{n}") for n in
                                        (os.listdir(folder) if os.path.isdir(folder) else [])) if m}
    assert set(ks) <= traces and traces - set(ks) <= extra, (rule, ks, sorted(traces))
    check_weights_equal_replay(out, cfg, trials, extra)

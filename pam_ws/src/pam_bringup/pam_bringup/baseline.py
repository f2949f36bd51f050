"""Another checkout's one-joint loop, run from this process: what ``pam_loop_bench --baseline-tree``
measures beside this tree's runs, in the same run of the bench on the same host.

A change's cost is a difference of figures of one host taken minutes apart (hosts of this kind
differ by up to about 2x, and one host drifts: docs/results-log.md), so the checkout to compare with
(e.g. ``git worktree add /tmp/today <commit>``) runs inside the bench, between this tree's runs,
rather than in a bench of its own an hour before.  The checkout is set up and run by its own
scripts: ``scripts/setup.sh`` (its venv, its build), then its ``pam_experiment`` realtime on the
simulated joint, with none of this process's ROS, ament, colcon or Python paths in its environment.
Its summary.json is read as this tree's is (pam_bringup.bench.loop_figures): the trials, T,
wall_s, the nodes' CPU and each trial's loop figures, which every checkout since the loop figures
writes alike.
"""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys

# what points a shell at this tree's build and venv (the checkout's setup.sh sets its own; the ROS
# wheels' start-up sets LD_LIBRARY_PATH for the venv it runs from unless the marker says it did)
_THIS_TREE_VARS = ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "CMAKE_PREFIX_PATH", "PYTHONPATH", "VIRTUAL_ENV",
                   "LD_LIBRARY_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE", "ROS_DOMAIN_ID",
                   "FASTRTPS_DEFAULT_PROFILES_FILE", "NUMBA_CACHE_DIR")


class BaselineFailed(RuntimeError):
    """The baseline checkout did not set up or run; the text names the step and its last output."""


def check_tree(tree: str) -> str:
    """The checkout's absolute path; ValueError (one line) unless it holds scripts/setup.sh."""
    path = os.path.abspath(tree)
    if not os.path.isfile(os.path.join(path, "scripts", "setup.sh")):
        raise ValueError(f"--baseline-tree {tree}: no scripts/setup.sh there (a checkout of pam_ws, e.g. "
                         f"`git worktree add /tmp/today <commit>`)")
    return path


def tree_env(env=None) -> dict:
    """``env`` (default this process's) without this tree's paths: its venv's bin off PATH."""
    env = dict(os.environ if env is None else env)
    for name in _THIS_TREE_VARS:
        env.pop(name, None)
    venv_bin = os.path.dirname(sys.executable)
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if p and p != venv_bin)
    return env


def command(trials: int, priority: int, placement: str, out_dir: str, controller: str,
            cpu_latency_us: int | None) -> list:
    """The checkout's pam_experiment: realtime, no recording, quiet (its default T: the paper's)."""
    cmd = ["pam_experiment", "--mode", "realtime", "--trials", str(trials), "--controller", controller,
           "--rt-priority", str(priority), "--placement", placement, "--no-record", "--out", out_dir, "--quiet"]
    if cpu_latency_us is not None:
        cmd += ["--cpu-latency-us", str(cpu_latency_us)]
    return cmd


def run_baseline(tree: str, trials: int, priority: int, placement: str, out_dir: str, controller: str = "barrier",
                 cpu_latency_us: int | None = None, timeout_s: float = 900.0) -> dict:
    """The checkout's summary.json after its run; BaselineFailed naming the step that failed and
    the tail of its output."""
    experiment = " ".join(shlex.quote(c) for c in command(trials, priority, placement, out_dir, controller,
                                                          cpu_latency_us))
    script = f"source {shlex.quote(os.path.join(tree, 'scripts', 'setup.sh'))} 1>&2 && exec {experiment}"
    done = subprocess.run(["bash", "-c", script], cwd=tree, env=tree_env(), stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=timeout_s)
    summary = os.path.join(out_dir, "summary.json")
    if done.returncode != 0 or not os.path.isfile(summary):
        tail = (done.stdout + done.stderr).strip().splitlines()[-5:]
        raise BaselineFailed(f"the baseline tree {tree}: `{experiment}` ended with exit status {done.returncode}: "
                           + " | ".join(tail))
    with open(summary) as fh:
        return json.load(fh)

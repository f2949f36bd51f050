"""``kill -9`` of the ILC node *during its own weights write* (lockstep, three real processes),
then a restart on the same weights directory: nothing is lost, nothing half-written is loaded.

The write window is made wide with a legitimate parameter, not a test hook in the node: with
``rbf_m = 1000`` RBF centres and T = 2 s the barrier ILC's eta alone is 1000 x 2001 doubles, a
16 MB file that takes tens of milliseconds to write and fsync.  An inotify watch on the weights
directory sees the node's first write into its temporary file for trial 1, and the node's process
group gets SIGKILL at once.  Then:

* the kill landed inside the write: the dead node left its temporary file (named after its pid)
  and no ``trial_000001.weights.npz``; the temporary file is shorter than a complete one and, under
  a weights file's name, would be refused as truncated;
* a reader of the directory lists only trial 0's file and loads it; the restarted node removes the
  dead writer's temporary file, loads trial 0's file (checksum verified) and says so; that file is
  exactly the memory the offline controller has after trial 0;
* trial 1 (whose learning was being stored) is reported aborted by the restarted node and never
  learned; trial 2 equals the offline trial 2 of a controller that learned from trial 0 only, and
  its stored memory equals both that controller's and a replay of the node's own records.
"""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from kill_stack import (METRICS, DirectoryWatch, cut_off_by_the_restart, offline_without, publisher_gids,
                        request_after_kill, wait_for_replaced_publisher)
from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_contract import contract
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.replay import recorded_trial, replay_memory
from pam_core.ilc.weights_store import FILE_RE, TEMP_RE, WeightsError, WeightStore, expected_shapes, file_name
from pam_offline.config import load_config
from pam_offline.runner import build

pytestmark = pytest.mark.ros

RBF_M = 1000                   # the largest the barrier law accepts: 16 MB of eta per file at T = 2 s
TRIAL_TIMEOUT = 120.0          # lockstep, 2001 samples of 1000 centres each


def assert_same_memory(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_kill_9_during_the_weights_write_then_restart_resumes_from_the_last_complete_file(tmp_path, ros_domain_id,
                                                                                          ros_stack):
    cfg = load_config(None, controller="barrier", trials=3, seed=13, controller_params={"rbf_m": RBF_M})
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=False)
    params["ilc_node"]["auto_advance"] = False
    wdir = params["ilc_node"]["weights_dir"]
    final0, final1 = (os.path.join(wdir, file_name(k)) for k in (0, 1))
    _, ctrl, _ = build(cfg)
    learning, shapes = ctrl.learning_params(), expected_shapes(ctrl)
    stack = ros_stack(params)

    def begun(name: str) -> bool:
        """The temporary file holds its first bytes (it is written in a few large writes)."""
        try:
            return os.path.getsize(os.path.join(wdir, name)) > 0
        except FileNotFoundError:
            return True         # renamed already: kill anyway, the checks below say it came too late

    try:
        driver = stack.up("kill_during_write_test")
        procs = stack.procs
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries, TRIAL_TIMEOUT, procs)
        reader = WeightStore(wdir)          # another reader of the directory (opened with nothing to clean)
        writer = stack.node("ilc_node")
        before = publisher_gids(driver, contract.VALVE_COMMAND)
        with DirectoryWatch(wdir) as watch:
            assert driver.request_trial()["k"] == 1
            temp = watch.wait_for(lambda name: name.startswith(f".{file_name(1)}.tmp-") and begun(name),
                                  TRIAL_TIMEOUT, procs)
            assert temp is not None, "the node never began to write the weights of trial 1"
            stack.kill9("ilc_node")         # at once: the node is inside WeightStore.save of trial 1
        assert writer.proc.returncode == -9
        # the kill landed during the write: the dead writer's temporary file is there, trial 1's file is not
        assert sorted(os.listdir(wdir)) == sorted([file_name(0), temp])
        assert int(TEMP_RE.match(temp).group(1)) == writer.pid and not FILE_RE.match(temp)
        written, complete = os.path.getsize(os.path.join(wdir, temp)), os.path.getsize(final0)
        assert 0 < written < complete, f"{written} of {complete} bytes written: the kill missed the write"
        scratch = tmp_path / "scratch"      # half a file: under a weights file's name it would be refused
        scratch.mkdir()
        shutil.copy(os.path.join(wdir, temp), scratch / file_name(1))
        with pytest.raises(WeightsError, match="unreadable, truncated or corrupt"):
            WeightStore(str(scratch)).load(file_name(1))
        # no temporary file is taken for a weights file: a reader sees trial 0 only, and loads it
        assert reader.list() == [final0]
        assert reader.load_latest(controller="barrier", params=learning, shapes=shapes).k == 0
        # the restart: the dead writer's temporary file goes, trial 0's file is loaded
        ilc = stack.start("ilc_node")
        assert driver.spin_until(lambda: f"resumed from {final0} (next trial 1)" in ilc.log_text(),
                                 60.0, procs), ilc.log_text()
        assert sorted(os.listdir(wdir)) == [file_name(0)]
        driver.wait_for_graph(60.0, procs)
        # trial 1 was under way (its samples all run, its learning not stored): it ends aborted, not learned
        cut_off_by_the_restart(driver, 1, procs)
        wait_for_replaced_publisher(driver, contract.VALVE_COMMAND, before, procs)
        request_after_kill(driver, 2, procs)
        assert driver.spin_until(lambda: 2 in driver.summaries and 2 in driver.traces, TRIAL_TIMEOUT, procs)
        assert driver.spin_until(lambda: 0 in driver.traces, 10.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    assert sorted(os.listdir(wdir)) == [file_name(0), file_name(2)] and not os.path.exists(final1)
    # offline: a controller that learned from trial 0, skipped trial 1 (the plant spent its reset draw), ran 2
    expected, memories = offline_without(cfg, 3, cut_off={1})
    store = WeightStore(wdir)
    loaded = store.load(final0)                       # verifies the zip, the header and the sha256
    assert_same_memory(loaded.memory, memories[0])    # what the restarted node resumed from: trial 0's learning
    stored = store.load_latest(controller="barrier", params=learning, shapes=shapes)
    assert stored.k == 2
    assert_same_memory(stored.memory, memories[2])
    for k in (0, 2):
        assert driver.summaries[k]["status"] == "ok"
        for m in METRICS:
            assert driver.summaries[k][m] == pytest.approx(expected[k][m], rel=1e-9, abs=1e-12), (k, m)
    # and the node's own records of the trials that taught (0 and 2) replay to the stored memory
    trials = [recorded_trial(driver.summaries[k], driver.traces[k], cfg.spec) for k in (0, 2)]
    assert_same_memory(replay_memory("barrier", cfg.controller_params, cfg.spec, trials), stored.memory)

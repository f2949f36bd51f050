"""The weight store (pam_core.ilc.weights_store): round trip of real learned memory, atomicity under
crashes (simulated and SIGKILL of a real writer), refusal of truncated / corrupt / mismatched /
escaping / pickled files, a write that fails (the write layer's fault injection)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile

import numpy as np
import pytest

from pam_core import durable
from pam_core.ilc import weights_store
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.weights_store import TEMP_RE, WeightsError, WeightStore, expected_shapes, file_name
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial


def shapes_of(ctrl) -> dict:
    return {n: a.shape for n, a in ctrl.memory().items()}


def learned_barrier(trials: int = 1):
    """A barrier controller after ``trials`` real offline trials (the paper's setup)."""
    cfg = load_config(None, trials=trials)
    plant, ctrl, valves = build(cfg)
    results = [run_trial(cfg, plant, ctrl, valves, k) for k in range(trials)]
    assert all(r.status == "ok" for r in results)
    return cfg, ctrl, results


def save_trial(store, ctrl, k, **meta):
    return store.save(k=k, controller=ctrl.name, params=ctrl.learning_params(), memory=ctrl.memory(),
                      meta=meta)


@pytest.fixture(scope="module")
def barrier_after_one_trial():
    return learned_barrier(1)


def test_round_trip_restores_learning_so_the_next_trial_is_identical(tmp_path, barrier_after_one_trial):
    cfg, ctrl, results = barrier_after_one_trial
    store = WeightStore(tmp_path)
    path = save_trial(store, ctrl, 0, J=results[0].metrics["J"], status="ok")
    assert os.path.basename(path) == "trial_000000.weights.npz"
    assert store.list() == [path]

    fresh = make_controller(cfg.controller, cfg.controller_params, cfg.spec)
    rec = store.load_latest(controller=fresh.name, params=fresh.learning_params(), shapes=shapes_of(fresh))
    assert rec.k == 0 and rec.controller == "barrier" and rec.path == path
    assert rec.meta == {"J": results[0].metrics["J"], "status": "ok"}
    assert rec.params == ctrl.learning_params()
    assert rec.grid == cfg.spec.samples == 7001
    for name, a in ctrl.memory().items():
        assert rec.memory[name].dtype == np.float64
        np.testing.assert_array_equal(rec.memory[name], a)
    assert np.any(rec.memory["eta"] != 0.0)            # something was learned in trial 0
    fresh.load_memory(rec.memory, rec.k)

    # trial 1 from the restored memory equals trial 1 of the uninterrupted controller
    def trial_1(controller):
        plant, _, valves = build(cfg)
        plant.reset()                                    # consume trial 0's draw of x1(0)
        return run_trial(cfg, plant, controller, valves, 1)

    assert trial_1(fresh).metrics == trial_1(ctrl).metrics


def test_a_growing_memory_resumes_through_the_controllers_memory_shape(tmp_path):
    """barrier_rim learns one set of profiles per reference met: a fresh controller's memory()
    is empty, so the store checks each stored name against its memory_shape instead."""
    cfg = load_config(None, trials=2, controller="barrier_rim")
    plant, ctrl, valves = build(cfg)
    for k in range(2):                                     # the paper's pair: both references met
        assert run_trial(cfg, plant, ctrl, valves, k).status == "ok"
    store = WeightStore(tmp_path)
    save_trial(store, ctrl, 1)
    fresh = make_controller("barrier_rim", cfg.controller_params, cfg.spec)
    assert fresh.memory() == {}
    with pytest.raises(WeightsError, match="the controller learns"):
        store.load_latest(controller="barrier_rim", params=fresh.learning_params(), shapes=shapes_of(fresh))
    rec = store.load_latest(controller="barrier_rim", params=fresh.learning_params(), shapes=expected_shapes(fresh))
    assert sorted(rec.memory) == sorted(ctrl.memory()) and len(rec.memory) >= 8
    fresh.load_memory(rec.memory, rec.k)

    def trial_2(controller):
        plant, _, valves = build(cfg)
        plant.reset(), plant.reset()                       # trials 0 and 1 drew their x1(0)
        return run_trial(cfg, plant, controller, valves, 2)

    assert trial_2(fresh).metrics == trial_2(ctrl).metrics
    other_grid = make_controller("barrier_rim", cfg.controller_params, TrialSpec(T=3.0))
    with pytest.raises(WeightsError, match="other grid"):
        store.load_latest(controller="barrier_rim", params=other_grid.learning_params(),
                          shapes=expected_shapes(other_grid))


def test_memory_is_copied_at_save_time(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    memory = ctrl.memory()
    path = store.save(k=3, controller="barrier", params=ctrl.learning_params(), memory=memory)
    memory["varpi"][:] = 123.0
    assert not np.any(store.load(path).memory["varpi"] == 123.0)


def test_temp_file_written_but_never_renamed_is_ignored_and_cleaned(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    save_trial(store, ctrl, 0)
    p1 = save_trial(store, ctrl, 1)
    # the crash: trial 2 written completely to its temporary file (the write layer's name), the rename
    # never happens
    tmp = durable.temp_path(os.path.join(store.directory, file_name(2)))
    other = {n: a + 1.0 for n, a in ctrl.memory().items()}
    with open(tmp, "wb") as fh:
        np.savez(fh, **store._entries(2, "barrier", ctrl.learning_params(), other, {}))
    assert int(TEMP_RE.match(os.path.basename(tmp)).group(1)) == os.getpid() and os.path.exists(tmp)
    assert store.list()[-1] == p1                        # readers never see the temporary file

    reopened = WeightStore(tmp_path)                      # what a restarted node does
    assert reopened.removed_temps == [tmp] and not os.path.exists(tmp)
    rec = reopened.load_latest(controller="barrier", params=ctrl.learning_params(), shapes=shapes_of(ctrl))
    assert rec.k == 1
    np.testing.assert_array_equal(rec.memory["eta"], ctrl.memory()["eta"])



@pytest.mark.parametrize("code", ["ENOSPC", "EIO"])
def test_a_save_that_cannot_be_written_raises_write_failed_naming_the_file_and_leaves_the_directory_as_it_was(
        tmp_path, barrier_after_one_trial, code):
    import errno

    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    p0 = save_trial(store, ctrl, 0)
    before = {e: (tmp_path / e).read_bytes() for e in os.listdir(tmp_path)}
    with durable.inject("*/trial_000001.weights.npz", getattr(errno, code)):
        with pytest.raises(durable.WriteFailed) as failed:
            save_trial(store, ctrl, 1)
    final = os.path.join(store.directory, file_name(1))
    assert failed.value.path == final and failed.value.errno == getattr(errno, code)
    assert str(failed.value) == f"cannot write {final}: {os.strerror(getattr(errno, code))}"
    # no temporary file, no half file: the directory holds exactly what it held
    assert {e: (tmp_path / e).read_bytes() for e in os.listdir(tmp_path)} == before
    assert store.list() == [p0]
    assert save_trial(store, ctrl, 1) == final          # the disk has room again: the same store writes on


def test_a_temporary_file_of_a_save_under_way_in_this_process_is_never_cleaned(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    seen = []

    def reopen_inside_the_write(fh):
        # a second store opened on the directory while this process's save is between its
        # temporary file and the rename: that temporary file stays
        temps = [e for e in os.listdir(tmp_path) if TEMP_RE.match(e)]
        seen.append((temps, WeightStore(tmp_path).removed_temps))
        np.savez(fh, **store._entries(0, "barrier", ctrl.learning_params(), ctrl.memory(), {}))

    final = os.path.join(store.directory, file_name(0))
    weights_store._IN_FLIGHT.add(final)
    try:
        durable.write_atomic(final, reopen_inside_the_write)
    finally:
        weights_store._IN_FLIGHT.discard(final)
    (temps, removed), = seen
    assert len(temps) == 1 and temps[0].startswith(f".{file_name(0)}.tmp-{os.getpid()}-") and removed == []
    assert store.load(final).k == 0

WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from pam_core.ilc.weights_store import WeightStore
    store = WeightStore(sys.argv[1])
    params = {"gamma_1": 5.0, "T": 7.0}
    shapes = {"eta": (5, 100001), "varpi": (100001,)}
    last = store.load_latest(controller="barrier", params=params, shapes=shapes)
    start = 0 if last is None else last.k + 1          # resume after the last stored trial
    for k in range(start, start + 100000):
        # big enough that a write takes a while; the content tells which trial wrote it
        memory = {"eta": np.full((5, 100001), float(k)), "varpi": np.arange(100001.0) + k}
        print("saving", k, flush=True)
        store.save(k=k, controller="barrier", params=params, memory=memory, meta={"k": k})
        print("saved", k, flush=True)
""")


def wait_for_temporary_file(directory, proc, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not any(".tmp-" in e for e in os.listdir(directory)):
        assert proc.poll() is None and time.monotonic() < deadline, "the writer never started a write"


@pytest.mark.ros
def test_sigkill_of_a_writer_in_the_middle_of_saves_leaves_the_last_complete_trial(tmp_path):
    params = {"gamma_1": 5.0, "T": 7.0}
    shapes = {"eta": (5, 100001), "varpi": (100001,)}
    temps_left = 0
    newest = -1                                          # k of the newest stored trial (-1: none)
    # kill at the n-th "saving" (the writer is inside save()) or the n-th "saved" (between saves)
    rounds = (("saving", 1), ("saved", 2), ("saving", 4), ("saved", 1), ("saving", 3), ("saving", 2))
    for event, count in rounds:
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE,
                                text=True, start_new_session=True)
        try:
            reported, seen = [], 0
            for line in proc.stdout:                   # wait for the n-th event, then kill -9
                what, k = line.split()
                if what == "saved":
                    reported.append(int(k))
                if what == event:
                    seen += 1
                    if seen == count:
                        if event == "saving":          # inside save(): kill once its temp file exists
                            wait_for_temporary_file(tmp_path, proc)
                        os.killpg(proc.pid, signal.SIGKILL)
                        break
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            # the saves it reported before the kill, read after it too: a loaded host may read the lines
            # several saves behind the writer
            reported += [int(k) for what, k in map(str.split, proc.stdout) if what == "saved"]
            proc.stdout.close()
        assert proc.returncode == -signal.SIGKILL
        temps_left += sum(1 for e in os.listdir(tmp_path) if ".tmp-" in e)
        store = WeightStore(tmp_path)                 # the restart: stale temporaries go
        assert not any(".tmp-" in e for e in os.listdir(tmp_path))
        rec = store.load_latest(controller="barrier", params=params, shapes=shapes)
        # the newest file is the last save the writer reported (or the one after it, when the
        # kill came between its rename and its print), complete and consistent
        base = reported[-1] if reported else newest
        assert rec is not None or base == -1
        newest = -1 if rec is None else rec.k
        assert newest in (base, base + 1)
        if rec is not None:
            np.testing.assert_array_equal(rec.memory["eta"], np.full((5, 100001), float(rec.k)))
            np.testing.assert_array_equal(rec.memory["varpi"], np.arange(100001.0) + rec.k)
        # every restart resumed where the last stopped: trials 0..newest, each complete
        assert [store.load(p).k for p in store.list()] == list(range(newest + 1))
    assert newest + 1 >= 0 + 2 + 3 + 1 + 2 + 1          # at least the saves reported complete
    assert temps_left >= 1, "no kill landed during a write: the test did not exercise a crash mid-save"


def test_truncated_newest_file_is_refused_naming_the_older_valid_file(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    p0 = save_trial(store, ctrl, 0)
    p1 = save_trial(store, ctrl, 1)
    size = os.path.getsize(p1)
    with open(p1, "r+b") as fh:
        fh.truncate(size // 2)
    with pytest.raises(WeightsError, match="truncated or corrupt") as err:
        store.load(p1)
    assert p1 in str(err.value)
    with pytest.raises(WeightsError) as err:
        store.load_latest(controller="barrier", params=ctrl.learning_params(), shapes=shapes_of(ctrl))
    msg = str(err.value)
    assert p1 in msg and f"newest valid older file is {p0} (trial 0)" in msg
    assert os.path.getsize(p1) == size // 2               # nothing reset or deleted behind the operator


def test_empty_file_is_refused(tmp_path):
    store = WeightStore(tmp_path)
    open(os.path.join(tmp_path, file_name(0)), "wb").close()
    with pytest.raises(WeightsError, match="trial_000000.weights.npz"):
        store.load_latest(controller="barrier", params={}, shapes={})


def test_flipped_byte_in_the_array_data_is_refused(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    path = save_trial(store, ctrl, 0)
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("memory.eta.npy")
    with open(path, "r+b") as fh:                       # a byte in the middle of eta's data
        where = info.header_offset + info.compress_size // 2
        fh.seek(where)
        b = fh.read(1)
        fh.seek(where)
        fh.write(bytes([b[0] ^ 0x5A]))
    with pytest.raises(WeightsError) as err:
        store.load(path)
    assert path in str(err.value)


def test_consistent_zip_with_altered_arrays_fails_the_sha256_checksum(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    path = save_trial(store, ctrl, 0)
    with np.load(path, allow_pickle=False) as z:
        entries = {n: z[n] for n in z.files}
    entries["memory.varpi"] = entries["memory.varpi"].copy()
    entries["memory.varpi"][100] += 1e-9                # a valid zip, the header untouched
    with open(path, "wb") as fh:
        np.savez(fh, **entries)
    with pytest.raises(WeightsError, match="checksum mismatch") as err:
        store.load(path)
    assert path in str(err.value)


@pytest.mark.parametrize("what, make, expected", [
    ("controller", lambda: make_controller("pd_ilc", {}, TrialSpec()), "learned by controller 'barrier', this is 'pd_ilc'"),
    ("gains", lambda: make_controller("barrier", {"gamma_1": 6.0}, TrialSpec()), "gamma_1: file 5.0, now 6.0"),
    ("grid", lambda: make_controller("barrier", {}, TrialSpec(T=3.0)), "other grid (epsN: file (7001,), controller (3001,)"),
    ("centres", lambda: make_controller("barrier", {"rbf_m": 7}, TrialSpec()), "other grid (eta: file (5, 7001), controller (7, 7001))"),
])
def test_mismatched_file_is_refused_naming_file_and_mismatch(tmp_path, barrier_after_one_trial, what, make, expected):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    path = save_trial(store, ctrl, 0)
    other = make()
    with pytest.raises(WeightsError) as err:
        store.load_latest(controller=other.name, params=other.learning_params(), shapes=shapes_of(other))
    msg = str(err.value)
    assert path in msg and expected in msg, msg
    assert "no older file in the directory would load either" in msg


def test_non_learning_parameter_does_not_block_resuming(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    save_trial(store, ctrl, 0)
    other = make_controller("barrier", {"guard_margin": 0.1}, TrialSpec())   # learning=False
    rec = store.load_latest(controller="barrier", params=other.learning_params(), shapes=shapes_of(other))
    assert rec.k == 0


def test_paths_escaping_the_directory_are_refused(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    inside = tmp_path / "weights"
    store = WeightStore(inside)
    outside = WeightStore(tmp_path / "elsewhere")
    foreign = save_trial(outside, ctrl, 0)
    for bad in ("../elsewhere/" + file_name(0), foreign, "sub/../../elsewhere/" + file_name(0)):
        with pytest.raises(WeightsError, match="outside the weights directory"):
            store.load(bad)
    os.symlink(foreign, inside / file_name(5))          # a link inside that points outside
    with pytest.raises(WeightsError, match="outside the weights directory"):
        store.load(file_name(5))
    with pytest.raises(WeightsError, match="not a weights file name"):
        store.load("summary.json")
    saved = save_trial(store, ctrl, 1)
    assert store.load(file_name(1)).path == saved       # a plain name inside is fine


@pytest.mark.parametrize("memory_name", ["../eta", "eta/x", "", "et a", "e\u00e9"])
def test_memory_names_outside_the_allowed_set_are_refused(tmp_path, memory_name):
    store = WeightStore(tmp_path)
    with pytest.raises(WeightsError, match="memory name"):
        store.save(k=0, controller="barrier", params={}, memory={memory_name: np.zeros(3)})
    with pytest.raises(WeightsError, match="controller name"):
        store.save(k=0, controller="../barrier", params={}, memory={"eta": np.zeros(3)})
    assert store.list() == [] and os.listdir(tmp_path) == []


def test_non_finite_memory_is_never_stored(tmp_path):
    store = WeightStore(tmp_path)
    with pytest.raises(WeightsError, match="non-finite"):
        store.save(k=0, controller="barrier", params={}, memory={"eta": np.array([0.0, np.nan])})
    assert os.listdir(tmp_path) == []


def test_pickled_object_arrays_are_refused_and_never_unpickled(tmp_path, barrier_after_one_trial):
    _, ctrl, _ = barrier_after_one_trial
    store = WeightStore(tmp_path)
    path = save_trial(store, ctrl, 0)
    marker = tmp_path / "unpickled"

    class Payload:                                       # unpickling it would create ``marker``
        def __reduce__(self):
            return (open, (str(marker), "w"))

    with np.load(path, allow_pickle=False) as z:
        entries = {n: z[n] for n in z.files}
    entries["memory.eta"] = np.array([Payload()], dtype=object)
    with open(path, "wb") as fh:
        np.savez(fh, **entries)                          # numpy pickles object arrays
    with pytest.raises(WeightsError, match="allow_pickle=False") as err:
        store.load(path)
    assert path in str(err.value)
    assert not marker.exists()


def test_keep_prunes_the_oldest_files(tmp_path):
    store = WeightStore(tmp_path, keep=2)
    for k in range(5):
        store.save(k=k, controller="pid", params={}, memory={})
    assert [os.path.basename(p) for p in store.list()] == [file_name(3), file_name(4)]
    rec = store.load_latest(controller="pid", params={}, shapes={})
    assert rec.k == 4 and rec.memory == {} and rec.grid is None
    with pytest.raises(ValueError):
        WeightStore(tmp_path, keep=0)


def test_empty_directory_gives_none(tmp_path):
    assert WeightStore(tmp_path / "new").load_latest(controller="barrier", params={}, shapes={}) is None

"""One owner per weights directory (pam_core.ilc.weights_store.WeightStore.acquire): a second owner is
refused at once naming the holder (pid, host, since when), the lock is free again after the owner
closes or dies (a killed child process), it puts nothing in the directory that a listing, a load or
an archive could take for weights, and readers need no lock."""
from __future__ import annotations

import multiprocessing
import os
import signal
import socket

import pytest

from pam_core.ilc.weights_store import WeightsError, WeightsInUse, WeightStore, file_name, lock_holder


def save(store, k):
    return store.save(k, "barrier", {"g": 1.0}, {"eta": [float(k), 1.0]})


def test_a_second_owner_is_refused_in_one_line_naming_the_holders_pid_host_and_start(tmp_path):
    first = WeightStore(tmp_path).acquire()
    assert first.owned
    with pytest.raises(WeightsInUse) as refused:
        WeightStore(tmp_path).acquire()
    text = str(refused.value)
    assert text.startswith(f"{os.path.realpath(tmp_path)}: in use by pid {os.getpid()} (")
    assert f", this process) on host {socket.gethostname()} since 20" in text
    assert text.endswith("Z; one owner per weights directory: stop that one, or choose another weights directory")
    assert "\n" not in text and isinstance(refused.value, WeightsError)
    assert first.owned                                   # the refusal took nothing from the owner


def test_after_the_owner_closes_another_store_takes_the_directory(tmp_path):
    first = WeightStore(tmp_path).acquire()
    first.close()
    assert not first.owned
    with WeightStore(tmp_path) as second:                # the context manager: owner inside, released after
        assert second.owned
        with pytest.raises(WeightsInUse):
            first.acquire()
    assert not second.owned
    assert WeightStore(tmp_path).acquire().owned


def hold_until_killed(directory, ready):
    store = WeightStore(directory).acquire()
    ready.send(os.getpid())
    while store.owned:
        signal.pause()


def test_the_lock_of_a_killed_owner_is_free_at_once_and_was_held_until_then(tmp_path):
    fork = multiprocessing.get_context("fork")
    mine, theirs = fork.Pipe()
    child = fork.Process(target=hold_until_killed, args=(str(tmp_path), theirs))
    child.start()
    try:
        assert mine.poll(30), "the child never took the lock"
        pid = mine.recv()
        with pytest.raises(WeightsInUse, match=f"in use by pid {pid} \\(.*\\) on host {socket.gethostname()} since "):
            WeightStore(tmp_path).acquire()
        os.kill(pid, signal.SIGKILL)
    finally:
        child.kill()
        child.join(30)
    assert child.exitcode == -signal.SIGKILL
    assert WeightStore(tmp_path).acquire().owned         # kill -9 leaves nothing that blocks


def test_the_lock_puts_nothing_in_the_directory_to_list_load_or_archive(tmp_path):
    writer = WeightStore(tmp_path)
    paths = [save(writer, k) for k in (0, 1)]
    before = sorted(os.listdir(tmp_path))
    owner = WeightStore(tmp_path).acquire()
    assert sorted(os.listdir(tmp_path)) == before == [file_name(0), file_name(1)]
    assert owner.list() == paths
    assert owner.load_latest("barrier", {"g": 1.0}, {"eta": (2,)}).k == 1
    archive = owner.start_fresh(archive=True)            # moves the weights files, and only those
    assert sorted(os.listdir(archive)) == [file_name(0), file_name(1)]
    assert [e for e in os.listdir(tmp_path) if not e.startswith("archive-")] == []
    assert owner.owned and save(owner, 0) == paths[0]    # the archive moved no lock: still the one owner
    with pytest.raises(WeightsInUse):
        WeightStore(tmp_path).acquire()


def test_readers_of_an_owned_directory_need_no_lock(tmp_path):
    owner = WeightStore(tmp_path).acquire()
    path = save(owner, 0)
    for reader in (WeightStore(tmp_path, writable=False), WeightStore(tmp_path)):
        assert reader.list() == [path] and reader.load(path).k == 0 and not reader.owned
    assert owner.owned


def test_the_holder_named_is_the_process_whose_lock_the_kernel_holds(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    elsewhere = WeightStore(other).acquire()             # another directory's lock is not this one's holder
    assert elsewhere.owned
    assert lock_holder(str(tmp_path)).startswith("another process (gone from the lock table")
    held = WeightStore(tmp_path).acquire()
    assert lock_holder(str(tmp_path)).startswith(f"pid {os.getpid()} (")
    held.close()
    assert lock_holder(str(tmp_path)).startswith("another process (gone from the lock table")

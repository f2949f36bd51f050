"""The write layer (pam_core.durable): whole files or none, one-line failures, injected faults."""
import errno
import os

import pytest

from pam_core import durable


def test_write_atomic_replaces_the_file_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    durable.write_atomic(path, "old")
    durable.write_atomic(path, b"new")
    assert path.read_text() == "new"
    assert os.listdir(tmp_path) == ["a.json"]


def test_write_atomic_takes_a_writer_given_the_binary_handle(tmp_path):
    path = tmp_path / "b.bin"
    durable.write_atomic(path, lambda fh: fh.write(b"\x00\x01"))
    assert path.read_bytes() == b"\x00\x01"


def test_an_injected_failure_keeps_the_old_file_removes_the_temporary_and_names_the_path(tmp_path):
    path = tmp_path / "summary.json"
    durable.write_atomic(path, "trials 0..1")
    with durable.inject("*/summary.json", errno.ENOSPC):
        with pytest.raises(durable.WriteFailed) as info:
            durable.write_atomic(path, "trials 0..2")
    assert path.read_text() == "trials 0..1"
    assert os.listdir(tmp_path) == ["summary.json"]
    assert info.value.errno == errno.ENOSPC
    assert str(info.value) == f"cannot write {path}: No space left on device"
    assert isinstance(info.value, OSError)


def test_a_writer_that_raises_oserror_midway_leaves_nothing_half_written(tmp_path):
    path = tmp_path / "trace.npz"

    def half(fh):
        fh.write(b"half")
        raise OSError(errno.EIO, "Input/output error")
    with pytest.raises(durable.WriteFailed, match="Input/output error"):
        durable.write_atomic(path, half)
    assert os.listdir(tmp_path) == []


def test_a_rule_with_a_count_fails_exactly_that_write_or_that_one_onward():
    once, onward = durable.parse_faults("*/x#2=EIO; */y#2+")
    assert [once.hits("/d/x") for _ in range(4)] == [False, True, False, False]
    assert [onward.hits("/d/y") for _ in range(4)] == [False, True, True, True]
    assert once.errno == errno.EIO and onward.errno == errno.ENOSPC
    assert not once.hits("/d/z")


@pytest.mark.parametrize("text", ["#2", "*/x#0", "*/x#a", "*/x=ENOTANERRNO"])
def test_a_fault_rule_that_is_not_one_is_refused_naming_it(text):
    with pytest.raises(ValueError, match="not a rule"):
        durable.parse_faults(text)


def test_a_stream_keeps_what_was_written_before_a_failed_write(tmp_path):
    path = tmp_path / "node.log"
    with durable.open_stream(path) as log:
        log.write("line 1\n")
        with durable.inject("*/node.log"):
            with pytest.raises(durable.WriteFailed):
                log.write("line 2\n")
    assert path.read_text() == "line 1\n"


def test_the_write_log_lists_every_write_started(tmp_path, monkeypatch):
    log = tmp_path / "writes.log"
    monkeypatch.setenv(durable.WRITE_LOG_ENV, str(log))
    durable.write_atomic(tmp_path / "one", "1")
    durable.open_stream(tmp_path / "two").close()
    assert [line.split(" ", 1)[1] for line in log.read_text().splitlines()] == \
        [str(tmp_path / "one"), str(tmp_path / "two")]

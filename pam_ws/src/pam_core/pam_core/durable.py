"""The write layer: every file pam_ws writes is whole or absent, and a write that fails names its path.

:func:`write_atomic` writes a temporary file beside the target, flushes and fsyncs it, renames it over
the target and fsyncs the folder: a reader (or a restart after a crash or a full disk) sees the old
file or the new one, never an empty or half one.  On any ``OSError`` the temporary file is removed,
the old file is left as it was, and :class:`WriteFailed` is raised: an ``OSError`` with the same
``errno`` whose text is one line, ``cannot write <path>: <cause>``.  :func:`open_stream` is the same
seam for a file written piece by piece (a node's log).

**Fault injection** (tests, without root or a small filesystem): the environment variable
``PAM_WRITE_FAULTS`` holds rules separated by ``;``, each ``<glob>[#<n>[+]][=<ERRNO>]``:

- ``*/summary.json#3=ENOSPC``: the 3rd write whose path matches the glob fails with ``ENOSPC``;
- ``*/summary.json#3+=EIO``: the 3rd and every later one fails;
- ``*/weights/*``: every matching write fails (``ENOSPC`` unless named).

A rule counts the writes of its own process.  :func:`inject` sets a rule inside a test's process
(a context manager).  ``PAM_WRITE_LOG=<file>`` appends ``<pid> <path>`` for every write started, so a
test can list the write sites of a whole run and then fail each one in turn.
"""
from __future__ import annotations

import contextlib
import errno as errno_codes
import fnmatch
import os
import secrets
from dataclasses import dataclass, field
from typing import Callable, Union

FAULTS_ENV = "PAM_WRITE_FAULTS"
EXIT_WRITE_FAILED = 4     # the exit status of every pam_ws command that stopped because a write failed
WRITE_LOG_ENV = "PAM_WRITE_LOG"

Payload = Union[bytes, str, Callable]


class WriteFailed(OSError):
    """A write that did not happen: ``path`` is the file it was for, ``cause`` the ``OSError``."""

    def __init__(self, path: str, cause: OSError):
        super().__init__(cause.errno, cause.strerror or str(cause), path)
        self.path = path
        self.cause = cause

    def __str__(self) -> str:
        reason = self.cause.strerror or str(self.cause)
        return f"cannot write {self.path}: {reason}"


@dataclass
class FaultRule:
    """One injected failure: writes to paths matching ``glob``, the ``nth`` one (1-based; every one
    when None), and every later one too when ``onward``."""
    glob: str
    errno: int = errno_codes.ENOSPC
    nth: int | None = None
    onward: bool = False
    seen: int = field(default=0, compare=False)

    def hits(self, path: str) -> bool:
        if not fnmatch.fnmatch(path, self.glob):
            return False
        self.seen += 1
        if self.nth is None:
            return True
        return self.seen == self.nth or (self.onward and self.seen > self.nth)


def parse_faults(text: str) -> list[FaultRule]:
    """Rules of ``PAM_WRITE_FAULTS`` (module docstring); ValueError naming a rule that is not one."""
    rules = []
    for item in filter(None, (part.strip() for part in text.split(";"))):
        glob, _, code = item.partition("=")
        glob, _, count = glob.partition("#")
        number = getattr(errno_codes, code.strip() or "ENOSPC", None)
        onward = count.endswith("+")
        count = count.rstrip("+")
        if not glob or not isinstance(number, int) or (count and not count.isdigit()) or count == "0":
            raise ValueError(f"{FAULTS_ENV}: not a rule: {item[:80]!r} "
                             f"(<glob>[#<n>[+]][=<ERRNO>], e.g. */summary.json#2=ENOSPC)")
        rules.append(FaultRule(glob, number, int(count) if count else None, onward))
    return rules


_env_rules: list[FaultRule] | None = None
_injected: list[FaultRule] = []


def _rules() -> list[FaultRule]:
    global _env_rules
    if _env_rules is None:
        _env_rules = parse_faults(os.environ.get(FAULTS_ENV, ""))
    return _env_rules + _injected


@contextlib.contextmanager
def inject(glob: str, errno: int = errno_codes.ENOSPC, nth: int | None = None, onward: bool = False):
    """Fail writes to paths matching ``glob`` inside the block (see :class:`FaultRule`)."""
    rule = FaultRule(glob, errno, nth, onward)
    _injected.append(rule)
    try:
        yield rule
    finally:
        _injected.remove(rule)


def _note(path: str) -> None:
    log = os.environ.get(WRITE_LOG_ENV)
    if log:
        fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, f"{os.getpid()} {path}\n".encode())
        finally:
            os.close(fd)


def check(path: str) -> None:
    """The fault-injection point of one write to ``path``: raises the injected ``OSError``."""
    for rule in _rules():
        if rule.hits(path):
            raise OSError(rule.errno, os.strerror(rule.errno), path)


def _fsync_folder(folder: str) -> None:
    try:
        fd = os.open(folder or ".", os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass                    # some filesystems cannot fsync a folder; the rename is done
    finally:
        os.close(fd)


def temp_path(path: str) -> str:
    """The temporary file beside ``path`` that :func:`write_atomic` writes first."""
    folder, name = os.path.split(path)
    return os.path.join(folder, f".{name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def write_atomic(path: str, payload: Payload, mode: int = 0o644) -> str:
    """Write ``payload`` (bytes, text as UTF-8, or a callable given the binary file handle) to
    ``path`` whole, or raise :class:`WriteFailed` leaving the old ``path`` as it was."""
    path = os.fspath(path)
    _note(path)
    tmp = temp_path(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        with os.fdopen(fd, "wb") as fh:
            check(path)
            if callable(payload):
                payload(fh)
            else:
                fh.write(payload.encode() if isinstance(payload, str) else payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise exc if isinstance(exc, WriteFailed) else WriteFailed(path, exc) from exc
    except BaseException:           # (a KeyboardInterrupt from a signal handler): no temporary file left
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_folder(os.path.dirname(path))
    return path


class Stream:
    """A text file written piece by piece (a log) through the seam: every :meth:`write` may fail
    with :class:`WriteFailed`; what was written before stays."""

    def __init__(self, path: str, append: bool = False):
        self.path = os.fspath(path)
        _note(self.path)
        try:
            check(self.path)
            self._fh = open(self.path, "a" if append else "w", encoding="utf-8")
        except OSError as exc:
            raise WriteFailed(self.path, exc) from exc

    def write(self, text: str) -> int:
        try:
            check(self.path)
            count = self._fh.write(text)
            self._fh.flush()
            return count
        except OSError as exc:
            raise WriteFailed(self.path, exc) from exc

    def fileno(self) -> int:
        return self._fh.fileno()

    def flush(self) -> None:
        try:
            self._fh.flush()
        except OSError as exc:
            raise WriteFailed(self.path, exc) from exc

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_stream(path: str, append: bool = False) -> Stream:
    """A :class:`Stream` on ``path`` (truncated, or appended to)."""
    return Stream(path, append)


def make_folder(path: str) -> str:
    """``path`` made (with its parents) if need be; an ``OSError`` comes out as
    :class:`WriteFailed` naming it, as every failed write does."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise WriteFailed(os.fspath(path), exc) from exc
    return path

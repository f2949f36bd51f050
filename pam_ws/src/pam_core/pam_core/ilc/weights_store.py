"""The weight store: what a learning controller learned in trial k, one file per trial (no ROS).

The ILC laws carry profiles from trial to trial (eta, varpi, epsN of (43)-(45); u_ff of (76)).
Losing them loses every trial before; loading the wrong ones (another grid, another controller,
other gains) teaches nonsense.  So:

* one file per completed trial, ``trial_<k:06d>.weights.npz`` in one directory; older files are
  kept (``keep`` prunes the oldest when given);
* a file is written through the write layer (pam_core.durable.write_atomic): to a temporary
  file in the same directory (``durable.temp_path``: ``.<name>.tmp-<pid>-<random>``), fsync'ed,
  renamed over its final name (atomic on POSIX), then the directory is fsync'ed: after a crash at
  any moment a reader sees the previous state or the new one, never half a file.  A write that
  fails (a full disk, an I/O error, a fault injected by ``PAM_WRITE_FAULTS``) raises
  ``durable.WriteFailed`` (an ``OSError``: ``cannot write <path>: <cause>``), its temporary file
  removed and the files before it untouched;
* the format is a plain ``.npz`` (zip of ``.npy``) read with ``np.load(allow_pickle=False)``:
  a JSON header (entry ``header``, UTF-8 bytes as uint8) and one entry ``memory.<name>`` per
  array.  The header holds the format name and version, k, the controller, the learning
  parameters, each array's shape and dtype, the grid size (samples per trial), a sha256 of the
  array bytes, the creation time and the caller's ``meta``;
* a truncated, corrupt or mismatched file raises :class:`WeightsError` naming the file and what
  is wrong; nothing is ever silently reset.  When the newest file is bad, ``load_latest``
  raises and names the newest older file that would load, so the operator decides;
* paths are resolved and confined to the directory; memory and controller names are limited
  to ``[A-Za-z0-9_.-]``;
* temporary files left by a crashed writer (``TEMP_RE``: durable.temp_path's names of weights
  files, and probe files) are ignored by readers and removed by the next store opened on the
  directory, but for those of this process's saves under way;
* one owner per directory: a long-lived writer (the ILC node) takes the directory's lock with
  :meth:`WeightStore.acquire` (an exclusive ``flock`` on the directory itself, held until
  :meth:`WeightStore.close` or the process ends, so a killed owner leaves nothing that blocks);
  a second owner is refused at once with :class:`WeightsInUse` naming the holder's pid, command,
  host and start time, read from the kernel's lock table (``/proc/locks``).  The lock puts no
  file in the directory.  Readers (a check, an inspection) need no lock;
* every file records the run it belongs to (``run``: a learning history, from a fresh start on
  through every resume).  ``load_latest`` never crosses runs (a directory holding files of two
  runs is refused), ``save`` never writes into another run's directory, and a fresh start on a
  directory holding weights is refused unless asked for with ``archive=True``: the old files
  are then moved to ``archive-<run>/`` inside the directory, never deleted;
* the directory is checked writable when the store opens (a probe file written, fsync'ed,
  removed); a file is read only when it is a regular file (a FIFO never blocks the reader),
  no larger than ``max_bytes``, with a zip directory of the expected entries whose sizes fit
  the budget, and ``.npy`` headers whose dtypes and shapes match the JSON header (and the
  controller's, when given) before any array is allocated.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import secrets
import socket
import stat
import struct
import time
import weakref
import zipfile
import zlib
from dataclasses import dataclass, field

import numpy as np

from pam_core import durable
from pam_core.params import quote

FORMAT = "pam_ilc.weights"
VERSION = 2                   # 2: the header records the run; version 1 files (no run) still load
READ_VERSIONS = (1, 2)
HEADER_KEY = "header"
ARRAY_PREFIX = "memory."
NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")
FILE_RE = re.compile(r"^trial_(\d{6,})\.weights\.npz$")
# a temporary file: durable.temp_path of a weights file (".<name>.tmp-<pid>-<hex>"), or a probe file
TEMP_RE = re.compile(r"^\.(?:trial_\d{6,}\.weights\.npz\.tmp|probe)-(\d+)-[0-9a-f]+$")     # group 1: the pid
RUN_RE = re.compile(r"^[0-9A-Za-z_.-]{1,64}$")
MAX_BYTES = 1 << 30           # default budget of one file: on disk and unpacked (1 GiB)
MAX_HEADER_BYTES = 1 << 24    # the JSON header entry (16 MiB)
MAX_ENTRIES = 1001            # header + up to 1000 arrays
ARRAY_KINDS = "fiub"          # float, signed/unsigned integer, bool: nothing needing pickle

# the weights files this process is saving right now: their temporary files are never cleaned
# from under the save
_IN_FLIGHT: set[str] = set()


class WeightsError(Exception):
    """A weights file cannot be used: unreadable, corrupt, or not for this controller."""


class WeightsInUse(WeightsError):
    """The weights directory has an owner already (another process, or another store here)."""


@dataclass
class WeightsRecord:
    k: int
    controller: str
    params: dict
    memory: dict
    meta: dict
    path: str
    created: str = ""
    grid: int | None = None
    version: int = VERSION
    shapes: dict = field(default_factory=dict)
    run: str | None = None        # None: a version 1 file (written before runs were recorded)


def new_run_id() -> str:
    """A run's name: UTC start time and a random tag, e.g. ``20261215T021500Z-3f9a1c``."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + secrets.token_hex(3)


def file_name(k: int) -> str:
    return f"trial_{k:06d}.weights.npz"


def memory_checksum(memory: dict) -> str:
    """sha256 over the arrays in name order: name, dtype, shape, then the C-order bytes."""
    h = hashlib.sha256()
    for name in sorted(memory):
        a = np.ascontiguousarray(memory[name])
        h.update(name.encode())
        h.update(b"\0" + a.dtype.str.encode() + b"\0" + repr(tuple(a.shape)).encode() + b"\0")
        h.update(a.tobytes())
    return h.hexdigest()


def _grid_size(memory: dict) -> int | None:
    """Samples per trial: the last axis every learned profile shares (None without arrays, or
    when they share none; the shapes themselves are always stored and checked)."""
    lengths = {a.shape[-1] for a in memory.values() if a.ndim >= 1}
    return lengths.pop() if len(lengths) == 1 else None


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fsync_dir(directory: str) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def probe_writable(directory: str) -> None:
    """Write, fsync and remove a probe file in ``directory`` (OSError when it takes none)."""
    probe = os.path.join(directory, f".probe-{os.getpid()}-{secrets.token_hex(4)}")
    fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        os.write(fd, b"pam probe\n")
        os.fsync(fd)
    finally:
        os.close(fd)
    os.unlink(probe)
    _fsync_dir(directory)


def _process_start(pid: int) -> str:
    """When process ``pid`` started (UTC), from /proc (boot time + its start in clock ticks)."""
    with open(f"/proc/{pid}/stat") as fh:
        ticks = int(fh.read().rsplit(")", 1)[1].split()[19])       # field 22: starttime
    with open("/proc/stat") as fh:
        boot = next(int(line.split()[1]) for line in fh if line.startswith("btime "))
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(boot + ticks / os.sysconf("SC_CLK_TCK")))


def lock_holder(directory: str) -> str:
    """Who holds the owner's lock of ``directory``: "pid P (command) on host H since T", read from
    the kernel's lock table (a flock conflict is local: the holder runs on this host)."""
    try:
        st = os.stat(directory)
        want = (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
        with open("/proc/locks") as fh:
            rows = [line.split() for line in fh if "->" not in line]     # "->": a waiter, not a holder
    except OSError as exc:
        return f"another process (the directory or the lock table cannot be read: {exc.strerror or exc})"
    for row in rows:
        if len(row) < 6 or row[1] != "FLOCK":
            continue
        major, minor, inode = row[5].split(":")
        if (int(major, 16), int(minor, 16), int(inode)) != want:
            continue
        pid = int(row[4])
        try:
            with open(f"/proc/{pid}/comm") as fh:
                command = fh.read().strip()
            since = _process_start(pid)
        except (OSError, ValueError, IndexError, StopIteration):
            command, since = "?", "an unknown time"
        mine = ", this process" if pid == os.getpid() else ""
        return f"pid {pid} ({command}{mine}) on host {socket.gethostname()} since {since}"
    return "another process (gone from the lock table as it was read: try again)"


class WeightStore:
    """The weights files of one directory (see the module doc for format and guarantees).

    ``run``: the run this store writes; set by :meth:`load_latest` (the run of the file it
    resumes from) or :meth:`start_fresh`, else a new one at the first save into an empty
    directory.  ``writable=False`` opens a directory only to read it (no probe, no cleaning).
    A long-lived writer becomes the directory's one owner with :meth:`acquire` (or ``with``),
    until :meth:`close`."""

    def __init__(self, directory: str, keep: int | None = None, max_bytes: int = MAX_BYTES,
                 writable: bool = True):
        if keep is not None and (isinstance(keep, bool) or int(keep) != keep or keep < 1):
            raise ValueError(f"keep must be a positive integer or None (keep all), got {keep!r}")
        self.keep = None if keep is None else int(keep)
        self.max_bytes = int(max_bytes)
        self.run = None
        self._lock = None               # the owner's lock: a finalizer closing the locked descriptor
        try:
            if os.path.lexists(directory) and not os.path.isdir(directory):
                raise WeightsError(f"{directory}: exists and is not a directory; refused as the weights directory")
            if writable:
                os.makedirs(directory, exist_ok=True)
            self.directory = os.path.realpath(directory)
        except (OSError, ValueError) as exc:
            raise WeightsError(f"{directory}: cannot be the weights directory ({exc.strerror or exc})") from None
        if not os.path.isdir(self.directory):
            raise WeightsError(f"{self.directory}: not a directory")
        self.removed_temps = []
        if writable:
            self._probe()
            self.removed_temps = self.clean_temporaries()

    def _probe(self) -> None:
        """A directory that takes no file is refused now, not after the first trial's learning."""
        try:
            probe_writable(self.directory)
        except OSError as exc:
            raise WeightsError(f"{self.directory}: not writable ({exc.strerror or exc}); "
                               f"the learned weights could not be stored") from None

    # -- the owner's lock -------------------------------------------------------------------
    def acquire(self) -> WeightStore:
        """Become the directory's one owner (returns the store): an exclusive, non-blocking
        ``flock`` on the directory, held until :meth:`close`, the store's collection or the end
        of the process (a kill -9 included: the kernel releases it).  :class:`WeightsInUse`
        names the holder when another process, or another store in this one, owns it."""
        if self._lock is not None:
            return self
        try:
            fd = os.open(self.directory, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as exc:
            raise WeightsError(f"{self.directory}: cannot be opened to lock it ({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise WeightsInUse(f"{self.directory}: in use by {lock_holder(self.directory)}; one owner per "
                               f"weights directory: stop that one, or choose another weights directory") from None
        except OSError as exc:
            os.close(fd)
            raise WeightsError(f"{self.directory}: cannot be locked ({exc.strerror or exc}); without the "
                               f"lock a second owner could not be kept out") from None
        self._lock = weakref.finalize(self, os.close, fd)
        return self

    @property
    def owned(self) -> bool:
        """Whether this store holds the directory's lock."""
        return self._lock is not None and self._lock.alive

    def close(self) -> None:
        """Release the directory's lock (nothing when not held); the store stays usable, unowned."""
        if self._lock is not None:
            self._lock()
            self._lock = None

    def __enter__(self) -> WeightStore:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- paths ------------------------------------------------------------------------------
    def resolve(self, path: str) -> str:
        """``path`` (a name in the directory, or a path) resolved, refused if outside it."""
        try:
            full = os.path.realpath(os.path.join(self.directory, os.fspath(path)))
        except (TypeError, ValueError) as exc:
            raise WeightsError(f"{path!r}: not a path ({exc})") from None
        if os.path.dirname(full) != self.directory:
            raise WeightsError(f"{path}: outside the weights directory {self.directory}; refused")
        return full

    def list(self) -> list[str]:
        """Paths of the weights files, by trial k (temporary files are never listed)."""
        found = []
        for entry in os.listdir(self.directory):
            m = FILE_RE.match(entry)
            if m:
                found.append((int(m.group(1)), os.path.join(self.directory, entry)))
        return [p for _, p in sorted(found)]

    def clean_temporaries(self) -> list[str]:
        """Remove temporary files whose writer is gone (crashed between write and rename)."""
        removed = []
        for entry in os.listdir(self.directory):
            m = TEMP_RE.match(entry)
            if not m:
                continue
            path = os.path.join(self.directory, entry)
            pid = int(m.group(1))
            target = os.path.join(self.directory, entry[1:].rsplit(".tmp-", 1)[0])    # (a probe's: no save)
            mine = pid == os.getpid()
            if (mine and target not in _IN_FLIGHT) or (not mine and not _pid_alive(pid)):
                try:
                    os.unlink(path)
                    removed.append(path)
                except FileNotFoundError:
                    pass
        return removed

    # -- runs -------------------------------------------------------------------------------
    def runs(self) -> dict:
        """{run: [k, ...]} of the files whose header reads (a version 1 file's run is None)."""
        out = {}
        for path in self.list():
            try:
                header, _ = self._inspect(path)
            except WeightsError:
                continue
            out.setdefault(header.get("run"), []).append(int(header["k"]))
        return out

    def start_fresh(self, archive: bool = False) -> str | None:
        """Begin a new run.  A directory holding weights files is refused (``WeightsError``
        with what it holds) unless ``archive``: then every weights file is moved, not copied,
        to ``archive-<run>/`` in the directory (returned; None when there was nothing)."""
        paths = self.list()
        if paths:
            runs = self.runs()
            held = "; ".join(f"run {r or '(unrecorded)'}: trials {min(ks)}-{max(ks)}"
                             for r, ks in sorted(runs.items(), key=lambda kv: str(kv[0])))
            if not archive:
                raise WeightsError(f"{self.directory}: holds {len(paths)} weights file(s) ({held or 'unreadable'}); "
                                   f"a fresh start would write over them. Resume from them, choose another "
                                   f"weights directory, or ask for a fresh start that archives them")
            named = sorted(str(r) for r in runs if r) or ["unrecorded"]
            base = os.path.join(self.directory, "archive-" + "+".join(named)[:80])
            target, n = base, 1
            while os.path.lexists(target):
                n += 1
                target = f"{base}.{n}"
            try:
                os.mkdir(target)
                for path in paths:
                    os.rename(path, os.path.join(target, os.path.basename(path)))
                _fsync_dir(target)
                _fsync_dir(self.directory)
            except OSError as exc:          # what was moved stays in the archive; nothing is deleted
                raise WeightsError(f"{self.directory}: the earlier weights could not be archived to {target} "
                                   f"({exc.strerror or exc})") from None
        else:
            target = None
        self.run = new_run_id()
        return target

    # -- writing ----------------------------------------------------------------------------
    def save(self, k: int, controller: str, params: dict, memory: dict, meta: dict | None = None) -> str:
        """Store what was learned in trial ``k``; returns the file's path.  ``WeightsError`` for
        what is not storable (names, dtypes, non-finite values, another run's directory), checked
        before anything is written; ``durable.WriteFailed`` naming the file when the write fails
        (the directory then holds what it held before)."""
        final = os.path.join(self.directory, file_name(self._check_k(k)))
        if self.run is None:
            try:
                held = self.runs()
            except OSError as exc:           # the directory is gone or unreadable: the file cannot be written
                raise durable.WriteFailed(final, exc) from exc
            if held:
                raise WeightsError(f"{self.directory}: holds weights of an earlier run; resume from them "
                                   f"(load_latest) or start a new run (start_fresh) before saving")
            self.run = new_run_id()
        entries = self._entries(k, controller, params, memory, meta)
        _IN_FLIGHT.add(final)
        try:
            durable.write_atomic(final, lambda fh: np.savez(fh, **entries))
        finally:
            _IN_FLIGHT.discard(final)
        self._prune()
        return final

    def _entries(self, k: int, controller: str, params: dict, memory: dict, meta: dict | None) -> dict:
        """The file's ``.npz`` entries (the JSON header and a copy of every array), or
        ``WeightsError`` for what cannot be stored."""
        if not isinstance(controller, str) or not NAME_RE.match(controller):
            raise WeightsError(f"controller name {controller!r}: only [A-Za-z0-9_.-] allowed")
        arrays = {}
        for name, value in memory.items():
            if not isinstance(name, str) or not NAME_RE.match(name):
                raise WeightsError(f"memory name {name!r}: only [A-Za-z0-9_.-] (1-100 chars) allowed")
            a = np.array(value)                # a copy: the controller may go on changing its own
            if a.dtype.kind not in ARRAY_KINDS:
                raise WeightsError(f"memory {name!r}: dtype {a.dtype} not storable (numbers only)")
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise WeightsError(f"memory {name!r} holds non-finite values; trial {k} not stored")
            arrays[name] = a
        header = {
            "format": FORMAT, "version": VERSION, "k": int(k), "controller": controller,
            "run": self.run or new_run_id(),
            "params": dict(params), "grid": _grid_size(arrays),
            "arrays": {n: {"shape": list(a.shape), "dtype": a.dtype.str} for n, a in sorted(arrays.items())},
            "sha256": memory_checksum(arrays),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "created_unix": time.time(),
            "meta": dict(meta or {}),
        }
        try:
            blob = json.dumps(header, default=_jsonable, sort_keys=True).encode()
        except (TypeError, ValueError) as exc:
            raise WeightsError(f"trial {k}: params/meta not JSON serialisable ({exc})") from exc
        entries = {HEADER_KEY: np.frombuffer(blob, dtype=np.uint8)}
        entries.update({ARRAY_PREFIX + n: a for n, a in arrays.items()})
        return entries

    def _prune(self) -> None:
        if self.keep is None:
            return
        for path in self.list()[:-self.keep]:
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
        _fsync_dir(self.directory)

    @staticmethod
    def _check_k(k) -> int:
        if isinstance(k, bool) or int(k) != k or k < 0:
            raise WeightsError(f"trial index k must be an integer >= 0, got {quote(k)}")
        return int(k)

    # -- reading ----------------------------------------------------------------------------
    def _open_regular(self, full: str):
        """The file opened for reading, only when it is a regular file within the size budget
        (O_NONBLOCK: opening a FIFO or a device never waits for a writer)."""
        try:
            fd = os.open(full, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0))
        except FileNotFoundError:
            raise WeightsError(f"{full}: no such weights file") from None
        except OSError as exc:
            raise WeightsError(f"{full}: cannot be opened ({exc.strerror or exc})") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise WeightsError(f"{full}: not a regular file (a FIFO, device or directory named like a "
                               f"weights file); refused")
        if st.st_size > self.max_bytes:
            os.close(fd)
            raise WeightsError(f"{full}: {st.st_size} bytes, more than the {self.max_bytes} a weights file may "
                               f"have; refused")
        return os.fdopen(fd, "rb")

    def _inspect(self, path: str):
        """(header, {array name: (zip entry, dtype, shape)}) of a file, from its zip directory,
        its JSON header and its ``.npy`` headers only: no array is read or allocated."""
        full = self.resolve(path)
        if not FILE_RE.match(os.path.basename(full)):
            raise WeightsError(f"{full}: not a weights file name (trial_<k>.weights.npz)")
        with self._open_regular(full) as fh:
            try:
                return self._inspect_zip(full, fh)
            except WeightsError:
                raise
            except _READ_ERRORS as exc:
                raise WeightsError(f"{full}: unreadable, truncated or corrupt ({type(exc).__name__}: {exc})") from None

    def _inspect_zip(self, full: str, fh):
        with zipfile.ZipFile(fh) as z:
            infos = z.infolist()
            if len(infos) > MAX_ENTRIES:
                raise WeightsError(f"{full}: {len(infos)} zip entries, at most {MAX_ENTRIES} allowed")
            names = [i.filename for i in infos]
            if len(set(names)) != len(names):
                raise WeightsError(f"{full}: duplicate zip entries")
            unpacked = sum(i.file_size for i in infos)
            if unpacked > self.max_bytes:
                raise WeightsError(f"{full}: unpacks to {unpacked} bytes, more than the budget of "
                                   f"{self.max_bytes}; refused without reading it")
            by_name = {}
            for info in infos:
                if not info.filename.endswith(".npy"):
                    raise WeightsError(f"{full}: unexpected entry {info.filename!r}")
                by_name[info.filename[:-4]] = info
            if HEADER_KEY not in by_name:
                raise WeightsError(f"{full}: no header entry; not a {FORMAT} file")
            hinfo = by_name.pop(HEADER_KEY)
            if hinfo.file_size > MAX_HEADER_BYTES:
                raise WeightsError(f"{full}: header entry of {hinfo.file_size} bytes; refused")
            dtype, shape = _npy_header(z, hinfo)
            if dtype != np.dtype(np.uint8) or len(shape) != 1:
                raise WeightsError(f"{full}: header entry is {dtype}{list(shape)}, not uint8 bytes")
            with z.open(hinfo) as f:
                blob = np.lib.format.read_array(f, allow_pickle=False).tobytes()
            try:
                header = json.loads(blob.decode())
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise WeightsError(f"{full}: header is not valid JSON ({exc})") from None
            if not isinstance(header, dict) or header.get("format") != FORMAT:
                raise WeightsError(f"{full}: not a {FORMAT} file")
            if header.get("version") not in READ_VERSIONS:
                raise WeightsError(f"{full}: format version {quote(header.get('version'))}, this store reads "
                                   f"{list(READ_VERSIONS)}")
            try:
                k = header["k"]
                declared = header["arrays"]
                for key in ("controller", "sha256", "params"):
                    header[key]
            except (KeyError, TypeError) as exc:
                raise WeightsError(f"{full}: header lacks {exc}") from None
            if isinstance(k, bool) or not isinstance(k, int):
                raise WeightsError(f"{full}: header's k is {quote(k)}, not an integer")
            if not isinstance(header["controller"], str) or not isinstance(header["params"], dict):
                raise WeightsError(f"{full}: header's controller or params of the wrong type")
            run = header.get("run")
            if header["version"] >= 2 and not (isinstance(run, str) and RUN_RE.match(run)):
                raise WeightsError(f"{full}: header's run {quote(run)} is not a run name")
            expected_k = int(FILE_RE.match(os.path.basename(full)).group(1))
            if k != expected_k:
                raise WeightsError(f"{full}: header says trial {k}, the file name says {expected_k}")
            if not isinstance(declared, dict):
                raise WeightsError(f"{full}: header's arrays is not a mapping")
            arrays = {}
            for entry, info in by_name.items():
                if not entry.startswith(ARRAY_PREFIX):
                    raise WeightsError(f"{full}: unexpected entry {quote(entry)}")
                arrays[entry[len(ARRAY_PREFIX):]] = info
            if set(arrays) != set(declared):
                raise WeightsError(f"{full}: arrays {sorted(arrays)} do not match the header's {sorted(declared)}")
            out = {}
            for name, info in sorted(arrays.items()):
                dtype, shape = _npy_header(z, info)
                if dtype.kind not in ARRAY_KINDS:
                    raise WeightsError(f"{full}: array {name!r} of dtype {dtype} (object arrays need pickle: "
                                       f"refused, allow_pickle=False)")
                d = declared[name]
                if not isinstance(d, dict) or list(shape) != d.get("shape") or dtype.str != d.get("dtype"):
                    raise WeightsError(f"{full}: array {name!r} is {dtype.str}{list(shape)}, the header says "
                                       f"{d.get('dtype') if isinstance(d, dict) else d}"
                                       f"{d.get('shape') if isinstance(d, dict) else ''}")
                nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if nbytes > info.file_size:
                    raise WeightsError(f"{full}: array {name!r} claims {nbytes} bytes, its entry holds "
                                       f"{info.file_size}: corrupt")
                out[name] = (info, dtype, tuple(shape))
            return header, out

    def load(self, path: str, controller: str | None = None, params: dict | None = None,
             shapes=None) -> WeightsRecord:
        """Read and verify one file (format, integrity).  With ``controller`` (and ``params``,
        ``shapes`` as for :meth:`mismatch`) the compatibility is checked from the headers,
        before any array is read."""
        header, layout = self._inspect(path)
        full = self.resolve(path)
        stub = WeightsRecord(k=header["k"], controller=header["controller"], params=header["params"],
                             memory={}, meta=header.get("meta") or {}, path=full,
                             created=header.get("created", ""), grid=header.get("grid"),
                             version=header["version"], shapes={n: s for n, (_, _, s) in layout.items()},
                             run=header.get("run"))
        if controller is not None:
            self.check(stub, controller, params or {}, shapes if shapes is not None else {})
        memory = {}
        try:
            with self._open_regular(full) as fh, zipfile.ZipFile(fh) as z:
                for name, (info, _, _) in layout.items():
                    with z.open(info) as f:
                        memory[name] = np.lib.format.read_array(f, allow_pickle=False)
        except WeightsError:
            raise
        except _READ_ERRORS as exc:
            raise WeightsError(f"{full}: unreadable, truncated or corrupt ({type(exc).__name__}: {exc})") from None
        for name, a in memory.items():
            if a.shape != layout[name][2] or a.dtype != layout[name][1]:
                raise WeightsError(f"{full}: array {name!r} changed while it was read")
        actual = memory_checksum(memory)
        if actual != header["sha256"]:
            raise WeightsError(f"{full}: checksum mismatch (sha256 of the arrays {actual[:16]}..., "
                               f"header {str(header['sha256'])[:16]}...): the file is corrupt")
        for name, a in memory.items():
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise WeightsError(f"{full}: memory {name!r} holds non-finite values")
        stub.memory = memory
        return stub

    @staticmethod
    def mismatch(rec: WeightsRecord, controller: str, params: dict, shapes) -> str | None:
        """Why ``rec`` cannot seed this controller (None when it can).

        ``shapes``: name -> shape of every array the controller learns (the file must hold
        exactly those), or a callable name -> shape raising ValueError for a name it does not
        learn (a memory that grows, e.g. one set of profiles per reference met)."""
        if rec.controller != controller:
            return f"learned by controller {rec.controller!r}, this is {controller!r}"
        if callable(shapes):
            want = {}
            for name in sorted(rec.shapes):
                try:
                    want[name] = tuple(int(d) for d in shapes(name))
                except ValueError as exc:
                    return f"holds array {name!r} the controller does not learn ({exc})"
        else:
            want = {n: tuple(int(d) for d in s) for n, s in shapes.items()}
        if set(rec.shapes) != set(want):
            return f"holds arrays {sorted(rec.shapes)}, the controller learns {sorted(want)}"
        grid = [f"{n}: file {rec.shapes[n]}, controller {want[n]}" for n in sorted(want) if rec.shapes[n] != want[n]]
        if grid:
            return "other grid (" + "; ".join(grid) + ")"
        params = json.loads(json.dumps(dict(params), default=_jsonable))   # as it would be stored
        diffs = []
        for name in sorted(set(params) | set(rec.params)):
            a, b = rec.params.get(name, "<absent>"), params.get(name, "<absent>")
            if a != b:
                diffs.append(f"{name}: file {quote(a)}, now {quote(b)}")
        if diffs:
            return "learned with other parameters (" + "; ".join(diffs) + ")"
        return None

    def check(self, rec: WeightsRecord, controller: str, params: dict, shapes) -> WeightsRecord:
        why = self.mismatch(rec, controller, params, shapes)
        if why:
            raise WeightsError(f"{rec.path}: {why}; refused (use another weights directory "
                               f"or an explicit fresh start)")
        return rec

    def load_latest(self, controller: str, params: dict, shapes) -> WeightsRecord | None:
        """The newest file, checked against this controller (``shapes``: see :meth:`mismatch`);
        None when the directory has none.  The store then writes that file's run.

        A newest file that is corrupt or mismatched raises, naming the newest older file of the
        same run that would load (it is never skipped silently: the operator decides).  A
        directory holding files of more than one run is refused: it never resumes across runs."""
        paths = self.list()
        if not paths:
            return None
        runs = self.runs()
        if len(runs) > 1:
            held = "; ".join(f"run {r or '(unrecorded)'}: trials {min(ks)}-{max(ks)}"
                             for r, ks in sorted(runs.items(), key=lambda kv: str(kv[0])))
            raise WeightsError(f"{self.directory}: holds the weights of {len(runs)} runs ({held}); resuming "
                               f"would mix them. Move one run's files to another directory")
        newest = paths[-1]
        try:
            rec = self.load(newest, controller, params, shapes)
        except WeightsError as exc:
            fallback = None
            for older in reversed(paths[:-1]):
                try:
                    fallback = self.load(older, controller, params, shapes)
                    break
                except WeightsError:
                    continue
            hint = (f"the newest valid older file is {fallback.path} (trial {fallback.k}); move "
                    f"{os.path.basename(newest)} aside to resume from it" if fallback else
                    "no older file in the directory would load either")
            raise WeightsError(f"{exc}. {hint}") from exc
        self.run = rec.run or new_run_id()
        return rec


def _npy_header(z: zipfile.ZipFile, info: zipfile.ZipInfo):
    """(dtype, shape) from the ``.npy`` header of one zip entry: a few hundred bytes read."""
    with z.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"npy format version {version}")
    if fortran and len(shape) > 1:
        raise WeightsError(f"{info.filename}: Fortran-ordered array; not written by this store")
    if dtype.hasobject or dtype.kind not in ARRAY_KINDS:
        return dtype, shape
    if any(not isinstance(d, int) or d < 0 for d in shape) or len(shape) > 32:
        raise ValueError(f"bad shape {shape!r}")
    return dtype, shape


# what reading a file written by anyone may raise: each is "unreadable, truncated or corrupt"
_READ_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, ValueError, OSError, KeyError,
                NotImplementedError, RuntimeError, struct.error, OverflowError, TypeError, IndexError,
                UnicodeDecodeError, SyntaxError)


def expected_shapes(ctrl):
    """What ``load_latest(shapes=...)`` needs for the controller ``ctrl``: its ``memory_shape``
    (name -> shape) when its memory grows as it learns, else the shapes of its ``memory()``."""
    memory_shape = getattr(ctrl, "memory_shape", None)
    if callable(memory_shape):
        return memory_shape
    return {n: np.shape(a) for n, a in ctrl.memory().items()}

"""The weight store: what a learning controller learned in trial k, one file per trial (no ROS).

The ILC laws carry profiles from trial to trial (eta, varpi, epsN of (43)-(45); u_ff of (76)).
Losing them loses every trial before; loading the wrong ones (another grid, another controller,
other gains) teaches nonsense.  So:

* one file per completed trial, ``trial_<k:06d>.weights.npz`` in one directory; older files are
  kept (``keep`` prunes the oldest when given);
* a file is written to a temporary file in the same directory, fsync'ed, renamed over its final
  name (atomic on POSIX), then the directory is fsync'ed: after a crash at any moment a reader
  sees the previous state or the new one, never half a file;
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
* temporary files left by a crashed writer are ignored by readers and removed by the next store
  opened on the directory.  One writing process per directory is expected (the ILC node).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import time
import zipfile
import zlib
from dataclasses import dataclass, field

import numpy as np

FORMAT = "pam_ilc.weights"
VERSION = 1
HEADER_KEY = "header"
ARRAY_PREFIX = "memory."
NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")
FILE_RE = re.compile(r"^trial_(\d{6,})\.weights\.npz$")
TEMP_RE = re.compile(r"^\.trial_\d{6,}\.weights\.npz\.tmp-(\d+)-[0-9a-f]+$")
ARRAY_KINDS = "fiub"          # float, signed/unsigned integer, bool: nothing needing pickle

# temporary files this process is writing right now (never cleaned from under a running save)
_IN_FLIGHT: set[str] = set()


class WeightsError(Exception):
    """A weights file cannot be used: unreadable, corrupt, or not for this controller."""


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


class WeightStore:
    """The weights files of one directory (see the module doc for format and guarantees)."""

    def __init__(self, directory: str, keep: int | None = None):
        if keep is not None and (isinstance(keep, bool) or int(keep) != keep or keep < 1):
            raise ValueError(f"keep must be a positive integer or None (keep all), got {keep!r}")
        self.keep = None if keep is None else int(keep)
        os.makedirs(directory, exist_ok=True)
        self.directory = os.path.realpath(directory)
        if not os.path.isdir(self.directory):
            raise WeightsError(f"{self.directory}: not a directory")
        self.removed_temps = self.clean_temporaries()

    # -- paths ------------------------------------------------------------------------------
    def resolve(self, path: str) -> str:
        """``path`` (a name in the directory, or a path) resolved, refused if outside it."""
        full = os.path.realpath(os.path.join(self.directory, os.fspath(path)))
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
            mine = pid == os.getpid()
            if (mine and path not in _IN_FLIGHT) or (not mine and not _pid_alive(pid)):
                try:
                    os.unlink(path)
                    removed.append(path)
                except FileNotFoundError:
                    pass
        return removed

    # -- writing ----------------------------------------------------------------------------
    def save(self, k: int, controller: str, params: dict, memory: dict, meta: dict | None = None) -> str:
        """Store what was learned in trial ``k``; returns the file's path."""
        final = os.path.join(self.directory, file_name(self._check_k(k)))
        tmp = self._temp_name(final)
        _IN_FLIGHT.add(tmp)
        try:
            self._write_temp(tmp, k, controller, params, memory, meta)
            os.replace(tmp, final)
            _fsync_dir(self.directory)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        finally:
            _IN_FLIGHT.discard(tmp)
        self._prune()
        return final

    def _temp_name(self, final: str) -> str:
        base = os.path.basename(final)
        return os.path.join(self.directory, f".{base}.tmp-{os.getpid()}-{secrets.token_hex(4)}")

    def _write_temp(self, tmp: str, k: int, controller: str, params: dict, memory: dict,
                    meta: dict | None) -> None:
        """Write the complete file to ``tmp`` and fsync it (the step before the rename)."""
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
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **entries)
            fh.flush()
            os.fsync(fh.fileno())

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
            raise WeightsError(f"trial index k must be an integer >= 0, got {k!r}")
        return int(k)

    # -- reading ----------------------------------------------------------------------------
    def load(self, path: str) -> WeightsRecord:
        """Read and verify one file (format, integrity); no compatibility check."""
        full = self.resolve(path)
        if not FILE_RE.match(os.path.basename(full)):
            raise WeightsError(f"{full}: not a weights file name (trial_<k>.weights.npz)")
        try:
            with np.load(full, allow_pickle=False) as z:
                entries = {name: z[name] for name in z.files}
        except FileNotFoundError as exc:
            raise WeightsError(f"{full}: no such weights file") from exc
        except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError, KeyError) as exc:
            raise WeightsError(f"{full}: unreadable, truncated or corrupt ({type(exc).__name__}: {exc})") from exc
        if HEADER_KEY not in entries:
            raise WeightsError(f"{full}: no header entry; not a {FORMAT} file")
        try:
            header = json.loads(entries.pop(HEADER_KEY).tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise WeightsError(f"{full}: header is not valid JSON ({exc})") from exc
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise WeightsError(f"{full}: not a {FORMAT} file")
        if header.get("version") != VERSION:
            raise WeightsError(f"{full}: format version {header.get('version')!r}, this store reads {VERSION}")
        try:
            k = int(header["k"])
            controller = header["controller"]
            declared = header["arrays"]
            checksum = header["sha256"]
            params = header["params"]
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsError(f"{full}: header lacks {exc}") from exc
        expected_k = int(FILE_RE.match(os.path.basename(full)).group(1))
        if k != expected_k:
            raise WeightsError(f"{full}: header says trial {k}, the file name says {expected_k}")
        memory = {}
        for entry, a in entries.items():
            if not entry.startswith(ARRAY_PREFIX):
                raise WeightsError(f"{full}: unexpected entry {entry!r}")
            memory[entry[len(ARRAY_PREFIX):]] = a
        if set(memory) != set(declared):
            raise WeightsError(f"{full}: arrays {sorted(memory)} do not match the header's {sorted(declared)}")
        for name, a in memory.items():
            d = declared[name]
            if list(a.shape) != list(d["shape"]) or a.dtype.str != d["dtype"]:
                raise WeightsError(f"{full}: array {name!r} is {a.dtype.str}{list(a.shape)}, "
                                   f"the header says {d['dtype']}{d['shape']}")
        actual = memory_checksum(memory)
        if actual != checksum:
            raise WeightsError(f"{full}: checksum mismatch (sha256 of the arrays {actual[:16]}..., "
                               f"header {str(checksum)[:16]}...): the file is corrupt")
        for name, a in memory.items():
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise WeightsError(f"{full}: memory {name!r} holds non-finite values")
        return WeightsRecord(k=k, controller=controller, params=params, memory=memory,
                             meta=header.get("meta") or {}, path=full, created=header.get("created", ""),
                             grid=header.get("grid"), version=header["version"],
                             shapes={n: tuple(a.shape) for n, a in memory.items()})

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
                diffs.append(f"{name}: file {a!r}, now {b!r}")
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
        None when the directory has none.

        A newest file that is corrupt or mismatched raises, naming the newest older file that
        would load (it is never skipped silently: the operator decides)."""
        paths = self.list()
        if not paths:
            return None
        newest = paths[-1]
        try:
            return self.check(self.load(newest), controller, params, shapes)
        except WeightsError as exc:
            fallback = None
            for older in reversed(paths[:-1]):
                try:
                    fallback = self.check(self.load(older), controller, params, shapes)
                    break
                except WeightsError:
                    continue
            hint = (f"the newest valid older file is {fallback.path} (trial {fallback.k}); move "
                    f"{os.path.basename(newest)} aside to resume from it" if fallback else
                    "no older file in the directory would load either")
            raise WeightsError(f"{exc}. {hint}") from exc


def expected_shapes(ctrl):
    """What ``load_latest(shapes=...)`` needs for the controller ``ctrl``: its ``memory_shape``
    (name -> shape) when its memory grows as it learns, else the shapes of its ``memory()``."""
    memory_shape = getattr(ctrl, "memory_shape", None)
    if callable(memory_shape):
        return memory_shape
    return {n: np.shape(a) for n, a in ctrl.memory().items()}

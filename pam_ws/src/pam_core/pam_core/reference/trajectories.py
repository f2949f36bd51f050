"""Reference trajectories x1d(t), x2d(t) = dx1d/dt and dx2d/dt, chosen by trial index.

The paper's pair (74)-(75) alternates two cosines.  Users define their own sets (sums of
sinusoids, sampled tables from CSV) in YAML; every trajectory is validated (finite values,
derivatives consistent with the angle).  dx2d/dt is part of every trajectory because the
RBF input X of (38) contains it.
"""
from __future__ import annotations

import csv
import math
import os
import stat
from dataclasses import dataclass

import numpy as np

from pam_core import yaml_input
from pam_core.params import quote

MAX_TABLE_ROWS = 1_000_000          # rows of one CSV table
MAX_FILE_BYTES = 64 << 20           # bytes of one trajectory file (YAML or CSV)
MAX_NAME_CHARS = 128                # characters of a trajectory's name


class TrajectoryError(ValueError):
    """A trajectory file or spec that cannot be used: what, where, the allowed values."""


def yaml_load(stream, where: str = "YAML"):
    """pam_core.yaml_input.load (safe YAML, ``1e-3`` a float, no aliases, bounded depth and size)
    raising TrajectoryError (a ValueError) naming ``where`` and the line."""
    return yaml_input.load(stream, where, error=TrajectoryError)


def open_input(path: str, max_bytes: int = MAX_FILE_BYTES):
    """A user's input file opened for text reading: a regular file no larger than ``max_bytes``
    (a FIFO or a device is refused without blocking)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise TrajectoryError(f"{path}: {exc.strerror or exc}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_size > max_bytes:
        os.close(fd)
        why = "not a regular file" if not stat.S_ISREG(st.st_mode) else f"{st.st_size} bytes, over {max_bytes}"
        raise TrajectoryError(f"{path}: {why}; refused")
    return os.fdopen(fd, "r", encoding="utf-8", errors="replace", newline="")


def _number(where: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise TrajectoryError(f"{where}={quote(value)}: must be a finite number")
    return float(value)


@dataclass(frozen=True)
class ReferenceSamples:
    """A trajectory sampled on the control grid t_i = i dt, i = 0..N (N dt = T)."""

    t: np.ndarray
    x1d: np.ndarray
    x2d: np.ndarray
    dx2d: np.ndarray
    name: str = ""

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    def __len__(self) -> int:
        return len(self.t)


def time_grid(T: float, dt: float) -> np.ndarray:
    """t_i = i dt for i = 0..N with N = round(T / dt); refuses a T that is not a multiple of dt."""
    if not (dt > 0.0 and T > 0.0):
        raise ValueError(f"need T > 0 and dt > 0, got T={T}, dt={dt}")
    n = int(round(T / dt))
    if abs(n * dt - T) > 1e-9 * max(1.0, T):
        raise ValueError(f"T={T} is not a whole number of periods dt={dt}")
    return np.arange(n + 1) * dt


class Trajectory:
    name = "trajectory"

    def evaluate(self, t: np.ndarray):  # pragma: no cover - interface
        raise NotImplementedError

    def sample(self, T: float, dt: float) -> ReferenceSamples:
        t = time_grid(T, dt)
        x1d, x2d, dx2d = (np.asarray(v, dtype=float) for v in self.evaluate(t))
        samples = ReferenceSamples(t=t, x1d=x1d, x2d=x2d, dx2d=dx2d, name=self.name)
        validate_samples(samples)
        return samples

    def describe(self) -> dict:  # pragma: no cover - interface
        raise NotImplementedError


class Sinusoids(Trajectory):
    """x1d = offset + sum_j A_j cos(omega_j t + phi_j), with its exact derivatives."""

    def __init__(self, terms, offset: float = 0.0, name: str = "sinusoids"):
        self.terms = [(float(a), float(w), float(p)) for a, w, p in terms]
        if not self.terms:
            raise ValueError("a sum of sinusoids needs at least one term")
        for a, w, p in self.terms:
            if not all(math.isfinite(v) for v in (a, w, p)):
                raise ValueError(f"non-finite sinusoid term {(a, w, p)}")
        self.offset = float(offset)
        self.name = name

    def evaluate(self, t):
        x1d = np.full_like(t, self.offset, dtype=float)
        x2d = np.zeros_like(t, dtype=float)
        dx2d = np.zeros_like(t, dtype=float)
        for a, w, p in self.terms:
            arg = w * t + p
            x1d += a * np.cos(arg)
            x2d -= a * w * np.sin(arg)
            dx2d -= a * w * w * np.cos(arg)
        return x1d, x2d, dx2d

    def describe(self) -> dict:
        return {"type": "sinusoids", "name": self.name, "offset": self.offset,
                "terms": [{"amplitude": a, "omega": w, "phase": p} for a, w, p in self.terms]}


class Table(Trajectory):
    """A sampled x1d (and optionally x2d, dx2d) table, interpolated by a cubic spline.

    Missing derivatives are taken from the spline; given ones must agree with it.
    """

    def __init__(self, t, x1d, x2d=None, dx2d=None, name: str = "table", tolerance: float = 0.05):
        from scipy.interpolate import CubicSpline

        t = np.asarray(t, dtype=float)
        x1d = np.asarray(x1d, dtype=float)
        if t.ndim != 1 or t.shape != x1d.shape or len(t) < 4:
            raise ValueError(f"table {name!r}: need matching 1-D t and x1d with >= 4 rows")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x1d))):
            raise ValueError(f"table {name!r}: non-finite t or x1d")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError(f"table {name!r}: t must be strictly increasing")
        self.name = name
        self.t_table = t
        self._spline = CubicSpline(t, x1d)
        self._given = {}
        for label, col in (("x2d", x2d), ("dx2d", dx2d)):
            if col is not None:
                col = np.asarray(col, dtype=float)
                if col.shape != t.shape or not np.all(np.isfinite(col)):
                    raise ValueError(f"table {name!r}: column {label} is non-finite or of the wrong length")
                self._given[label] = CubicSpline(t, col)
        self.tolerance = float(tolerance)
        self._check_given()

    def _check_given(self) -> None:
        t = np.linspace(self.t_table[0], self.t_table[-1], 4 * len(self.t_table))
        for label, order in (("x2d", 1), ("dx2d", 2)):
            if label in self._given:
                derived = self._spline(t, order)
                given = self._given[label](t)
                scale = max(1.0, float(np.max(np.abs(derived))))
                err = float(np.max(np.abs(derived - given))) / scale
                if err > self.tolerance:
                    raise ValueError(f"table {self.name!r}: column {label} disagrees with the derivative "
                                     f"of x1d (relative error {err:.3f} > {self.tolerance})")

    def evaluate(self, t):
        if t[0] < self.t_table[0] - 1e-12 or t[-1] > self.t_table[-1] + 1e-9:
            raise ValueError(f"table {self.name!r} covers [{self.t_table[0]}, {self.t_table[-1]}] s, "
                             f"the trial needs [{t[0]}, {t[-1]}] s")
        x1d = self._spline(t)
        x2d = self._given["x2d"](t) if "x2d" in self._given else self._spline(t, 1)
        dx2d = self._given["dx2d"](t) if "dx2d" in self._given else self._spline(t, 2)
        return x1d, x2d, dx2d

    @classmethod
    def from_csv(cls, path: str, name: str | None = None) -> "Table":
        """CSV with a header naming columns t, x1d and optionally x2d, dx2d (at most
        MAX_TABLE_ROWS rows, every cell a number)."""
        with open_input(path) as fh:
            reader = csv.reader(fh)
            try:
                head = [h.strip() for h in next(reader, [])]
                if "t" not in head or "x1d" not in head:
                    raise TrajectoryError(f"{path}: need a header with columns t and x1d (optional x2d, dx2d)")
                wanted = {c: head.index(c) for c in ("t", "x1d", "x2d", "dx2d") if c in head}
                cols = {c: [] for c in wanted}
                for line, row in enumerate(reader, start=2):
                    if not row:
                        continue
                    if len(cols["t"]) >= MAX_TABLE_ROWS:
                        raise TrajectoryError(f"{path}: more than {MAX_TABLE_ROWS} rows; refused")
                    if len(row) != len(head):
                        raise TrajectoryError(f"{path} line {line}: {len(row)} cells, the header has {len(head)}")
                    for c, i in wanted.items():
                        try:
                            cols[c].append(float(row[i]))
                        except ValueError:
                            raise TrajectoryError(f"{path} line {line}: {c}={quote(row[i])} is not a number") from None
            except csv.Error as exc:
                raise TrajectoryError(f"{path}: not a CSV table ({exc})") from None
        try:
            return cls(cols["t"], cols["x1d"], cols.get("x2d"), cols.get("dx2d"),
                       name=name or os.path.splitext(os.path.basename(path))[0])
        except ValueError as exc:
            raise TrajectoryError(f"{path}: {exc}") from None

    def describe(self) -> dict:
        return {"type": "table", "name": self.name, "rows": int(len(self.t_table)),
                "given": sorted(self._given)}


def validate_samples(s: ReferenceSamples, tolerance: float = 0.05) -> None:
    """Finite values, and x2d, dx2d consistent with the numerical derivatives of x1d, x2d."""
    for label in ("x1d", "x2d", "dx2d"):
        v = getattr(s, label)
        if v.shape != s.t.shape:
            raise ValueError(f"reference {s.name!r}: {label} has {v.shape[0]} samples, t has {s.t.shape[0]}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"reference {s.name!r}: {label} is not finite everywhere")
    for label, f, df in (("x2d", s.x1d, s.x2d), ("dx2d", s.x2d, s.dx2d)):
        num = np.gradient(f, s.t, edge_order=2)
        scale = max(1.0, float(np.max(np.abs(df))))
        err = float(np.max(np.abs(num - df))) / scale
        if err > tolerance:
            raise ValueError(f"reference {s.name!r}: {label} is not the derivative of the previous signal "
                             f"(relative error {err:.3f})")


class TrajectorySet:
    """Trajectories chosen by trial index: trial k runs ``trajectories[schedule[k % len(schedule)]]``."""

    def __init__(self, trajectories, schedule=None):
        self.trajectories = list(trajectories)
        if not self.trajectories:
            raise ValueError("a trajectory set needs at least one trajectory")
        names = [t.name for t in self.trajectories]
        if len(set(names)) != len(names):
            raise ValueError(f"trajectory names must be unique within a set (they key learned memory): {quote(names)}")
        self.schedule = list(range(len(self.trajectories))) if schedule is None else [int(i) for i in schedule]
        if not self.schedule or any(not 0 <= i < len(self.trajectories) for i in self.schedule):
            raise ValueError(f"schedule {quote(self.schedule)} must index the {len(self.trajectories)} trajectories")

    def index_for_trial(self, k: int) -> int:
        """Which trajectory of the set trial k runs (also the key of per-reference learning memory)."""
        if k < 0:
            raise ValueError(f"trial index must be >= 0, got {k}")
        return self.schedule[k % len(self.schedule)]

    def for_trial(self, k: int) -> Trajectory:
        return self.trajectories[self.index_for_trial(k)]

    def samples(self, k: int, T: float, dt: float) -> ReferenceSamples:
        return self.for_trial(k).sample(T, dt)

    def describe(self) -> dict:
        return {"trajectories": [t.describe() for t in self.trajectories], "schedule": self.schedule}


def paper_pair() -> TrajectorySet:
    """(74)-(75): x1d = 0.5 cos(0.4 pi t) on even trials, cos(0.2 pi t) on odd trials."""
    return TrajectorySet([
        Sinusoids([(0.5, 0.4 * math.pi, 0.0)], name="paper_even_0.5cos(0.4pi t)"),  # (74), k even
        Sinusoids([(1.0, 0.2 * math.pi, 0.0)], name="paper_odd_cos(0.2pi t)"),       # (74), k odd
    ])


def paper_pid_reference() -> TrajectorySet:
    """The single reference of the PID comparison (77): x1d = 0.5 cos(0.4 pi t)."""
    return TrajectorySet([paper_pair().trajectories[0]])


def from_spec(spec: dict, base_dir: str = ".") -> TrajectorySet:
    """Build a set from a YAML-style mapping::

        trajectories:
          - {type: sinusoids, name: slow, offset: 0.0,
             terms: [{amplitude: 0.5, frequency_hz: 0.2, phase: 0.0}]}
          - {type: table, file: my_ref.csv}
        schedule: [0, 1, 1]        # optional, default: each in turn

    A sinusoid term gives ``omega`` (rad/s) or ``frequency_hz``.  ``paper`` as the whole
    spec, or ``{type: paper}``, stands for (74)-(75).
    """
    if spec in ("paper", None) or (isinstance(spec, dict) and spec.get("type") == "paper"):
        return paper_pair()
    if not isinstance(spec, dict) or not isinstance(spec.get("trajectories"), list):
        raise TrajectoryError("a trajectory spec is 'paper' or a mapping with a 'trajectories' list")
    unknown = set(spec) - {"trajectories", "schedule", "type"}
    if unknown:
        raise TrajectoryError(f"trajectory spec: unknown key(s) {quote(sorted(map(str, unknown)))}")
    out = []
    for i, item in enumerate(spec["trajectories"]):
        if not isinstance(item, dict):
            raise TrajectoryError(f"trajectory {i}: must be a mapping with a type (sinusoids, table)")
        kind = item.get("type")
        if kind not in ("sinusoids", "table"):
            raise TrajectoryError(f"trajectory {i}: unknown type {quote(kind)} (sinusoids, table, paper)")
        name = item.get("name", f"{kind}_{i}")
        if not isinstance(name, str) or not name or len(name) > MAX_NAME_CHARS:
            raise TrajectoryError(f"trajectory {i}: name={quote(name)} must be a non-empty string of at most "
                                  f"{MAX_NAME_CHARS} characters")
        if kind == "sinusoids":
            terms = []
            if not isinstance(item.get("terms", []), list):
                raise TrajectoryError(f"trajectory {name!r}: terms must be a list")
            for term in item.get("terms", []):
                if not isinstance(term, dict):
                    raise TrajectoryError(f"trajectory {name!r}: each term is a mapping")
                if ("omega" in term) == ("frequency_hz" in term):
                    raise TrajectoryError(f"trajectory {name!r}: each term gives exactly one of omega, frequency_hz")
                w = (_number(f"{name}.omega", term["omega"]) if "omega" in term else
                     2.0 * math.pi * _number(f"{name}.frequency_hz", term["frequency_hz"]))
                terms.append((_number(f"{name}.amplitude", term.get("amplitude", 1.0)), w,
                              _number(f"{name}.phase", term.get("phase", 0.0))))
            try:
                out.append(Sinusoids(terms, offset=_number(f"{name}.offset", item.get("offset", 0.0)), name=name))
            except ValueError as exc:
                raise TrajectoryError(f"trajectory {name!r}: {exc}") from None
        else:
            path = item.get("file")
            if not isinstance(path, str) or not path or len(path) > os.pathconf("/", "PC_PATH_MAX"):
                raise TrajectoryError(f"trajectory {name!r}: a table needs file: <path of a CSV>, got {quote(path)}")
            if not os.path.isabs(path):
                path = os.path.join(base_dir, path)
            out.append(Table.from_csv(path, name=item.get("name")))
    schedule = spec.get("schedule")
    if schedule is not None and (not isinstance(schedule, list)
                                 or any(isinstance(j, bool) or not isinstance(j, int) for j in schedule)):
        raise TrajectoryError(f"schedule {quote(schedule)}: must be a list of trajectory indices")
    try:
        return TrajectorySet(out, schedule)
    except ValueError as exc:
        raise TrajectoryError(str(exc)) from None


def load_set(path_or_name: str) -> TrajectorySet:
    """'paper' or the path of a YAML file holding a spec for :func:`from_spec`; an empty file
    is refused (it never silently means the paper's references)."""
    if path_or_name == "paper":
        return paper_pair()
    with open_input(path_or_name) as fh:
        spec = yaml_load(fh, where=path_or_name)
    if spec is None:
        raise TrajectoryError(f"{path_or_name}: empty; give a trajectory spec, or 'paper' for (74)-(75)")
    return from_spec(spec, base_dir=os.path.dirname(os.path.abspath(path_or_name)))

"""The small interface every controller implements, and the parameter table they declare.

A trial of N + 1 control samples t_i = i dt (i = 0..N, N dt = T) runs as

    ctrl.begin_trial(k, reference, x1_0)      # k: trial index, x1_0: measured x1(0)
    u = ctrl.step(i, x1, x2)                  # once per sample, returns the control input u
    ctrl.end_trial(learn)                     # learn=False: nothing of this trial is kept

The same object serves one lane (floats; the ILC node, one offline trial) or many lanes
(arrays of shape (lanes,); the batch runner), through :mod:`pam_core.mathops`.
``memory()`` / ``load_memory()`` expose what is learned, for the weight store.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pam_core.mathops import SCALAR, VECTOR
from pam_core.params import ParamSpec, quote  # noqa: F401 (the controllers' tables are written in it)


def resolve_params(specs, given: dict | None, owner: str) -> dict:
    """Defaults overlaid with ``given``; unknown names and out-of-range values are refused."""
    given = dict(given or {})
    table = {s.name: s for s in specs}
    unknown = set(given) - set(table)
    if unknown:
        raise ValueError(f"{owner}: unknown parameter(s) {quote(sorted(unknown, key=str))}; known: {sorted(table)}")
    return {name: spec.check(given.get(name, spec.default)) for name, spec in table.items()}


@dataclass(frozen=True)
class TrialSpec:
    """What every trial shares: horizon T, period dt, t_delta of (29)-(30), bound b_eps of (35)."""

    T: float = 7.0
    dt: float = 1e-3
    t_delta: float = 1.0
    b_eps: float = 0.15
    t: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        from pam_core.reference.trajectories import time_grid

        if not 0.0 < self.t_delta < self.T:
            raise ValueError(f"t_delta must lie in (0, T), got {self.t_delta} with T={self.T}")
        if not self.b_eps > 0.0:
            raise ValueError(f"b_eps must be > 0, got {self.b_eps}")
        object.__setattr__(self, "t", time_grid(self.T, self.dt))

    @property
    def samples(self) -> int:
        """N + 1: control samples per trial, t = 0 and t = T included."""
        return len(self.t)

    def as_dict(self) -> dict:
        return {"T": self.T, "dt": self.dt, "t_delta": self.t_delta, "b_eps": self.b_eps}


class Controller:
    """Base class: bookkeeping shared by all controllers (lanes, recording, faults)."""

    name = "controller"
    PARAMS: tuple = ()
    SIGNALS: tuple = ("u",)
    # True for a law that, as published, learns from whatever part of a trial ran, even one
    # stopped because the state left its limits (the PD-ILC baseline (76)).  Faults (a stale
    # sensor, a barrier-margin abort, a bad message) never teach anything, whatever this says.
    learns_from_diverged: bool = False

    def __init__(self, params: dict | None, spec: TrialSpec, lanes: int | None = None):
        self.params = resolve_params(self.PARAMS, params, self.name)
        self.spec = spec
        self.lanes = lanes
        self.vector = lanes is not None
        # the per-sample SIGNALS of a trial (signals(), last()): kept by default on one lane (the
        # node publishes them); many lanes keep none unless asked (the batch runner needs none,
        # and 9 signals x N samples x lanes is hundreds of MB; set the attribute to keep them).
        # A law that learns from its own record (pd_ilc) keeps what it needs whatever this says.
        self.keep_signals = not self.vector
        self.xp = VECTOR if self.vector else SCALAR
        self.k = -1
        self.trials_learned = 0
        self._rec = {name: [] for name in self.SIGNALS}
        self.fault = None          # None, or the reason the trial must stop (first one)
        self.faulted = False       # bool, or per-lane bool array in vector mode

    # -- helpers for subclasses --------------------------------------------------------------
    def _zeros_profile(self, *lead, time_major: bool = False) -> np.ndarray:
        """A learned profile of shape ``lead + (N + 1,)`` (one lane) or ``lead + (N + 1, lanes)``.

        ``time_major`` (many lanes): the same shape, stored so that sample i of every lead index
        is one contiguous ``lead + (lanes,)`` block: the layout the per-sample loop reads and
        writes, so that no trial start or end has to transpose the profile.
        """
        n = self.spec.samples
        if self.vector and time_major and lead:
            return np.moveaxis(np.zeros((n,) + tuple(lead) + (self.lanes,)), 0, len(lead))
        shape = tuple(lead) + ((n, self.lanes) if self.vector else (n,))
        return np.zeros(shape)

    def _as_loop(self, arr: np.ndarray):
        """A profile in the form the per-sample loop indexes fastest: lists of floats for one
        lane, the array itself (rows of shape (lanes,)) for many."""
        return arr if self.vector else arr.tolist()

    def _start_recording(self) -> None:
        self._rec = {name: [] for name in self.SIGNALS}
        self.fault = None
        self.faulted = np.zeros(self.lanes, dtype=bool) if self.vector else False

    def _flag(self, mask, reason: str) -> None:
        if self.fault is None:
            self.fault = reason
        self.faulted = self.faulted | mask

    # -- interface --------------------------------------------------------------------------
    def begin_trial(self, k: int, reference, x1_0) -> None:
        raise NotImplementedError

    def step(self, i: int, x1, x2):
        raise NotImplementedError

    def end_trial(self, learn=True, reached=None) -> None:
        """Finish the trial; ``learn`` (bool, or per-lane mask) says whether to keep its learning.

        ``reached`` (many lanes): the samples each lane ran before it stopped; the batch runner
        steps a stopped lane on (its output ignored), and a law that learns from a stopped trial
        must learn from that lane's first ``reached`` samples only, as one lane would.
        """
        self.trials_learned += 1 if np.any(learn) else 0

    def signals(self) -> dict:
        """What the controller computed at each sample of the current trial, as arrays."""
        return {name: np.asarray(v) for name, v in self._rec.items()}

    def recorded(self) -> dict:
        """The per-sample record of the current trial as the controller keeps it (name -> list of
        the values of samples 0, 1, ...), without a copy: read it, never change it (an observer that
        reads a block at a time, such as the ILC node's signals, costs nothing per sample)."""
        return self._rec

    def last(self) -> dict:
        return {name: (v[-1] if v else float("nan")) for name, v in self._rec.items()}

    def memory(self) -> dict:
        """The learned profiles (name -> array); empty for a controller that does not learn."""
        return {}

    def load_memory(self, arrays: dict, last_trial: int) -> None:
        if arrays:
            raise ValueError(f"{self.name} learns nothing, got {sorted(arrays)}")
        self.k = last_trial

    def learning_params(self) -> dict:
        """The parameters the learned memory depends on (stored with it, checked on load)."""
        specs = {s.name: s for s in self.PARAMS}
        out = {n: v for n, v in self.params.items() if specs[n].learning}
        out.update(self.spec.as_dict())
        return out

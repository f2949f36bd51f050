"""The compiled step: a trial's per-sample work for every joint in one compiled call per period
(:mod:`pam_offline.compiled_step_jit`), behind the trial runners' interfaces, for the ILC node's
``engine=compiled`` and the simulated plant's (docs/arm.md, "The compiled step").

* :class:`CompiledArmRunner` has pam_core.arm.ArmTrialRunner's interface (prepare/begin,
  ``sample(i, x1, x2)`` with a value per joint, stop, finish -> ArmTrialRecord, signal_rows) and
  :class:`CompiledJointRunner` pam_core.ilc.trial_runner.TrialRunner's (one joint: finish ->
  TrialRecord).  Their rules are TrialRunner's and the arm's one end: the state limits from sample 1,
  the frozen sensor, gap filling (the samples never measured computed first, on states interpolated
  from the last measured one), a guard fault -> every valve at its preload, the end at sample N, an
  outside stop, and learning only from a trial that teaches (pam_core.ilc.trial.learns_from).  The
  arithmetic of a sample is the compiled kernel's (pam_offline.kernel_jit's per-sample law: the law,
  the valve stage and the trial's metrics accumulated sample by sample), and each joint's parameters,
  exponents, shapes, memories' layout and metrics are its pam_offline.kernel.KernelLaw's, so that a
  node on this step gives ``pam_offline --engine kernel``'s summary entries bit for bit, and the
  exact path's to the kernel's tolerance (tests/test_compiled_step.py).
* The controllers stay the memory's owners: at a trial's start their learned eta, varpi and epsN
  (memory()) are read into the step's arrays, and at the end of a trial that teaches what it learned
  goes back into them (load_memory), so that the weight store, a resume and every duty of the
  controller side work as on the exact path.
* :class:`CompiledPlant` steps simulated joints (pam_core.plant.simulator.PlantSimulator's
  constants and draws: x1(0) and rand_1 stay the simulator's) with the kernel's plant period and
  an arm's coupling, for pam_hardware.sim_backend's ``engine=compiled``.

Laws: :data:`COMPILED_CONTROLLERS` (those of the kernel's per-sample arithmetic); any other is
refused in one line (:func:`check_laws`).
"""
from __future__ import annotations

import struct

import numpy as np

from pam_core.arm import ArmTrialRunner, joint_label
from pam_core.ilc.safety import FrozenSensor
from pam_core.ilc.trial import learns_from, make_trace
from pam_core.ilc.trial_runner import TrialRecord, arrival_span, signal_columns
from pam_offline.kernel import KernelLaw, LaneLayout, joint_params, plant_params

COMPILED_CONTROLLERS = ("barrier", "pid")
_JIT = None


def jit():
    """The compiled module: numba loads, and its functions compile (or come from the on-disk cache)
    on first use, called here once on a trial of two samples so that no period of a real trial pays
    for it (every call passes the same types: the one signature of each function)."""
    global _JIT
    if _JIT is None:
        from pam_offline import compiled_step_jit as j
        buf = np.zeros(j.layout(1, 1, 2)[-1])
        j.law_period(0, 0.0, 0.0, buf, 1, 1, 2)
        j.metric_values(0.0, False, 0.0, False, 0.0, 0, 0.0, False, 0.0, False)
        j.plant_period(np.zeros(1 * (4 + j.PP_COLUMNS + 3) + 1), 1, 1, 0, 1e-3, 0.0, 0.0)
        _JIT = j
    return _JIT


def warm_up() -> None:
    """Load (or compile) the compiled step now: before a node's first trial."""
    jit()


def check_laws(laws, names=None) -> None:
    """ValueError (one line) unless every law is one the compiled step runs."""
    for j, law in enumerate(laws):
        if law not in COMPILED_CONTROLLERS:
            who = f"{joint_label(j, names[j])}: " if names else ""
            raise ValueError(f"engine=compiled: {who}controller {law!r} is not compiled (it runs "
                             f"{list(COMPILED_CONTROLLERS)}); engine=exact runs every law")


class _Joint:
    """One joint of a compiled trial with the part of TrialRunner's interface pam_core.arm.ArmTrialRunner
    and an arm's controller side use: its controller (replaced when the learning goes back to the
    store), valve stage, outcome, stop, finish and record."""

    def __init__(self, trial, g, ctrl, valves, limits):
        self.trial, self.g, self.ctrl, self.valves, self.limits = trial, g, ctrl, valves, limits
        self.outcome = None
        self.frozen = None
        self.x1_0 = None

    @property
    def N(self) -> int:
        return self.trial.N

    def stop(self, status: str, reason: str) -> None:
        """TrialRunner.stop: replaces no outcome, or an ok, so that nothing of the trial is taught."""
        if self.outcome is None or self.outcome[0] == "ok":
            self.outcome = (status, reason)

    def finish(self) -> TrialRecord:
        return self.trial._record(self.g)

    def last_signals(self) -> dict:
        return self.trial.last_signals(self.g)

    def signal_rows(self, start: int, names) -> tuple:
        end = int(self.trial.S[self.g, jit().RAN])
        if end <= start:
            return start, np.empty((0, len(names)))
        return end, self.trial._joint_rows(self.g, start, end, names)

    @property
    def begun(self) -> bool:
        return self.trial.begun

    @property
    def next_i(self) -> int:
        return self.trial.next_i

    @property
    def saturated(self) -> int:
        return int(self.trial.S[self.g, jit().SATURATED])

    @property
    def filled(self) -> int:
        return self.trial.filled

    @property
    def longest_gap(self) -> int:
        return self.trial.longest_gap

    @property
    def X1(self) -> np.ndarray:
        """The x1 of the samples computed (their number: len)."""
        j = jit()
        return self.trial.REC[self.g, :int(self.trial.S[self.g, j.RAN]), j.R_X1]


class CompiledArmRunner(ArmTrialRunner):
    """One trial of the joints ``names`` (a controller, valve stage and StateLimits each), sample by
    sample, one compiled call per period: see the module docstring.  The one end, an outside stop,
    finish and the signal rows are ArmTrialRunner's, over the joints' :class:`_Joint` views."""

    # the trial's own state here (ArmTrialRunner reads these off its joints' runners)
    begun, next_i, filled, longest_gap = False, 0, 0, 0

    def __init__(self, names, ctrls, valves, spec, limits, frozen_limit: int = 0):
        check_laws([c.name for c in ctrls], list(names) if len(names) > 1 else None)
        self.spec, self.frozen_limit = spec, int(frozen_limit)
        self.N = spec.samples - 1
        super().__init__(names, [_Joint(self, g, c, v, lim) for g, (c, v, lim) in enumerate(zip(ctrls, valves, limits))])
        barrier = [c for c in ctrls if c.name == "barrier"]
        ms = {c.rbf.m for c in barrier}
        if len(ms) > 1:
            raise ValueError(f"engine=compiled: the joints' laws have different numbers of RBF centres {sorted(ms)}")
        self.m = ms.pop() if ms else 1
        self.n = n = spec.samples
        j = self._j = jit()
        J = self.J = len(ctrls)
        self.shape = (J, self.m, n)
        self.buf = np.zeros(j.layout(*self.shape)[-1])
        # every page written now, at the node's start: np.zeros maps them lazily (numpy asks for huge
        # pages above 4 MB), and the first sample of the first trial took the page faults of the
        # buffer it touched (a 4-joint arm's 9.4 MB: 2.6-5 ms for that one sample, measured)
        self.buf.fill(0.0)
        self.X, self.P, self.S, self.TAB, self.MEM, self.REC, _ = (
            np.ndarray(v.shape, buffer=self.buf, offset=o * 8)
            for v, o in zip(j.views(self.buf, *self.shape), j.layout(*self.shape)))
        m = self.m
        # the memories in the kernel's layout (pam_offline.kernel.Memories, a lane per joint)
        self.learned, self.learning = ({"eta": mem[:, :m], "varpi": mem[:, m], "epsN": mem[:, m + 1]} for mem in self.MEM)
        self.laws = [KernelLaw(c.name, c, v, lim, spec) for c, v, lim in zip(ctrls, valves, limits)]
        self.P[:j.B1_STEP] = joint_params([law.law_params for law in self.laws])
        for g, law in enumerate(self.laws):
            self.TAB[g, j.H1], self.TAB[g, j.H2], self.TAB[g, j.LATE] = law.h1, law.h2, law.late
            if law.law != 2:
                self.P[j.M, g] = m
                self.P[j.B1_STEP, g], self.P[j.B2_STEP, g] = law.rbf_step or (0.0, 0.0)
                self.P[j.CENTRES:, g] = np.column_stack(law.rbf_abc).ravel()
        self._period = j.law_period
        self.k = None
        self.outcome = None
        self.begun = False
        self.next_i = 0
        self.filled = self.longest_gap = 0
        self.references = []

    # -- trial start ------------------------------------------------------------------------------
    def prepare(self, k: int, references, x1_0_hints=None) -> None:
        """Trial k of every joint (``references``: a ReferenceSamples per joint, or an ArmSamples);
        the x1(0) hints are not needed: e1(0) is the measured x1 of sample 0."""
        j = jit()
        self.k, self.outcome, self.begun = int(k), None, False
        self.references = list(getattr(references, "joints", references))
        self.next_i = self.filled = self.longest_gap = 0
        S, m = self.S, self.m
        S[:] = 0.0
        S[:, [j.J, j.MAX_E1, j.MAX_E2, j.MAX_U]] = -np.inf
        for g, (r, ref) in enumerate(zip(self.runners, self.references)):
            r.outcome, r.x1_0, r.frozen = None, None, FrozenSensor(self.frozen_limit)
            if len(ref) != self.n:          # a trial of other facts: the controller side ends it unbegun
                continue
            S[g, j.LAST_L] = S[g, j.LAST_R] = r.valves.u_o
            S[g, j.UPS] = r.ctrl.params.get("mu", 0.0) * (k + 1) * (k + 2)                # (42)
            self.TAB[g, j.X1D], self.TAB[g, j.X2D] = ref.x1d, ref.x2d
            law = self.laws[g]
            if law.law != 2:
                K, expK = law.exponents(ref)                                           # (38)
                self.TAB[g, j.TAB_ROWS:j.TAB_ROWS + m] = K
                S[g, j.TWO_EXP] = expK is not None
                if expK is not None:
                    self.TAB[g, j.TAB_ROWS + m:] = expK
                law.memory_into(r.ctrl.memory(), self.learned, g)

    def begin(self, k: int, references, x1_0) -> None:
        self.prepare(k, references, x1_0)

    # -- one period -------------------------------------------------------------------------------
    def sample(self, i: int, x1, x2) -> tuple[list, list]:
        """Sample i of every joint with its measured state: ([u_l_j], [u_r_j]); every joint's
        preload voltage from the sample that ended the trial on."""
        if self.outcome is not None:
            return self._preload()
        if not self.begun:
            self._first(x1)
        if (i if i < self.N else self.N) < self.next_i:     # a sample already computed (a late or repeated state)
            return self._command(self.next_i - 1, len(x1))
        last, start = arrival_span(self, i)
        if self.frozen_limit:
            self._frozen(x1, x2, last + 1 - start)
        if last == start:
            if self.J > 1:
                self.X[1:, 0], self.X[1:, 1] = x1[1:], x2[1:]
            stopped, u_l, u_r = self._period(last, float(x1[0]), float(x2[0]), self.buf, self.J, self.m, self.n)
        else:
            stopped, u_l, u_r = self._gap(start, last, x1, x2)
        self.next_i = last + 1
        if stopped:
            self._own_ends()
            self._one_end(min(i, self.N))
            if self.outcome is not None:
                return self._preload()
        if self.J == 1:
            return [u_l], [u_r]
        return self._command(last, self.J)

    def _first(self, x1) -> None:
        """The trial's first state: every joint's measured x1(0) and e1(0), (28)."""
        j = self._j
        for g, r in enumerate(self.runners):
            r.x1_0 = x1[g]
            self.S[g, j.E1_0] = x1[g] - self.TAB[g, j.X1D, 0]
        self.begun = True

    def _command(self, i: int, joints: int) -> tuple[list, list]:
        """([u_l_j], [u_r_j]) the trial commanded at computed sample i."""
        j = jit()
        rec = self.REC[:joints, i]
        return rec[:, j.R_UL].tolist(), rec[:, j.R_UR].tolist()

    def _frozen(self, x1, x2, samples: int) -> None:
        """The frozen-sensor rule per joint: a joint whose reading repeats is aborted, never computed
        (a joint that ended before is not: its outcome stands)."""
        for g, r in enumerate(self.runners):
            if r.frozen.update(x1[g], x2[g], samples) and self.S[g, self._j.OUTCOME] == self._j.RUNNING:
                self.S[g, self._j.OUTCOME] = -1.0            # frozen: the step skips it; its outcome is set here
                r.outcome = ("aborted", f"frozen sensor: the same joint state x1={x1[g]!r}, x2={x2[g]!r} for "
                                        f"{r.frozen.run} samples (limit {self.frozen_limit} samples)")

    def _gap(self, start: int, last: int, x1, x2) -> tuple:
        """Samples start .. last: the unmeasured ones on states interpolated linearly between the last
        measured one and this one (a gap at the very start has no anchor: this state)."""
        j, X, S = jit(), self.X, self.S
        anchored = [start > 0 and S[g, j.RAN] == start for g in range(len(self.runners))]
        a1 = self.REC[:, start - 1, j.R_X1].copy() if start > 0 else np.asarray(x1, dtype=float)
        a2 = self.REC[:, start - 1, j.R_X2].copy() if start > 0 else np.asarray(x2, dtype=float)
        span = last - start + 1
        for i in range(start, last + 1):
            for g in range(len(self.runners)):
                if i < last and anchored[g]:
                    w = (i - start + 1) / span
                    X[g, 0], X[g, 1] = a1[g] + w * (x1[g] - a1[g]), a2[g] + w * (x2[g] - a2[g])
                else:
                    X[g, 0], X[g, 1] = x1[g], x2[g]
            out = self._period(i, float(X[0, 0]), float(X[0, 1]), self.buf, *self.shape)
            if out[0]:
                self._own_ends()         # while X holds the state a joint diverged on
        return out

    def _own_ends(self) -> None:
        """Each joint's own end (its outcome from the compiled step), as TrialRunner words it."""
        j = jit()
        for g, r in enumerate(self.runners):
            code = self.S[g, j.OUTCOME]
            if r.outcome is not None or code == j.RUNNING:
                continue
            if code == j.DONE:
                r.outcome = ("ok", "")
            else:
                status = "aborted" if code == j.ABORTED else "diverged"
                r.outcome = (status, self.laws[g].end_reason(status, self.S[g, j.FAULT_EPS1], *self.X[g]))

    def _preload(self) -> tuple[list, list]:
        u_o = [r.valves.u_o for r in self.runners]
        return u_o, list(u_o)

    # -- the record, for observers ------------------------------------------------------------------
    def last_signals(self, g: int) -> dict:
        """Joint g's law's signals at its last computed sample (NaN before one)."""
        ran = int(self.S[g, jit().RAN])
        cols = self._signal_columns(self.runners[g].ctrl)
        if ran == 0:
            return {n: float("nan") for n in cols}
        return {n: float(self.REC[g, ran - 1, c]) for n, c in cols.items()}

    @staticmethod
    def _signal_columns(ctrl) -> dict:
        j = jit()
        if ctrl.name == "pid":
            return {"u": j.R_U}
        return {"eps1": j.R_EPS1, "eps2": j.R_EPS2, "e1s": j.R_E1S, "e2s": j.R_E2S, "s": j.R_S, "u_i": j.R_UI,
                "u_r": j.R_URB, "u": j.R_U, "margin": j.R_MARGIN}

    def _joint_rows(self, g: int, start: int, end: int, names) -> np.ndarray:
        """Joint g's samples start .. end-1 with the columns ``names`` (TrialRunner.signal_rows')."""
        j, ref = jit(), self.references[g]
        cols = {"x1": j.R_X1, "x2": j.R_X2, "valve_left": j.R_UL, "valve_right": j.R_UR,
                **self._signal_columns(self.runners[g].ctrl)}
        rec = self.REC[g, start:end]
        rows = signal_columns(start, end, self.k, names, lambda name: getattr(ref, name)[start:end]
                              if name in ("x1d", "x2d") else rec[:, cols[name]])
        if self.runners[g].outcome is not None and end == int(self.S[g, j.RAN]) and end > start:
            u_o = self.runners[g].valves.u_o                  # the sample that ended it: the preload
            for c, name in enumerate(names):
                if name in ("valve_left", "valve_right"):
                    rows[-1, c] = u_o
        return rows

    # -- trial end ----------------------------------------------------------------------------------
    def _record(self, g: int) -> TrialRecord:
        """Joint g's TrialRecord: its metrics as the kernel gives them, and its learning into its controller."""
        j, r, S = jit(), self.runners[g], self.S[g]
        status, reason = r.outcome
        taught = False
        if self.begun:
            taught = bool(learns_from(r.ctrl, status))
            if taught and r.ctrl.name == "barrier":
                r.ctrl.load_memory(self.laws[g].memory_of(self.learning, g), self.k)
            r.ctrl.trials_learned += 1 if taught else 0
        n = int(S[j.RAN])
        rec, ref = self.REC[g, :n], self.references[g]
        values = j.metric_values(S[j.J], S[j.NAN_J] != 0.0, S[j.MAX_E1], S[j.NAN_E1] != 0.0, S[j.SUM_E1_SQ],
                               int(S[j.N_LATE]), S[j.MAX_E2], S[j.NAN_E2] != 0.0, S[j.MAX_U], S[j.NAN_U] != 0.0)
        metrics = self.laws[g].metrics((*values, S[j.TV_U]), n, status)
        x1_0 = r.x1_0 if r.x1_0 is not None else float("nan")
        cols = [rec[:, c].copy() for c in (j.R_X1, j.R_X2, j.R_U, j.R_UL, j.R_UR)]
        trace = make_trace(self.spec, ref, x1_0, *cols)
        entry = {"k": self.k, "x1_0": float(x1_0), **metrics, "status": status, "reason": reason,
                 "saturated": int(S[j.SATURATED]), "reference": ref.name, "filled_samples": int(self.filled)}
        columns = dict(zip(("x1", "x2", "u", "u_l", "u_r"), cols),
                       x1d=ref.x1d[:n], x2d=ref.x2d[:n], dx2d=ref.dx2d[:n])
        return TrialRecord(self.k, status, reason, entry, metrics, trace, columns, self.begun, taught, n)

class CompiledJointRunner(CompiledArmRunner):
    """One joint's compiled trial with TrialRunner's interface (scalars in and out, finish ->
    TrialRecord), the object ControllerSide drives with ``engine=compiled``."""

    def __init__(self, ctrl, valves, spec, limits, frozen_limit: int = 0):
        super().__init__(["joint"], [ctrl], [valves], spec, [limits], frozen_limit)
        self._x1, self._x2 = [0.0], [0.0]
        self._sample = CompiledArmRunner.sample.__get__(self)      # the arm's, bound once

    @property
    def ctrl(self):
        return self.runners[0].ctrl

    @ctrl.setter
    def ctrl(self, ctrl) -> None:
        self.runners[0].ctrl = ctrl

    @property
    def valves(self):
        return self.runners[0].valves

    @property
    def reference(self):
        return self.references[0]

    def prepare(self, k: int, reference, x1_0_hint=None) -> None:
        super().prepare(k, [reference])

    def begin(self, k: int, reference, x1_0) -> None:
        self.prepare(k, reference, x1_0)

    def sample(self, i: int, x1: float, x2: float):
        self._x1[0], self._x2[0] = x1, x2
        u_l, u_r = self._sample(i, self._x1, self._x2)
        return u_l[0], u_r[0]

    def last_signals(self, g: int = 0) -> dict:
        return super().last_signals(g)

    def _one_end(self, i: int) -> None:
        """One joint: its own outcome is the trial's (TrialRunner's words, no joint named)."""
        self.outcome = self.runners[0].outcome

    def signal_rows(self, start: int, names) -> tuple:
        end = int(self.S[0, jit().RAN])
        if end <= start:
            return start, np.empty((0, len(names)))
        return end, self._joint_rows(0, start, end, names)

    def finish(self, status: str | None = None, reason: str = "") -> TrialRecord:
        return super().finish(status, reason).joints[0]


def lone_runner(ctrl, valves, spec, limits, frozen_limit: int = 0) -> CompiledJointRunner:
    """The compiled runner of one joint (what ControllerSide builds with engine=compiled)."""
    return CompiledJointRunner(ctrl, valves, spec, limits, frozen_limit)


def arm_runner(names, ctrls, valves, spec, limits, frozen_limit: int = 0) -> CompiledArmRunner:
    """The compiled runner of an arm's joints (what ArmControllerSide builds with engine=compiled)."""
    return CompiledArmRunner(names, ctrls, valves, spec, limits, frozen_limit)


class CompiledPlant:
    """Simulated joints (their PlantSimulators: constants, draws, the state they are homed to)
    stepped by the kernel's plant period, one compiled call per read, with the coupling (k_c, d_c)
    of neighbouring joints and each joint's end stop (SimBackend's rule).  A period's voltages go
    into the kernel's buffer in one struct call, its draws and the state through a memoryview of
    it (no numpy element access per joint)."""

    def __init__(self, sims, coupling=None):
        self.sims = list(sims)
        layout = LaneLayout.of(1, coupling)            # the kernel's: k_c, d_c of neighbouring joints
        self.k_c, self.d_c = layout.k_c, layout.d_c
        self.stops = [s.params.angle_limit() for s in self.sims]
        self.dt = float(self.sims[0].dt)
        self.i = 0
        self._voltages = struct.Struct(f"={2 * len(self.sims)}d")    # u_l then u_r: adjacent in the buffer
        self._next_rands = [s._next_rand for s in self.sims]
        self._room(1)

    def _room(self, periods: int) -> None:
        """A buffer for ``periods`` periods' draws (the state and constants carried over)."""
        j, J = jit(), len(self.sims)
        old = getattr(self, "buf", None)
        self.buf = np.zeros(J * (4 + j.PP_COLUMNS + 3) + periods * J)
        if old is not None:
            self.buf[:J * (4 + j.PP_COLUMNS)] = old[:J * (4 + j.PP_COLUMNS)]
        self.periods = periods
        self.X, self.PP, self.ul, self.ur, _, self.rand = (
            np.ndarray(v.shape, buffer=self.buf, offset=(v.ctypes.data - self.buf.ctypes.data))
            for v in j.plant_views(self.buf, J, periods))
        self._mem = memoryview(self.buf)                              # X[g] at 4 g, rand[p, g] at _at_rand + p J + g
        self._at_u = self.ul.ctypes.data - self.buf.ctypes.data       # u_l's byte offset
        self._at_rand = (self.rand.ctypes.data - self.buf.ctypes.data) // self.buf.itemsize
        self._period = j.plant_period

    def homed(self) -> None:
        """After every simulator's reset: its constants (a changed disturbance applies from a reset),
        its state, and the period count from which the kernel refreshes sin and cos."""
        for g, (s, stop) in enumerate(zip(self.sims, self.stops)):
            self.PP[g] = (*plant_params(s, s._dist_coeffs), stop)
            self.X[g] = (s.x1, s.x2, 0.0, 1.0)
        self.i = 0

    def step(self, u_l, u_r, periods: int = 1) -> None:
        """``periods`` control periods with the voltages (u_l_j, u_r_j) held; the simulators' x1, x2 follow."""
        if periods <= 0:
            return
        if periods > self.periods:
            self._room(periods)
        mem, sims, J = self._mem, self.sims, len(self.sims)
        self._voltages.pack_into(self.buf, self._at_u, *u_l, *u_r)
        at = self._at_rand
        for _ in range(periods):                        # each joint's draws from its own stream
            for g, next_rand in enumerate(self._next_rands):
                mem[at + g] = next_rand()
            at += J
        self._period(self.buf, J, int(periods), self.i, self.dt, self.k_c, self.d_c)
        self.i += periods
        x = 0
        for s in sims:
            s.x1, s.x2 = mem[x], mem[x + 1]
            s.t += s.dt * periods
            x += 4

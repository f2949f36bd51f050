"""The paper's law (29)-(46) with reference-indexed memory, a learned initial-error term and a
zero-phase Q-filter: ``barrier_rim``.  Same per-sample law as :mod:`barrier` (it subclasses
it), three additions (docs/learning-law.md says why the barrier property (t1) survives each):

1. Reference-indexed memory.  One set of learned profiles eta(t), varpi(t), epsN(t), theta(t)
   per reference, keyed by ``ReferenceSamples.name``: trial k reads sat(.) of the profiles the
   last trial that ran *the same reference* left, (43)-(45), instead of those of trial k-1
   (which, with (74)-(75), ran the other reference).
2. The non-repeating initial error.  The function (37) contains d e2*/dt, which scales with
   the random e1(0) and is not among the RBF inputs X.  The known signals of (29)-(30)
       z(t) = [e1*(t), e2*(t), d e2*/dt (t)] = e1(0) [h1, h2, h3](t)
   are extra regressors with weights learned in the difference form of (43) and read through
   the saturation (46):
       theta_k(t) = sat(theta_{k'}(t)) + gamma_4 s(t) z(t),  added to eta_k^T psi in (41).
   Their ideal weight is time- and trial-invariant (about -[u_o xi_1, xi_2, 1] / g_1), so a
   time-invariant part of theta is learned from every sample: after each learning trial the
   stored theta(t) is replaced by its mean over [0, t_delta] (``theta_mode = constant``), or
   kept as a profile (``theta_mode = profile``).
3. A zero-phase Q-filter of the stored profiles between trials: a Gaussian kernel (a
   forward-backward filter is equivalent), unit DC gain, 0 < Q(f) <= 1, -3 dB at
   ``q_cutoff_hz``; 0 turns it off.  A positive kernel of unit sum averages, so it never
   raises a profile's peak, and with Q(f) <= 1 never its energy.

The input's total variation per trial (``tv_u`` of :mod:`pam_core.ilc.metrics`) measures chatter.
"""
from __future__ import annotations

import re
import zlib
from dataclasses import replace

import numpy as np

from pam_core.ilc.controllers.barrier import BarrierController, sat
from pam_core.ilc.controllers.base import ParamSpec
from pam_core.ilc.error_tracking import shapes

_NAME_OK = re.compile(r"^[A-Za-z0-9_-]+$")
FIELDS = ("eta", "varpi", "epsN", "theta")
THETA_MODES = ("constant", "profile")


def memory_key(reference_name: str) -> str:
    """A weight-store-safe key ([A-Za-z0-9_-], at most 64 characters) for a reference name,
    one-to-one in practice: a short name already made of those characters is its own key; any
    other is sanitised, shortened and gets the CRC-32 of the exact name appended (so 'a b' and
    'a_b' stay apart)."""
    if _NAME_OK.match(reference_name) and len(reference_name) <= 64:
        return reference_name
    clean = re.sub(r"[^A-Za-z0-9_-]+", "_", reference_name).strip("_")[:48] or "unnamed"
    return f"{clean}-{zlib.crc32(reference_name.encode('utf-8')):08x}"


def gaussian_kernel(cutoff_hz: float, dt: float) -> np.ndarray:
    """Samples of a unit-sum Gaussian whose frequency response exp(-2 pi^2 sigma^2 f^2) is
    1/sqrt(2) (-3 dB) at ``cutoff_hz``; truncated at +-4 sigma."""
    if not cutoff_hz > 0.0:
        raise ValueError(f"cutoff must be > 0, got {cutoff_hz}")
    sigma = np.sqrt(np.log(2.0)) / (2.0 * np.pi * cutoff_hz) / dt      # in samples: Q(fc)^2 = 1/2
    half = max(1, int(np.ceil(4.0 * sigma)))
    n = np.arange(-half, half + 1)
    k = np.exp(-0.5 * (n / sigma) ** 2)
    return k / k.sum()


def zero_phase_filter(profile: np.ndarray, kernel: np.ndarray, axis: int) -> np.ndarray:
    """The symmetric FIR ``kernel`` applied along ``axis`` of ``profile``, centred (no delay:
    zero phase), with odd reflection about both end samples (as scipy's filtfilt pads), which
    keeps the end values and linear trends."""
    x = np.moveaxis(np.asarray(profile, dtype=float), axis, -1)
    half = len(kernel) // 2
    n = x.shape[-1]
    pad = min(half, n - 1)
    head = 2.0 * x[..., :1] - x[..., pad:0:-1]
    tail = 2.0 * x[..., -1:] - x[..., -2:-pad - 2:-1]
    xp = np.concatenate([head, x, tail], axis=-1)
    if pad < half:                              # very short profile: extend with end values
        xp = np.concatenate([np.repeat(xp[..., :1], half - pad, -1), xp,
                             np.repeat(xp[..., -1:], half - pad, -1)], axis=-1)
    rows = xp.reshape(-1, xp.shape[-1])
    out = np.stack([np.convolve(r, kernel, mode="valid") for r in rows]).reshape(x.shape)
    return np.moveaxis(out, -1, axis)


# Defaults that differ from the paper's law (measured on the Section VI setup, docs/learning-law.md):
# with a memory of its own per reference eta may learn faster; the in-trial part gamma_1 s |psi|^2
# of (43) then supplies the gain on s that lambda_s gave (both amplify the random disturbance into
# the input's total variation); varpi estimates g_2/g_1 ~ 0.008, but (44) drifts it to -varpi_bar
# (s u_i < 0), so a bound near the estimate keeps the robust term u_r (42) from chattering.
_DEFAULTS = {
    "gamma_1": (17.0, "(43) learning rate of the RBF weights eta (paper: 5)"),
    "lambda_s": (1.0, "(41) gain on s (paper: 5)"),
    "varpi_bar": (0.02, "(46) saturation bound of varpi, the estimate of g_2/g_1; open in the paper"),
}


def _with_defaults(specs):
    return tuple(replace(s, default=_DEFAULTS[s.name][0], description=_DEFAULTS[s.name][1])
                 if s.name in _DEFAULTS else s for s in specs)


class ReferenceIndexedBarrierController(BarrierController):
    name = "barrier_rim"
    PARAMS = _with_defaults(BarrierController.PARAMS) + (
        ParamSpec("gamma_4", 100.0, "learning rate of the initial-error weights theta on the regressors "
                                  "z = [e1*, e2*, d e2*/dt] of (29)-(30), in the difference form of (43)",
                  0.0, 1e4),
        ParamSpec("theta_bar", 50.0, "(46) saturation bound of each initial-error weight theta_j", 0.0, 1e6),
        ParamSpec("theta_mode", "constant", "stored theta: its mean over [0, t_delta] (constant: the ideal "
                                            "weight is time-invariant) or the per-sample profile",
                  choices=THETA_MODES),
        ParamSpec("q_cutoff_hz", 7.0, "-3 dB cut-off of the zero-phase Q-filter of the stored profiles "
                                       "between trials; 0 turns the filter off", 0.0, 500.0),
    )

    def __init__(self, params, spec, lanes=None):
        super().__init__(params, spec, lanes)
        h1, h2, h3 = shapes(spec.t, spec.t_delta)
        self._z_shapes = np.stack([h1, h2, h3])                   # z = e1(0) [h1, h2, h3]
        # z = 0 from sample self._i_delta on (set by BarrierController: (29)-(30) vanish there too)
        self._kernel = (gaussian_kernel(self.params["q_cutoff_hz"], spec.dt)
                        if self.params["q_cutoff_hz"] > 0.0 else None)
        self._time_axis = -2 if self.vector else -1
        self._memories: dict[str, dict] = {}
        self.theta = self._zeros_profile(3)      # eta, varpi, epsN, theta: set per trial by _select

    # -- the memory of one reference ---------------------------------------------------------
    def _blank(self) -> dict:
        return {"eta": self._zeros_profile(self.rbf.m, time_major=True), "varpi": self._zeros_profile(),
                "epsN": self._zeros_profile(), "theta": self._zeros_profile(3)}

    def _memory_for(self, reference_name: str) -> dict:
        key = memory_key(reference_name)
        if key not in self._memories:
            self._memories[key] = self._blank()
        return self._memories[key]

    def _select(self, mem: dict) -> None:
        """Point the law's profiles at one reference's memory (updated in place by end_trial)."""
        self.eta, self.varpi, self.epsN, self.theta = (mem[f] for f in FIELDS)

    # -- trial lifecycle ---------------------------------------------------------------------
    def begin_trial(self, k, reference, x1_0) -> None:
        self._select(self._memory_for(reference.name))
        super().begin_trial(k, reference, x1_0)
        nd = self._i_delta
        e1_0 = self.e1_0
        if self.vector:
            self._z = [h[:nd, None] * e1_0[None, :] for h in self._z_shapes]
        else:
            self._z = [(h[:nd] * e1_0).tolist() for h in self._z_shapes]
        theta_prev = sat(self.theta, self.params["theta_bar"])             # (46)
        self._theta_prev = [self._as_loop(row) for row in theta_prev]
        self._theta_new = theta_prev.copy()
        if not self.vector:
            self._theta_new = [row.tolist() for row in self._theta_new]

    def _extra_terms(self, i, s):
        """theta_k^T z at sample i, updating theta_k(t_i) = sat(theta_{k'}(t_i)) + gamma_4 s z."""
        if i >= self._i_delta:
            return None
        g4s = self.params["gamma_4"] * s
        total = 0.0
        for j in range(3):
            z = self._z[j][i]
            theta = self._theta_prev[j][i] + g4s * z
            self._theta_new[j][i] = theta
            total = total + theta * z
        return total

    def end_trial(self, learn=True, reached=None) -> None:
        """The paper's update of eta, varpi, epsN (in this reference's memory), theta the same
        way, then theta's time-invariant part (``constant``) and the Q-filter of every profile
        of the lanes that learned."""
        n = self._last_i + 1
        super().end_trial(learn, reached)
        if n <= 0:
            return
        theta_new = np.asarray(self._theta_new)
        if self.vector:
            keep = np.broadcast_to(np.asarray(learn, dtype=bool) & ~self.faulted, (self.lanes,))
        else:
            keep = np.asarray(bool(learn) and not self.faulted)
        if not keep.any():
            return
        self.theta[:, :n] = np.where(keep, theta_new[:, :n], self.theta[:, :n])
        nd = self._i_delta
        if self.params["theta_mode"] == "constant":
            mean = self.theta[:, :nd].mean(axis=1, keepdims=True)
            self.theta[:] = np.where(keep, mean, self.theta)
        for f in FIELDS:
            if f == "theta" and self.params["theta_mode"] == "constant":
                continue
            if self._kernel is not None:
                prof = getattr(self, f)
                prof[...] = np.where(keep, zero_phase_filter(prof, self._kernel, self._time_axis), prof)

    # -- weight store ------------------------------------------------------------------------
    def memory(self) -> dict:
        """Every reference's profiles, as ``<field>.<reference key>`` -> array."""
        return {f"{f}.{key}": mem[f].copy() for key, mem in sorted(self._memories.items()) for f in FIELDS}

    def memory_shape(self, name: str) -> tuple:
        """The shape entry ``name`` (``<field>.<reference key>``) of the memory must have: the
        memory grows with the references met, so a store checks names one by one."""
        field, sep, key = name.partition(".")
        if not sep or field not in FIELDS or not _NAME_OK.match(key):
            raise ValueError(f"{self.name} memory: unexpected entry {name!r} "
                             f"(expected <{'|'.join(FIELDS)}>.<reference key>)")
        lead = {"eta": (self.rbf.m,), "theta": (3,)}.get(field, ())
        return lead + ((self.spec.samples, self.lanes) if self.vector else (self.spec.samples,))

    def load_memory(self, arrays: dict, last_trial: int) -> None:
        loaded: dict[str, dict] = {}
        for name, value in arrays.items():
            shape = self.memory_shape(name)
            field, _, key = name.partition(".")
            a = np.asarray(value, dtype=float)
            if a.shape != shape:
                raise ValueError(f"{self.name} memory {name!r} has shape {a.shape}, "
                                 f"this controller needs {shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{self.name} memory {name!r} holds non-finite values")
            loaded.setdefault(key, {})[field] = np.array(a)
        for key, mem in loaded.items():
            missing = set(FIELDS) - set(mem)
            if missing:
                raise ValueError(f"{self.name} memory for reference {key!r} lacks {sorted(missing)}")
        self._memories = loaded
        self.k = last_trial

"""The paper's controller: error-tracking barrier neuro-adaptive ILC, eqs. (29)-(46).

Per sample t_i of trial k (x = measured state, reference x1d, x2d, dx2d):
    e1 = x1 - x1d,  e2 = x2 - x2d                                 (Section IV; e2 misprinted)
    e1*, e2* from (29)-(30);  eps1 = e1 - e1*,  eps2 = e2 - e2*
    s = c eps1 + eps2                                                                   (34)
    psi = RBF(X),  X = [x1, x2, x1d, x2d, dx2d]                                         (38)
    eta_k   = sat(eta_{k-1})   + gamma_1 s psi                                          (43)
    u_i     = -b^2 eps1 / (b^2 - eps1^2)^2 - lambda_s s - eta_k^T psi                   (41)
    varpi_k = sat(varpi_{k-1}) + gamma_2 s x1^2 u_i                                     (44)
    epsN_k  = sat(epsN_{k-1})  + gamma_3 |s|                                            (45)
    u_r     = -varpi_k x1^2 u_i tanh(s varpi_k x1^2 u_i upsilon)
              - epsN_k tanh(s epsN_k upsilon),   upsilon = mu (k+1)(k+2)                (42)
    u       = u_i + u_r                                                                 (40)
eta, varpi, epsN are functions of trial time: one value per sample, carried from the last
trial that completed to the next one (eta_{-1} = varpi_{-1} = epsN_{-1} = 0).  sat(.) of (46)
is applied to the carried profile, at trial start (eta on many lanes: block by block, as the
loop reaches each sample; the same values).

The barrier term is never evaluated at |eps1| >= b_eps: when |eps1| reaches
(1 - guard_margin) b_eps the controller flags a fault and returns the safe output u = 0.
"""
from __future__ import annotations

import numpy as np

from pam_core.ilc.controllers.base import Controller, ParamSpec
from pam_core.ilc.error_tracking import shapes
from pam_core.ilc.rbf import LAYOUTS, RbfLayer, centres_for


def sat(beta, bound: float):
    """(46): sign(beta) min(bound, |beta|), element-wise."""
    return np.clip(beta, -bound, bound)


class BarrierController(Controller):
    name = "barrier"
    PARAMS = (
        ParamSpec("c", 5.0, "(34) s = c eps1 + eps2; open in the paper", 1e-6, 1e4),
        ParamSpec("lambda_s", 5.0, "(41) gain on s", 1e-9, 1e4),
        ParamSpec("mu", 0.1, "(42) upsilon = mu (k+1)(k+2)", 1e-9, 1e6),
        ParamSpec("gamma_1", 5.0, "(43) learning rate of the RBF weights eta", 0.0, 1e4),
        ParamSpec("gamma_2", 1.0, "(44) learning rate of varpi", 0.0, 1e4),
        ParamSpec("gamma_3", 0.05, "(45) learning rate of epsN", 0.0, 1e4),
        ParamSpec("eta_bar", 20.0, "(46) saturation bound of each eta_j; open in the paper", 0.0, 1e6),
        ParamSpec("varpi_bar", 10.0, "(46) saturation bound of varpi; open in the paper", 0.0, 1e6),
        ParamSpec("epsN_bar", 2.0, "(46) saturation bound of epsN; open in the paper", 0.0, 1e6),
        ParamSpec("rbf_m", 5, "(38) number of RBF centres", 1, 1000),
        ParamSpec("rbf_layout", "diagonal", "(38) centre layout for the 5-D input; open in the paper",
                  choices=LAYOUTS),
        ParamSpec("rbf_low", -2.0, "(38) lower end of the centre range", -1e3, 1e3),
        ParamSpec("rbf_high", 2.0, "(38) upper end of the centre range", -1e3, 1e3),
        ParamSpec("rbf_width", 3.0, "(38) width b_j of every centre", 1e-6, 1e6),
        ParamSpec("guard_margin", 0.02, "abort when |eps1| >= (1 - guard_margin) b_eps", 0.0, 0.99,
                  learning=False),
    )
    SIGNALS = ("eps1", "eps2", "e1s", "e2s", "s", "u_i", "u_r", "u", "margin")

    def __init__(self, params, spec, lanes=None):
        super().__init__(params, spec, lanes)
        p = self.params
        if not p["rbf_low"] < p["rbf_high"]:
            raise ValueError(f"barrier: rbf_low={p['rbf_low']} must be below rbf_high={p['rbf_high']}")
        self.rbf = RbfLayer(centres_for(p["rbf_layout"], p["rbf_m"], p["rbf_low"], p["rbf_high"]),
                            p["rbf_width"])
        self._h1, self._h2, _ = (h.tolist() for h in shapes(spec.t, spec.t_delta))
        # (29)-(30) vanish from this sample on (t_i > t_delta)
        self._i_delta = int(np.searchsorted(spec.t, spec.t_delta, side="right"))
        self._zero = np.zeros(lanes) if self.vector else 0.0
        self.eta = self._zeros_profile(self.rbf.m, time_major=True)   # eta_{k-1}(t), eta_{-1} = 0
        self.varpi = self._zeros_profile()               # varpi_{k-1}(t)
        self.epsN = self._zeros_profile()                # epsN_{k-1}(t)
        self._lane_buffers = {}                          # many lanes: per-trial arrays, reused
        self.clips = 0

    # -- trial lifecycle --------------------------------------------------------------------
    def begin_trial(self, k, reference, x1_0) -> None:
        p = self.params
        if len(reference) != self.spec.samples:
            raise ValueError(f"reference has {len(reference)} samples, the trial has {self.spec.samples}")
        self.k = k
        self.upsilon = p["mu"] * (k + 1) * (k + 2)                           # (42)
        self._x1d = reference.x1d.tolist()
        self._x2d = reference.x2d.tolist()
        K = self.rbf.exponent_offsets(reference.x1d, reference.x2d, reference.dx2d)    # (38)
        e1_0 = np.asarray(x1_0, dtype=float) - reference.x1d[0]              # e1(0), (28)
        self.e1_0 = e1_0 if self.vector else float(e1_0)
        # sat() of (46) on what trial k-1 learned, once for the whole profile, (43)-(45)
        if self.vector:
            # many lanes, time-major: sample i of eta is one (m, lanes) block, all centres at once;
            # sat() of (46) is applied block by block in the loop (no pass over the whole profile)
            self._eta_prev = np.ascontiguousarray(self.eta.transpose(1, 0, 2))   # a view when time-major
            self._eta_new = self._lane_buffer("eta_new", self._eta_prev.shape)
            self._K = np.ascontiguousarray(K.T)[:, :, None]                 # (N, m, 1)
            self._varpi_prev = sat(self.varpi, p["varpi_bar"])
            self._epsN_prev = sat(self.epsN, p["epsN_bar"])
            self._varpi_new = self._lane_buffer("varpi_new", self.varpi.shape)
            self._epsN_new = self._lane_buffer("epsN_new", self.epsN.shape)
            self._rbf_term = self._rbf_term_lanes
        else:
            self._K = K.tolist()
            self._eta_prev = [sat(row, p["eta_bar"]).tolist() for row in self.eta]
            self._varpi_prev = sat(self.varpi, p["varpi_bar"]).tolist()
            self._epsN_prev = sat(self.epsN, p["epsN_bar"]).tolist()
            self._eta_new = self._zeros_profile(self.rbf.m).tolist()
            self._varpi_new = self._zeros_profile().tolist()
            self._epsN_new = self._zeros_profile().tolist()
            self._rbf_term = self._rbf_term_scalar
        self._last_i = -1
        self._start_recording()

    def step(self, i, x1, x2):
        p = self.params
        xp = self.xp
        rec = self._rec
        b = self.spec.b_eps
        if i < self._i_delta:
            e1s = self.e1_0 * self._h1[i]                                    # (29)
            e2s = self.e1_0 * self._h2[i]                                    # (30)
            eps1 = x1 - self._x1d[i] - e1s
            eps2 = x2 - self._x2d[i] - e2s
        else:                                # e1* = e2* = 0 for t > t_delta: eps = e
            e1s = e2s = self._zero
            eps1 = x1 - self._x1d[i]
            eps2 = x2 - self._x2d[i]
        s = p["c"] * eps1 + eps2                                             # (34)
        a = abs(eps1)
        limit = (1.0 - p["guard_margin"]) * b
        over = a >= limit
        if xp.any(over):
            self.clips += 1
            self._flag(over, f"barrier margin: |eps1|={float(np.max(a)):.4f} >= "
                             f"{limit:.4f} = (1 - guard_margin) b_eps")
            if not self.vector:
                if self.keep_signals:
                    for name, v in zip(self.SIGNALS, (eps1, eps2, e1s, e2s, s, 0.0, 0.0, 0.0, b - a)):
                        rec[name].append(v)
                return 0.0
            eps1 = xp.clip(eps1, -limit, limit)       # faulted lanes get u = 0 below
        b2 = b * b
        den = b2 - eps1 * eps1
        eta_psi = self._rbf_term(i, x1, x2, p["gamma_1"] * s)              # eta_k^T psi, (38) (43)
        extra = self._extra_terms(i, s)                                      # none in the paper's law
        if extra is not None:
            eta_psi = eta_psi + extra
        u_i = -b2 * eps1 / (den * den) - p["lambda_s"] * s - eta_psi        # (41)
        w = x1 * x1 * u_i
        varpi = self._varpi_prev[i] + p["gamma_2"] * s * w                   # (44)
        epsN = self._epsN_prev[i] + p["gamma_3"] * abs(s)                    # (45)
        self._varpi_new[i] = varpi
        self._epsN_new[i] = epsN
        ups = self.upsilon
        tanh = xp.tanh
        vw, s_ups = varpi * w, s * ups
        u_r = -vw * tanh(s_ups * vw) - epsN * tanh(s_ups * epsN)                     # (42)
        u = u_i + u_r                                                        # (40)
        if self.vector and xp.any(self.faulted):
            u = xp.where(self.faulted, 0.0, u)
        self._last_i = i
        if self.keep_signals:
            for name, v in zip(self.SIGNALS, (eps1, eps2, e1s, e2s, s, u_i, u_r, u, b - a)):
                rec[name].append(v)
        return u

    def _rbf_term_scalar(self, i, x1, x2, g1s):
        """(38) and (43) at sample i on one lane: psi_j, eta_k,j = sat(eta_{k-1,j}) + gamma_1 s psi_j
        (stored), and the returned eta_k^T psi; the exponent of psi_j expanded as in pam_core.ilc.rbf."""
        rbf = self.rbf
        exp = self.xp.exp
        q = x1 * x1 + x2 * x2
        eta_psi = 0.0
        for j in range(rbf.m):
            psi = exp(rbf.a[j] * q + rbf.b1[j] * x1 + rbf.b2[j] * x2 + self._K[j][i])   # (38)
            eta = self._eta_prev[j][i] + g1s * psi                           # (43)
            self._eta_new[j][i] = eta
            eta_psi += eta * psi
        return eta_psi

    def _rbf_term_lanes(self, i, x1, x2, g1s):
        """The same as :meth:`_rbf_term_scalar` for many lanes, all centres in one (m, lanes) block."""
        rbf = self.rbf
        psi = np.exp(rbf.a_col * (x1 * x1 + x2 * x2) + rbf.b1_col * x1 + rbf.b2_col * x2 + self._K[i])  # (38)
        eta = self._eta_new[i]                       # written in place: no per-sample copy
        bar = self.params["eta_bar"]
        np.minimum(np.maximum(self._eta_prev[i], -bar, out=eta), bar, out=eta)  # sat(eta_{k-1}), (46)
        eta += g1s * psi                                                     # (43)
        psi *= eta
        return psi.sum(axis=0)                                               # eta_k^T psi

    def _extra_terms(self, i, s):
        """Further learned terms of the approximator (37), added to eta_k^T psi in (41) by a
        variant of the law (see barrier_rim); the paper's law has none (None)."""
        return None

    def end_trial(self, learn=True, reached=None) -> None:
        """Keep eta_k, varpi_k, epsN_k as the next trial's eta_{k-1}, ... when ``learn``.

        Samples the trial did not reach (an early stop) keep the previous trial's values.  Only
        a trial that ran whole ("ok") teaches this law, so ``reached`` changes nothing here.
        """
        super().end_trial(learn, reached)
        n = self._last_i + 1
        if n <= 0:
            return
        if self.vector:
            keep = np.broadcast_to(np.asarray(learn, dtype=bool) & ~self.faulted, (self.lanes,))
            # in place (barrier_rim's memories are these very arrays); eta is time-major on both sides
            every = bool(keep.all())
            for mem, new in ((self.eta, self._eta_new.transpose(1, 0, 2)), (self.varpi, self._varpi_new),
                             (self.epsN, self._epsN_new)):
                if every:
                    mem[..., :n, :] = new[..., :n, :]
                elif keep.any():
                    np.copyto(mem[..., :n, :], new[..., :n, :], where=keep)
        elif learn and not self.faulted:
            self.eta[:, :n] = np.asarray(self._eta_new)[:, :n]
            self.varpi[:n] = self._varpi_new[:n]
            self.epsN[:n] = self._epsN_new[:n]

    def _lane_buffer(self, name: str, shape) -> np.ndarray:
        """A per-trial array of the many-lane loop, allocated once and reused by every trial."""
        buf = self._lane_buffers.get(name)
        if buf is None or buf.shape != tuple(shape):
            buf = self._lane_buffers[name] = np.zeros(shape)
        return buf

    def memory(self) -> dict:
        return {"eta": self.eta.copy(), "varpi": self.varpi.copy(), "epsN": self.epsN.copy()}

    def load_memory(self, arrays: dict, last_trial: int) -> None:
        for name in ("eta", "varpi", "epsN"):
            if name not in arrays:
                raise ValueError(f"barrier memory lacks {name!r}")
            a = np.asarray(arrays[name], dtype=float)
            if a.shape != getattr(self, name).shape:
                raise ValueError(f"barrier memory {name!r} has shape {a.shape}, "
                                 f"this controller needs {getattr(self, name).shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"barrier memory {name!r} holds non-finite values")
        self.eta, self.varpi, self.epsN = (np.array(arrays[n], dtype=float) for n in ("eta", "varpi", "epsN"))
        self.k = last_trial

"""The PAM-actuated joint, eqs. (1)-(6) of the paper, and the Section VI disturbance.

Physical chain (Section II):
    (1) valve voltages u_l, u_r from the control input u      -> pam_core.actuation
    (2) P1 = delta_0 u_l,  P2 = delta_0 u_r
    (3) F_i = P_i (lambda_1 eps_i^2 + lambda_2 eps_i + lambda_3) + lambda_4,
        eps_1 = eps_0 + (r / l0) theta,  eps_2 = eps_0 - (r / l0) theta
        (the paper prints lambda_2 eps_1 inside F_2: a typo, see docs/paper-notes.md)
    (4) J theta'' + b_v theta' = r (F_1 - F_2) + d_v
Lumped form (6):
    x1' = x2,  x2' = u_o xi_1 x1 + xi_2 x2 + (g_1 + g_2 x1^2) u + d_s
with xi_1, xi_2, g_1, g_2 computed from the physical parameters by :func:`lumped`.

Units.  Section VI prints r = 4 cm, l0 = 20 cm and J = 10 kg cm^2.  The ``paper`` reading
(default) takes those numbers as printed (lengths in cm, inertia in kg cm^2), which gives
xi_1 = 0.036, xi_2 = -0.2, g_1 = 0.36, g_2 = 0.00288 and reproduces the paper's figures.
The ``si`` reading converts them to m and kg m^2 (xi_2 = -2000: a stiff plant that does not).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from pam_core.mathops import SCALAR
from pam_core.params import quote

UNIT_READINGS = ("paper", "si")


@dataclass(frozen=True)
class PamParameters:
    """Physical parameters of Section VI (names follow the paper)."""

    delta_0: float = 0.09     # (2) pressure per volt (the k_0 of (5)-(6))
    lambda_1: float = 1.0     # (3)
    lambda_2: float = 1.5     # (3)
    lambda_3: float = 4.0     # (3)
    lambda_4: float = 1.8     # (3) cancels in F_1 - F_2
    delta_u: float = 1.0      # (1) voltage distribution (the lambda_u of (5)-(6))
    eps_0: float = 0.5        # (3) initial shrinking rate
    b_v: float = 2.0          # (4) damping
    r: float = 4.0            # pulley radius, as printed (cm)
    l0: float = 20.0          # muscle initial length, as printed (cm)
    u_o: float = 2.5          # (1) preload voltage (printed as u_p in Section VI)
    J: float = 10.0           # moment of inertia, as printed (kg cm^2)
    units: str = "paper"      # "paper" (as printed) or "si" (cm -> m, kg cm^2 -> kg m^2)

    def validate(self) -> None:
        if self.units not in UNIT_READINGS:
            raise ValueError(f"units must be one of {UNIT_READINGS}, got {quote(self.units)}")
        for name in ("delta_0", "delta_u", "r", "l0", "J"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.b_v < 0.0:
            raise ValueError(f"b_v must be >= 0, got {self.b_v}")
        if not 0.0 < self.eps_0 < 1.0:
            raise ValueError(f"eps_0 is a contraction ratio in (0, 1), got {self.eps_0}")

    def in_model_units(self) -> tuple[float, float, float]:
        """(r, l0, J) in the units the equations use under the chosen reading."""
        if self.units == "si":
            return self.r * 1e-2, self.l0 * 1e-2, self.J * 1e-4
        return self.r, self.l0, self.J

    def angle_limit(self) -> float:
        """|theta| at which one muscle's contraction eps_0 -/+ (r/l0) theta leaves [0, 1]."""
        r, l0, _ = self.in_model_units()
        return min(self.eps_0, 1.0 - self.eps_0) * l0 / r

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "PamParameters":
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown plant parameter(s): {sorted(unknown)}")
        p = replace(cls(), **values)
        p.validate()
        return p


@dataclass(frozen=True)
class Lumped:
    """Coefficients of (6)."""

    xi_1: float
    xi_2: float
    g_1: float
    g_2: float
    u_o: float

    @property
    def stiffness(self) -> float:
        """u_o xi_1: positive means the unforced joint is unstable."""
        return self.u_o * self.xi_1


def lumped(p: PamParameters) -> Lumped:
    """xi_1, xi_2, g_1, g_2 of (6), derived from (1)-(4) (not the misprinted (5))."""
    r, l0, J = p.in_model_units()
    xi_1 = 2.0 / J * p.delta_0 * r * r * (2.0 * p.lambda_1 * p.eps_0 + p.lambda_2) / l0
    xi_2 = -p.b_v / J
    g_1 = 2.0 / J * p.delta_0 * p.delta_u * r * (p.lambda_1 * p.eps_0 ** 2 + p.lambda_2 * p.eps_0 + p.lambda_3)
    g_2 = 2.0 / J * p.delta_0 * p.delta_u * r * p.lambda_1 * (r / l0) ** 2
    return Lumped(xi_1=xi_1, xi_2=xi_2, g_1=g_1, g_2=g_2, u_o=p.u_o)


# --- the physical chain, (2)-(4), one function per equation (used by tests and docs) -------

def pressures(u_l, u_r, p: PamParameters):
    """(2): P_1 = delta_0 u_l, P_2 = delta_0 u_r."""
    return p.delta_0 * u_l, p.delta_0 * u_r


def contractions(theta, p: PamParameters):
    """(3): eps_1 = eps_0 + (r/l0) theta, eps_2 = eps_0 - (r/l0) theta."""
    r, l0, _ = p.in_model_units()
    return p.eps_0 + r / l0 * theta, p.eps_0 - r / l0 * theta


def forces(P1, P2, eps1, eps2, p: PamParameters):
    """(3), with eps_2 (not the misprinted eps_1) in the linear term of F_2."""
    F1 = P1 * (p.lambda_1 * eps1 ** 2 + p.lambda_2 * eps1 + p.lambda_3) + p.lambda_4
    F2 = P2 * (p.lambda_1 * eps2 ** 2 + p.lambda_2 * eps2 + p.lambda_3) + p.lambda_4
    return F1, F2


def acceleration_physical(theta, omega, u_l, u_r, d_s, p: PamParameters):
    """(4) solved for theta'', with d_s = d_v / J as in (5)."""
    r, _, J = p.in_model_units()
    P1, P2 = pressures(u_l, u_r, p)
    e1, e2 = contractions(theta, p)
    F1, F2 = forces(P1, P2, e1, e2, p)
    return (r * (F1 - F2) - p.b_v * omega) / J + d_s


def acceleration_lumped(x1, x2, u, d_s, c: Lumped):
    """(6): x2' = u_o xi_1 x1 + xi_2 x2 + (g_1 + g_2 x1^2) u + d_s."""
    return c.u_o * c.xi_1 * x1 + c.xi_2 * x2 + (c.g_1 + c.g_2 * x1 * x1) * u + d_s


# --- the Section VI disturbance --------------------------------------------------------------

@dataclass(frozen=True)
class Disturbance:
    """d_s = a_sin sin(x1) x2 + a_sgn sgn(x1 x2) + a_rand rand_1 (Section VI), each term switchable.

    rand_1 is uniform on [0, 1), drawn once per control period and held over it (so that the
    RK4 stages see one continuous right-hand side); see docs/paper-notes.md.
    """

    a_sin: float = 0.5
    a_sgn: float = 0.1
    a_rand: float = 0.2
    use_sin: bool = True
    use_sgn: bool = True
    use_rand: bool = True

    def coefficients(self) -> tuple[float, float, float]:
        return (self.a_sin if self.use_sin else 0.0,
                self.a_sgn if self.use_sgn else 0.0,
                self.a_rand if self.use_rand else 0.0)

    @classmethod
    def off(cls) -> "Disturbance":
        return cls(use_sin=False, use_sgn=False, use_rand=False)


def disturbance_value(x1, x2, rand_1, d: Disturbance, xp=SCALAR):
    """d_s of Section VI at one state, for a given draw rand_1."""
    a_sin, a_sgn, a_rand = d.coefficients()
    return a_sin * xp.sin(x1) * x2 + a_sgn * xp.sign(x1 * x2) + a_rand * rand_1

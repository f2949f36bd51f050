"""The experiment's configuration, section by section: every setting that pam_offline and the three
nodes share, declared once as a :class:`pam_core.params.ParamSpec` (name, default from the core
object that owns it, range, meaning).  No rclpy here.

The names are the nodes' parameter names, and the YAML sections of pam_offline.config use them too:

| section | names | core object |
|---|---|---|
| ``trial`` | rate_hz, T, t_delta, b_eps | TrialSpec (its dt = 1 / rate_hz) |
| ``plant`` | delta_0, ..., u_o, delta_u, J, units | PamParameters |
| ``disturbance`` | a_sin, a_sgn, a_rand, use_sin, use_sgn, use_rand | Disturbance |
| ``simulation`` | substeps, start_pose_rad, x1_0_spread | PlantSimulator (x1(0) = start_pose_rad + x1_0_spread rand) |
| ``valves`` | valve_v_min, valve_v_max, valve_rate_limit | ValveLimits (v_min, v_max, rate_limit) |
| ``limits`` | angle_limit, velocity_limit, reach_margin, acceleration_limit | StateLimits (angle, velocity); Reach (all four) |

The ``limits`` section is :data:`LIMITS` (the state limits, which the ILC node declares) and
:data:`REACH` (what only the reference's check of pam_core.reference.reach uses).

A node's parameter table is a projection of these (:func:`pick`, then its own parameters), so a
fact two nodes declare is the same entry; only read-only may differ from node to node
(:func:`read_only`).  The functions at the end build the core objects from a section's values.
"""
from __future__ import annotations

from dataclasses import fields, replace

from pam_core.actuation import ValveLimits
from pam_core.ilc.controllers.base import TrialSpec
from pam_core.ilc.safety import StateLimits
from pam_core.params import ParamSpec
from pam_core.plant.model import UNIT_READINGS, Disturbance, PamParameters
from pam_core.reference.reach import Reach

_SPEC = TrialSpec()
TRIAL = (
    ParamSpec("rate_hz", 1.0 / _SPEC.dt, "control rate; the period dt = 1 / rate_hz", 1.0, 20000.0),
    ParamSpec("T", _SPEC.T, "trial length (s); a whole number of periods", 1e-3, 1e5),
    ParamSpec("t_delta", _SPEC.t_delta, "(29)-(30) time by which e1* reaches 0 (s)", 1e-6, 1e5),
    ParamSpec("b_eps", _SPEC.b_eps, "(35) bound of |eps1| (rad)", 1e-9, 10.0),
)

_PLANT_MEANINGS = {
    "delta_0": ("(2) pressure per volt", 1e-9, 1e3), "lambda_1": ("(3) force coefficient", -1e3, 1e3),
    "lambda_2": ("(3) force coefficient", -1e3, 1e3), "lambda_3": ("(3) force coefficient", -1e3, 1e3),
    "lambda_4": ("(3) force offset", -1e3, 1e3), "delta_u": ("(1) voltage distribution", 1e-9, 1e3),
    "eps_0": ("(3) initial shrinking rate", 1e-6, 1.0 - 1e-6), "b_v": ("(4) damping", 0.0, 1e6),
    "r": ("pulley radius (cm as printed; see units)", 1e-9, 1e6),
    "l0": ("muscle initial length (cm as printed; see units)", 1e-9, 1e6),
    "u_o": ("(1) preload voltage (V): the safe output on both valves; a device's own must equal it", -1e3, 1e3),
    "J": ("moment of inertia (kg cm^2 as printed; see units)", 1e-12, 1e9),
    "units": ("reading of r, l0, J: paper (as printed) or si (cm -> m, kg cm^2 -> kg m^2)", None, None),
}
PLANT = tuple(
    ParamSpec(f.name, f.default, f"{_PLANT_MEANINGS[f.name][0]} (pam_core.plant.model)", *_PLANT_MEANINGS[f.name][1:],
              choices=UNIT_READINGS if f.name == "units" else ())
    for f in fields(PamParameters))
DISTURBANCE = tuple(
    ParamSpec(f.name, f.default, f"Section VI disturbance d_s: {f.name}",
              *((-1e3, 1e3) if isinstance(f.default, float) else (None, None)))
    for f in fields(Disturbance))
SIMULATION = (
    ParamSpec("substeps", 1, "RK4 steps of the simulator per control period", 1, 1000),
    ParamSpec("start_pose_rad", 0.7, "a reset homes the joint to this angle (rad); the simulator draws "
              "x1(0) = start_pose_rad + x1_0_spread rand", -10.0, 10.0),
    ParamSpec("x1_0_spread", 0.1, "the simulator's x1(0) = start_pose_rad + x1_0_spread rand (rad)", 0.0, 10.0),
)
VALVES = (
    ParamSpec("valve_v_min", ValveLimits.v_min, "lowest voltage a valve is given (V); commands are clipped",
              -1e3, 1e3),
    ParamSpec("valve_v_max", ValveLimits.v_max, "highest voltage a valve is given (V); commands are clipped",
              -1e3, 1e3),
    ParamSpec("valve_rate_limit", ValveLimits.rate_limit, "valve slew limit (V/s); 0 disables it", 0.0, 1e9),
)
LIMITS = (
    ParamSpec("angle_limit", StateLimits.angle, "trial stops (diverged) beyond this |x1| (rad)", 1e-6, 1e3),
    ParamSpec("velocity_limit", StateLimits.velocity, "trial stops (diverged) beyond this |x2| (rad/s)",
              1e-6, 1e6),
)
REACH = (
    ParamSpec("reach_margin", Reach.margin, "a reference's |x1d| must stay within angle_limit - reach_margin "
              "(rad); refused before its trial otherwise", 0.0, 1e3),
    ParamSpec("acceleration_limit", Reach.acceleration_limit, "a reference's |dx2d/dt| must stay within this "
              "(rad/s^2), and its |x2d| within velocity_limit; refused before its trial otherwise", 1e-6, 1e9),
)
SECTIONS = {"trial": TRIAL, "plant": PLANT, "disturbance": DISTURBANCE, "simulation": SIMULATION,
            "valves": VALVES, "limits": LIMITS + REACH}

# the keys of the former vocabulary, refused with the name that replaced them
RENAMED = {
    "trial.dt": "rate_hz (Hz)",
    "simulation.x1_0_base": "start_pose_rad",
    "valves.v_min": "valve_v_min", "valves.v_max": "valve_v_max", "valves.rate_limit": "valve_rate_limit",
    "limits.angle": "angle_limit", "limits.velocity": "velocity_limit",
}


# the per-period step of the ILC node and the simulated plant (their read-only parameter ``engine``):
# each law's own code, or pam_offline.compiled_step's one compiled call per period (docs/arm.md)
ENGINES = ("exact", "compiled")


def check_engine(engine: str) -> str:
    """``engine`` if it is one of :data:`ENGINES`; ValueError (one line) otherwise."""
    if engine not in ENGINES:
        raise ValueError(f"engine={engine!r}: must be one of {list(ENGINES)}")
    return engine


def pick(section, *names) -> tuple:
    """The entries of ``section`` named ``names`` (all of them when none is named), in the section's order."""
    unknown = set(names) - {s.name for s in section}
    if unknown:
        raise KeyError(f"no entries {sorted(unknown)} in this section")
    return tuple(s for s in section if not names or s.name in names)


def read_only(specs, fixed: bool = True) -> tuple:
    """The same entries, read-only as ROS parameters (``fixed``) or settable at runtime."""
    return tuple(replace(s, read_only=fixed) for s in specs)


def defaults(section) -> dict:
    """{name: default} of a section."""
    return {s.name: s.default for s in section}


# -- the core objects from section values, and their section values -------------------------------------
def trial_spec(values: dict) -> TrialSpec:
    return TrialSpec(T=values["T"], dt=1.0 / values["rate_hz"], t_delta=values["t_delta"], b_eps=values["b_eps"])


def plant_parameters(values: dict) -> PamParameters:
    """PamParameters (validated: ValueError) from the plant section's names in ``values``."""
    return PamParameters.from_dict({s.name: values[s.name] for s in PLANT})


def disturbance(values: dict) -> Disturbance:
    return Disturbance(**{s.name: values[s.name] for s in DISTURBANCE})


def valve_limits(values: dict) -> ValveLimits:
    return ValveLimits(values["valve_v_min"], values["valve_v_max"], values["valve_rate_limit"])


def state_limits(values: dict) -> StateLimits:
    return StateLimits(values["angle_limit"], values["velocity_limit"])


def reach(values: dict) -> Reach:
    """The reach of a reference (pam_core.reference.reach) from the limits section's values."""
    return Reach(values["angle_limit"], values["velocity_limit"], values["reach_margin"], values["acceleration_limit"])


def trial_values(spec: TrialSpec) -> dict:
    return {"rate_hz": 1.0 / spec.dt, "T": spec.T, "t_delta": spec.t_delta, "b_eps": spec.b_eps}


def valve_values(valves: ValveLimits) -> dict:
    return {"valve_v_min": valves.v_min, "valve_v_max": valves.v_max, "valve_rate_limit": valves.rate_limit}


def reach_values(reach: Reach) -> dict:
    """The limits section's values of a Reach (all four)."""
    return {"angle_limit": reach.angle_limit, "velocity_limit": reach.velocity_limit,
            "reach_margin": reach.margin, "acceleration_limit": reach.acceleration_limit}

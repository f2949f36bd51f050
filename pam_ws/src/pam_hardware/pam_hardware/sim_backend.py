"""The simulator as a device backend: pam_core.plant.simulator.PlantSimulator, the very object
pam_offline steps, behind the DeviceBackend interface (as ros2_control's mock components stand
behind its hardware interface).

* read_state(periods) integrates ``periods`` control periods with the voltages last written
  (zero-order hold), then samples; a state beyond the model's range (3) is first put at the end
  stop with zero velocity (a rig's hard stop).  After home() the joint holds its start pose (no
  integration) until the first write, as a rig's homing loop holds it.
* home(x1_target) draws the start state of reset n (x1(0) = x1_target + x1_0_spread rand,
  x2(0) = 0, from SeedSequence([seed, n]); n counts from ``first_reset``).
* Capability ``lockstep``: it advances exactly the periods it is asked to (it owns the clock).
* Capability ``reconfigure``: new model, disturbance or draw settings (its ``parameters``: the
  plant and disturbance sections of pam_core.sections, substeps and x1_0_spread) are applied at
  the next home(); the reset counter carries on.

The same calls in the same order as pam_offline's runner give the same numbers bit for bit.

Parameter ``engine`` (read-only): ``exact`` steps PlantSimulator itself; ``compiled`` steps its
joints with pam_offline's compiled kernel's plant period (pam_offline.compiled_step.CompiledPlant:
RK4 with sin x1 carried by rotation, an arm's coupling; the draws x1(0) and rand_1 are still the
simulator's), so that plant_node on it gives ``pam_offline --engine kernel``'s states bit for bit
(and the exact path's to the kernel's tolerance).
"""
from __future__ import annotations

from pam_core import sections
from pam_core.params import ParamSpec
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator, end_stops, step_within_end_stops
from pam_hardware.backend import Capabilities, DeviceBackend


ENGINE = ParamSpec("engine", "exact", "the plant's step: exact (PlantSimulator) or compiled (the kernel's plant "
                   "period: pam_offline --engine kernel's numbers)", choices=sections.ENGINES, read_only=True)


def compiled_plant(engine: str, sims, coupling=None):
    """The compiled stepper of ``sims`` for engine ``compiled`` (None for ``exact``); ValueError otherwise."""
    if sections.check_engine(engine) == "exact":
        return None
    from pam_offline.compiled_step import CompiledPlant

    return CompiledPlant(sims, coupling)


def simulator_settings(values: dict) -> dict:
    """The keyword arguments of PlantSimulator that SimBackend's ``parameters`` give (ValueError: refused)."""
    return {"params": sections.plant_parameters(values), "disturbance": sections.disturbance(values),
            "substeps": values["substeps"], "x1_0_spread": values["x1_0_spread"]}


class SimBackend(DeviceBackend):
    capabilities = Capabilities(lockstep=True, reconfigure=True)
    parameters = (sections.PLANT + sections.DISTURBANCE + sections.pick(sections.SIMULATION, "substeps", "x1_0_spread")
                  + (ENGINE,))
    parameter_prefix = ""       # plant_node's names of these are the configuration sections' own

    def __init__(self, params: PamParameters | None = None, disturbance: Disturbance | None = None,
                 dt: float = 1e-3, substeps: int = 1, seed: int = 0, x1_0_spread: float = 0.1,
                 first_reset: int = 0, engine: str = "exact"):
        self.settings = dict(params=params or PamParameters(), disturbance=disturbance or Disturbance(),
                             dt=dt, substeps=substeps, seed=seed, x1_0_spread=x1_0_spread)
        self._pending = None
        self.engine = engine
        self.sim = self._build(first_reset)
        self.u = (self.sim.params.u_o, self.sim.params.u_o)
        self.holding = True

    def _build(self, resets: int) -> PlantSimulator:
        sim = PlantSimulator(**self.settings)
        sim.resets = resets
        self._stops = end_stops((sim,))           # read_state's end stop, once per simulator
        self.compiled = compiled_plant(self.engine, [sim])
        return sim

    @classmethod
    def from_parameters(cls, values: dict, dt: float, seed: int = 0, first_reset: int = 0) -> "SimBackend":
        return cls(dt=dt, seed=seed, first_reset=first_reset, engine=values.get("engine", "exact"),
                   **simulator_settings(values))

    @classmethod
    def for_arm(cls, joints, coupling, values: dict, dt: float, seed: int = 0,
                first_reset: int = 0) -> "ArmSimBackend":
        """The simulated arm of ``joints`` (their own plant settings; of ``values`` only ``engine``)."""
        return ArmSimBackend(joints, coupling, dt, seed, first_reset, engine=values.get("engine", "exact"))

    def reconfigure(self, values: dict) -> None:
        """New values of ``parameters``, applied at the next home(); the reset counter carries on."""
        pending = {**self.settings, **simulator_settings(values)}
        PlantSimulator(**pending)                  # refuse a bad set now (ValueError)
        self._pending = pending

    @property
    def u_o(self) -> float:
        return self.sim.params.u_o

    def open(self) -> None:
        self.preload()

    def read_state(self, periods: int = 1) -> tuple[float, float]:
        sim = self.sim
        if self.compiled is not None and not self.holding:
            self.compiled.step(self.u[:1], self.u[1:], periods)        # the end stop is its rule too
        elif not self.holding:
            step_within_end_stops(sim, (sim,), self._stops, *self.u, periods)
        return sim.x1, sim.x2

    def write_valves(self, u_l: float, u_r: float) -> None:
        self.u = (u_l, u_r)
        self.holding = False

    def preload(self) -> None:
        self.u = (self.sim.params.u_o, self.sim.params.u_o)

    def home(self, x1_target: float, timeout_s: float) -> tuple[float, float]:
        if self._pending is not None:
            self.settings, self._pending = self._pending, None
            self.sim = self._build(self.sim.resets)
        self.sim.x1_0_base = float(x1_target)
        self.sim.reset()
        if self.compiled is not None:
            self.compiled.homed()
        self.preload()
        self.holding = True
        return self.sim.x1, self.sim.x2

    def close(self) -> None:
        self.preload()


class ArmSimBackend(DeviceBackend):
    """The simulated arm: pam_core.arm.ArmPlant (pam_offline's, the same draws and coupling) behind
    the array form of the interface, every joint read, written and homed in one call.  The rules
    are SimBackend's per joint: read_joints(periods) steps the arm ``periods`` periods on the
    voltages last written (each joint's state beyond its range first put at its end stop), the
    arm holds its start poses after home_joints until the first write; reset n homes joint j with
    the draws of stream j (pam_core.arm).  Capabilities: lockstep, ``joints`` = N; its settings
    are the arm's file (no reconfigure); ``engine`` SimBackend's."""

    def __init__(self, joints, coupling, dt: float = 1e-3, seed: int = 0, first_reset: int = 0,
                 engine: str = "exact"):
        from pam_core.arm import ArmPlant          # the arm only where one runs

        self.capabilities = Capabilities(lockstep=True, joints=len(joints))
        self.plant = ArmPlant(joints, coupling, dt, seed)
        self.compiled = compiled_plant(engine, self.plant.sims, coupling)
        for sim in self.plant.sims:
            sim.resets = first_reset
        self._stops = end_stops(self.plant.sims)
        self.u_o_per_joint = tuple(sim.params.u_o for sim in self.plant.sims)
        self.u = (self.u_o_per_joint, self.u_o_per_joint)
        self.holding = True

    @property
    def u_o(self) -> float:
        return self.u_o_per_joint[0]

    def open(self) -> None:
        self.preload()

    def read_joints(self, periods: int = 1):
        sims = self.plant.sims
        if self.compiled is not None and not self.holding:
            self.compiled.step(*self.u, periods)        # each joint's end stop is its rule too
        elif not self.holding:
            step_within_end_stops(self.plant, sims, self._stops, *self.u, periods)
        return [s.x1 for s in sims], [s.x2 for s in sims]

    def write_joints(self, u_l, u_r) -> None:
        self.u = (tuple(u_l), tuple(u_r))
        self.holding = False

    def preload(self) -> None:
        self.u = (self.u_o_per_joint, self.u_o_per_joint)

    def home_joints(self, x1_targets, timeout_s: float):
        for sim, x in zip(self.plant.sims, x1_targets):
            sim.x1_0_base = float(x)
        self.plant.reset()
        if self.compiled is not None:
            self.compiled.homed()
        self.preload()
        self.holding = True
        return [s.x1 for s in self.plant.sims], [s.x2 for s in self.plant.sims]

    def close(self) -> None:
        self.preload()

"""The plant: Section VI coefficients, (1)-(5) against (6), the disturbance, RK4 order, seeding."""
import math

import numpy as np
import pytest

from pam_core.actuation import ValveLimits, ValveStage, valve_voltages
from pam_core.mathops import SCALAR
from pam_core.plant.model import (Disturbance, PamParameters, acceleration_lumped, acceleration_physical,
                             disturbance_value, lumped)
from pam_core.plant.simulator import PlantSimulator, rk4_step


def test_section_vi_parameters_give_the_documented_lumped_coefficients():
    c = lumped(PamParameters())
    assert c.xi_1 == pytest.approx(0.036, rel=1e-12)
    assert c.xi_2 == pytest.approx(-0.2, rel=1e-12)
    assert c.g_1 == pytest.approx(0.36, rel=1e-12)
    assert c.g_2 == pytest.approx(0.00288, rel=1e-12)
    assert c.stiffness == pytest.approx(0.09)  # u_o xi_1 > 0: open-loop unstable


def test_si_reading_gives_the_stiff_plant():
    c = lumped(PamParameters(units="si"))
    assert c.xi_2 == pytest.approx(-2000.0)
    assert c.g_1 == pytest.approx(36.0)
    assert c.xi_1 == pytest.approx(3.6)


@pytest.mark.parametrize("units", ["paper", "si"])
def test_physical_chain_1_to_4_equals_lumped_form_6(units):
    p = PamParameters(units=units)
    c = lumped(p)
    rng = np.random.default_rng(1)
    for _ in range(200):
        th, om, u, d = rng.uniform(-2, 2), rng.uniform(-3, 3), rng.uniform(-10, 10), rng.uniform(-1, 1)
        u_l, u_r = valve_voltages(u, p.u_o, p.delta_u)  # (1)
        a_phys = acceleration_physical(th, om, u_l, u_r, d, p)
        a_lump = acceleration_lumped(th, om, u, d, c)
        assert a_phys == pytest.approx(a_lump, rel=1e-10, abs=1e-10)


def test_simulator_right_hand_side_is_the_physical_chain():
    """One tiny RK4 step of the simulator equals RK4 on acceleration_physical (disturbance off)."""
    p = PamParameters()
    sim = PlantSimulator(p, Disturbance.off(), dt=1e-4)
    sim.reset()
    sim.set_state(0.4, -0.3)
    u_l, u_r = 4.0, 1.5
    x = sim.step(u_l, u_r)

    def f(t, x, u):
        return np.array([x[1], acceleration_physical(x[0], x[1], u[0], u[1], 0.0, p)])

    ref = rk4_step(f, 0.0, np.array([0.4, -0.3]), (u_l, u_r), 1e-4)
    assert x == pytest.approx(tuple(ref), rel=1e-12, abs=1e-15)


def test_rk4_integrator_is_fourth_order():
    """Halving the step cuts the error of one second of motion by about 2^4 (smooth disturbance only)."""
    p = PamParameters()
    dist = Disturbance(use_sgn=False, use_rand=False)

    def final(dt, substeps=1):
        sim = PlantSimulator(p, dist, dt=dt, substeps=substeps)
        sim.reset()
        sim.set_state(0.7, 0.0)
        for _ in range(int(round(1.0 / dt))):
            sim.step(4.5, 0.5)
        return np.array([sim.x1, sim.x2])

    truth = final(1e-3, substeps=64)
    e1 = np.abs(final(0.1) - truth).max()
    e2 = np.abs(final(0.05) - truth).max()
    e3 = np.abs(final(0.025) - truth).max()
    assert 12.0 < e1 / e2 < 20.0
    assert 12.0 < e2 / e3 < 20.0


def test_substeps_match_a_finer_control_period_with_the_same_held_input():
    p = PamParameters()
    dist = Disturbance(use_rand=False)
    a = PlantSimulator(p, dist, dt=1e-3, substeps=4)
    b = PlantSimulator(p, dist, dt=2.5e-4, substeps=1)
    a.reset(), b.reset()
    a.set_state(0.7, 0.0), b.set_state(0.7, 0.0)
    for _ in range(100):
        xa = a.step(3.0, 2.0)
        for _ in range(4):
            xb = b.step(3.0, 2.0)
    assert xa == pytest.approx(xb, rel=1e-12)


def test_disturbance_terms_are_switchable_and_match_section_vi():
    d = Disturbance()
    x1, x2, r = 0.3, -0.8, 0.25
    full = 0.5 * math.sin(x1) * x2 + 0.1 * np.sign(x1 * x2) + 0.2 * r
    assert disturbance_value(x1, x2, r, d, SCALAR) == pytest.approx(full)
    assert disturbance_value(x1, x2, r, Disturbance(use_sin=False), SCALAR) == pytest.approx(full - 0.5 * math.sin(x1) * x2)
    assert disturbance_value(x1, x2, r, Disturbance.off(), SCALAR) == 0.0


def test_initial_state_is_0p7_plus_0p1_rand_and_seeded():
    a = PlantSimulator(seed=7)
    b = PlantSimulator(seed=7)
    c = PlantSimulator(seed=8)
    xa = [a.reset() for _ in range(50)]
    xb = [b.reset() for _ in range(50)]
    xc = [c.reset() for _ in range(50)]
    assert xa == xb and xa != xc
    assert all(0.7 <= x < 0.8 for x in xa)
    assert a.x2 == 0.0
    assert np.std(xa) > 0.02  # really random over [0.7, 0.8)


def test_many_lane_simulator_equals_one_lane_per_seed():
    seeds = [3, 4, 5]
    vec = PlantSimulator(seeds=seeds)
    one = [PlantSimulator(seed=s) for s in seeds]
    x0 = vec.reset()
    assert list(x0) == [s.reset() for s in one]
    for i in range(300):
        u_l, u_r = 2.5 + math.sin(i * 0.01), 2.5 - math.sin(i * 0.01)
        xv = vec.step(np.full(3, u_l), np.full(3, u_r))
        for lane, s in enumerate(one):
            x = s.step(u_l, u_r)
            assert x[0] == pytest.approx(xv[0][lane], rel=1e-13)


def test_valve_stage_applies_1_then_saturates_and_rate_limits():
    stage = ValveStage(2.5, 1.0, ValveLimits(0.0, 10.0), dt=1e-3)
    assert stage.apply(1.0, SCALAR) == (3.5, 1.5, False)
    u_l, u_r, sat = stage.apply(4.0, SCALAR)
    assert (u_l, u_r, sat) == (6.5, 0.0, True)
    slow = ValveStage(2.5, 1.0, ValveLimits(0.0, 10.0, rate_limit=100.0), dt=1e-3)
    u_l, u_r, sat = slow.apply(3.0, SCALAR)
    assert (u_l, u_r, sat) == (pytest.approx(2.6), pytest.approx(2.4), True)
    with pytest.raises(ValueError):
        ValveStage(12.0, 1.0, ValveLimits(0.0, 10.0), dt=1e-3)

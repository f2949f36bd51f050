"""Desired error trajectories (29)-(30) and the barrier law's initial conditions (32)."""
import numpy as np
import pytest

from pam_core.ilc.error_tracking import desired_errors, shapes


def test_e1_star_starts_at_e1_0_and_e2_star_at_zero():
    t = np.linspace(0, 7, 7001)
    e1s, e2s, _ = desired_errors(t, 0.23, 1.0)
    assert e1s[0] == pytest.approx(0.23, rel=1e-15)   # e1*(0) = e1(0)
    assert e2s[0] == pytest.approx(0.0, abs=1e-15)    # (31): e2*(0) = 0


@pytest.mark.parametrize("t_delta", [0.5, 1.0, 2.0])
def test_desired_errors_are_continuous_at_t_delta_and_zero_after(t_delta):
    t = np.linspace(0, 7, 70001)
    e1s, e2s, de2s = desired_errors(t, -0.3, t_delta)
    after = t > t_delta
    assert np.all(e1s[after] == 0.0) and np.all(e2s[after] == 0.0)
    left = t[t <= t_delta][-1]
    i = np.searchsorted(t, left)
    assert abs(e1s[i]) < 1e-12 and abs(e2s[i]) < 1e-9      # value, slope of (29) vanish at t_delta
    assert abs(de2s[i]) < 1e-6                              # and so does the curvature


def test_e2_star_is_the_time_derivative_of_e1_star():
    t = np.linspace(0, 2, 200001)
    e1s, e2s, de2s = desired_errors(t, 0.4, 1.0)
    assert np.gradient(e1s, t) == pytest.approx(e2s, abs=1e-6)
    assert np.gradient(e2s, t)[1:-1] == pytest.approx(de2s[1:-1], abs=1e-4)


def test_shape_polynomial_matches_29_literally():
    td = 1.0
    t = np.array([0.0, 0.25, 0.5, 0.9])
    h1, h2, _ = shapes(t, td)
    tau = td - t
    assert h1 == pytest.approx(10 * tau ** 3 / td ** 3 - 15 * tau ** 4 / td ** 4 + 6 * tau ** 5 / td ** 5)
    assert h2 == pytest.approx(-30 * tau ** 2 / td ** 3 + 60 * tau ** 3 / td ** 4 - 30 * tau ** 4 / td ** 5)

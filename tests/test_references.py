"""References: the paper's pair (74)-(75), user sets, CSV tables, validation."""
import math

import numpy as np
import pytest

from pam_core.reference.trajectories import Sinusoids, Table, TrajectorySet, from_spec, paper_pair


def test_paper_pair_alternates_74_75_with_exact_derivatives():
    s = paper_pair()
    even, odd = s.samples(0, 7.0, 1e-3), s.samples(1, 7.0, 1e-3)
    t = even.t
    assert even.x1d == pytest.approx(0.5 * np.cos(0.4 * math.pi * t))
    assert even.x2d == pytest.approx(-0.2 * math.pi * np.sin(0.4 * math.pi * t))
    assert even.dx2d == pytest.approx(-0.08 * math.pi ** 2 * np.cos(0.4 * math.pi * t))
    assert odd.x1d == pytest.approx(np.cos(0.2 * math.pi * t))
    assert odd.x2d == pytest.approx(-0.2 * math.pi * np.sin(0.2 * math.pi * t))
    assert s.index_for_trial(28) == 0 and s.index_for_trial(29) == 1
    assert len(even) == 7001


def test_table_from_csv_derives_missing_derivatives(tmp_path):
    t = np.linspace(0, 8, 801)
    path = tmp_path / "ref.csv"
    np.savetxt(path, np.column_stack([t, 0.3 * np.sin(t)]), delimiter=",", header="t,x1d", comments="")
    ref = Table.from_csv(str(path)).sample(7.0, 1e-3)
    assert ref.x1d == pytest.approx(0.3 * np.sin(ref.t), abs=1e-6)
    assert ref.x2d == pytest.approx(0.3 * np.cos(ref.t), abs=1e-4)
    assert ref.dx2d == pytest.approx(-0.3 * np.sin(ref.t), abs=5e-3)


def test_table_refuses_a_velocity_column_that_is_not_the_derivative(tmp_path):
    t = np.linspace(0, 8, 801)
    path = tmp_path / "bad.csv"
    np.savetxt(path, np.column_stack([t, np.sin(t), 3 * np.cos(t)]), delimiter=",", header="t,x1d,x2d", comments="")
    with pytest.raises(ValueError, match="x2d disagrees"):
        Table.from_csv(str(path))


def test_table_refuses_non_finite_values_and_short_coverage():
    t = np.linspace(0, 8, 81)
    x = np.sin(t)
    x[5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        Table(t, x)
    with pytest.raises(ValueError, match="covers"):
        Table(np.linspace(0, 3, 31), np.sin(np.linspace(0, 3, 31))).sample(7.0, 1e-3)


def test_user_set_from_spec_with_schedule(tmp_path):
    spec = {"trajectories": [
        {"type": "sinusoids", "name": "a", "terms": [{"amplitude": 0.5, "frequency_hz": 0.2}]},
        {"type": "sinusoids", "name": "b", "offset": 0.1, "terms": [{"amplitude": 0.2, "omega": 2.0, "phase": 0.5}]},
    ], "schedule": [0, 1, 1]}
    s = from_spec(spec)
    assert [s.for_trial(k).name for k in range(6)] == ["a", "b", "b", "a", "b", "b"]
    r = s.samples(1, 2.0, 1e-3)
    assert r.x1d == pytest.approx(0.1 + 0.2 * np.cos(2.0 * r.t + 0.5))


def test_spec_errors_are_refused():
    with pytest.raises(ValueError, match="unknown type"):
        from_spec({"trajectories": [{"type": "spline"}]})
    with pytest.raises(ValueError, match="schedule"):
        TrajectorySet([Sinusoids([(1, 1, 0)])], schedule=[1])
    with pytest.raises(ValueError, match="unique"):
        TrajectorySet([Sinusoids([(1, 1, 0)], name="x"), Sinusoids([(2, 1, 0)], name="x")])
    with pytest.raises(ValueError, match="whole number"):
        paper_pair().samples(0, 7.0005, 1e-3)

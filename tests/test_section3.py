"""Section III: with a non-zero chi_k(0) every trial, the traditional law (8)-(9) cannot make the
error vanish and its learned estimate grows without bound, while error tracking (18)-(23) drives
the tracked error chi_z to zero and keeps theta_k bounded."""
import numpy as np

from pam_offline.section3 import run, theta_true


def test_traditional_ilc_error_never_vanishes_and_its_estimate_grows_without_bound():
    rows = run("traditional", trials=40, iota=5.0, seed=0)
    # the error at t = 0 is chi_k(0) >= 0.5 in every trial, whatever was learned
    assert all(r["max_tracked_error"] >= r["chi0"] - 1e-12 >= 0.5 for r in rows)
    # theta_k(0) accumulates chi_i(0) sin(chi_i(0)) > 0 each trial: the sum in (17) diverges
    th0 = np.array([r["theta_k_at_0"] for r in rows])
    assert np.all(np.diff(th0) > 0.2) and th0[-1] > 5 * theta_true(0.0)


def test_error_tracking_drives_the_tracked_error_to_zero_on_t_delta_to_T():
    rows = run("error_tracking", trials=40, iota=5.0, seed=0)
    first, last = rows[0], rows[-1]
    assert last["max_tracked_error"] < 0.3 * first["max_tracked_error"]
    assert last["max_chi_late"] < 0.3 * first["max_chi_late"]
    # chi_z(0) = 0 by construction: nothing accumulates at t = 0 (Remark 2)
    assert all(abs(r["theta_k_at_0"]) < 1e-12 for r in rows)

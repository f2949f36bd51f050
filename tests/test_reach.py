"""References inside the joint's reach (pam_core.reference.reach): a reference whose sampled
position leaves angle_limit - reach_margin, or whose velocity or acceleration leaves its limit, is
refused before its trial in one line (trial, sample, quantity, value, limit) by every entry point:
pam_offline, pam_experiment and pam_study before anything runs, reference_node at start (the first
trial) and at each trial's reset; and a run with no completed trial says so instead of NaN."""
from __future__ import annotations

import math
import os
import re

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lanes import examples

from pam_core import sections
from pam_core.reference.reach import Reach, first_refusal, trial_references
from pam_core.reference.trajectories import (ReferenceSamples, Sinusoids, TrajectorySet, load_set, paper_pair,
                                             time_grid)
from pam_core.trial_lifecycle import TrialLifecycle
from pam_offline.cli import final_summary, main as offline_main, print_final
from pam_offline.config import ConfigError, load_config

SRC = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src")
T, DT = 1.0, 1e-3
WIDE = "{type: sinusoids, name: wide, terms: [{amplitude: 2.61, omega: 1.0}]}"
SLOW = "{type: sinusoids, name: slow, terms: [{amplitude: 0.5, omega: 1.0}]}"


def one(name: str, amplitude: float, omega: float, phase: float = 0.0) -> TrajectorySet:
    return TrajectorySet([Sinusoids([(amplitude, omega, phase)], name=name)])


def refusal(trajectories, reach=Reach(), trials: int = 1, first_trial: int = 0, T=T, dt=DT):
    return first_refusal(trial_references(trajectories, T, dt, first_trial, trials), reach)


def samples_with(index: int, **values) -> ReferenceSamples:
    """A grid of zeros with one sample set to the given x1d, x2d, dx2d values."""
    t = time_grid(T, DT)
    cols = {c: np.zeros_like(t) for c in ("x1d", "x2d", "dx2d")}
    for c, v in values.items():
        cols[c][index] = v
    return ReferenceSamples(t=t, name="edge", **cols)


# -- the check --------------------------------------------------------------------------------
def test_a_position_beyond_the_reach_is_refused_at_its_first_sample_with_the_value_and_the_limit():
    # x1d = 2.61 sin(2 t): the first sample beyond 2.45 is where sin(2 t) first exceeds 2.45 / 2.61
    ts = one("sine", 2.61, 2.0, -math.pi / 2)
    s = ts.samples(0, T, DT)
    i = int(np.argmax(np.abs(s.x1d) > 2.45))
    assert 0 < i < len(s)
    assert refusal(ts) == (f"reference 'sine' at sample {i} (t={s.t[i]:.6g} s): position {s.x1d[i]:.4g} rad "
                           f"beyond the reach 2.45 rad (angle_limit 2.5 - margin 0.05)")


def test_a_velocity_beyond_the_velocity_limit_is_refused_naming_velocity():
    # x1d = 0.1 sin(30 t): |x2d| = 3 cos(30 t) starts at 3 rad/s, over a limit of 2
    why = refusal(one("quick", 0.1, 30.0, -math.pi / 2), Reach(velocity_limit=2.0, acceleration_limit=1e6))
    assert why == "reference 'quick' at sample 0 (t=0 s): velocity 3 rad/s beyond the velocity_limit 2 rad/s"


def test_an_acceleration_beyond_the_acceleration_limit_is_refused_naming_acceleration():
    # x1d = 0.1 cos(15 t): dx2d = -22.5 cos(15 t), beyond 20 rad/s^2 at t = 0 (velocity and angle are small)
    why = refusal(one("jerky", 0.1, 15.0))
    assert why == ("reference 'jerky' at sample 0 (t=0 s): acceleration -22.5 rad/s^2 beyond the "
                   "acceleration_limit 20 rad/s^2")


def test_the_margin_is_taken_off_the_angle_limit():
    ts = one("near", 2.48, 0.5)
    assert refusal(ts, Reach(margin=0.0)) is None
    assert "position 2.48 rad beyond the reach 2.45 rad (angle_limit 2.5 - margin 0.05)" in refusal(ts)
    why = refusal(one("slow", 2.4, 0.5), Reach(margin=0.2))
    assert "beyond the reach 2.3 rad (angle_limit 2.5 - margin 0.2)" in why


@pytest.mark.parametrize("column, limit_of", [("x1d", lambda r: r.angle), ("x2d", lambda r: r.velocity_limit),
                                              ("dx2d", lambda r: r.acceleration_limit)])
def test_a_value_exactly_at_its_limit_passes_and_the_next_float_beyond_is_refused(column, limit_of):
    reach = Reach()
    limit = limit_of(reach)
    assert reach.refusal(samples_with(500, **{column: limit})) is None
    assert reach.refusal(samples_with(500, **{column: -limit})) is None
    beyond = np.nextafter(limit, np.inf)
    why = reach.refusal(samples_with(500, **{column: beyond}))
    assert why is not None and why.startswith("reference 'edge' at sample 500 (t=0.5 s): ")
    assert f" {beyond!r} " in why or f" {float(beyond):.17g} " in why, why      # printed apart from the limit


def test_the_line_names_the_first_sample_outside_and_there_the_first_quantity():
    s = samples_with(300, dx2d=100.0)
    s.x2d[300], s.x1d[700] = 50.0, 3.0
    assert Reach().refusal(s).startswith("reference 'edge' at sample 300 (t=0.3 s): velocity 50 rad/s")


def test_an_iteration_dependent_reference_is_refused_only_at_the_trial_that_leaves():
    ts = TrajectorySet([Sinusoids([(0.5, 1.0, 0.0)], name="slow"), Sinusoids([(2.61, 1.0, 0.0)], name="wide")],
                       schedule=[0, 0, 0, 1])
    assert refusal(ts, trials=3) is None                         # trials 0, 1, 2 run 'slow'
    line = ("reference 'wide' trial 3 at sample 0 (t=0 s): position 2.61 rad beyond the reach 2.45 rad "
            "(angle_limit 2.5 - margin 0.05)")
    assert refusal(ts, trials=4) == line
    assert refusal(ts, trials=1000) == line                      # the first trial that leaves
    assert refusal(ts, first_trial=4, trials=3) is None          # trials 4, 5, 6 run 'slow'
    assert refusal(ts, first_trial=5, trials=3) == line.replace("trial 3", "trial 7")


def test_a_margin_that_leaves_no_angle_is_refused():
    with pytest.raises(ValueError, match="reach_margin=2.5 must be in"):
        Reach(margin=2.5).validate()
    with pytest.raises(ConfigError, match="reach_margin=-0.1 must be in"):
        load_config(None, reach_margin=-0.1)


def test_the_limits_section_holds_the_margin_and_the_acceleration_limit_and_the_config_reads_them(tmp_path):
    entries = {s.name: s for s in sections.SECTIONS["limits"]}
    assert (entries["reach_margin"].default, entries["acceleration_limit"].default) == (0.05, 20.0)
    assert entries["reach_margin"].low == 0.0 and entries["acceleration_limit"].low > 0.0
    path = tmp_path / "c.yaml"
    path.write_text("limits: {angle_limit: 2.0, reach_margin: 0.1, acceleration_limit: 5.0}\n")
    cfg = load_config(str(path))
    assert cfg.reach == Reach(2.0, 20.0, 0.1, 5.0)
    assert cfg.section_values()["limits"] == {"angle_limit": 2.0, "velocity_limit": 20.0, "reach_margin": 0.1,
                                              "acceleration_limit": 5.0}


def test_the_papers_references_and_every_shipped_configuration_pass_with_room():
    from pam_study.spec import load_study

    cfg = load_config(None)
    cfg.check_reach(trials=1000)
    reach = cfg.reach
    for _, s in trial_references(paper_pair(), cfg.spec.T, cfg.spec.dt, 0, 2):
        assert np.max(np.abs(s.x1d)) <= 0.5 * reach.angle and np.max(np.abs(s.x2d)) <= 0.1 * reach.velocity_limit
        assert np.max(np.abs(s.dx2d)) <= 0.1 * reach.acceleration_limit
    studies = os.path.join(SRC, "pam_study", "config")
    for name in sorted(os.listdir(studies)):
        if name != "section6.yaml":
            load_study(os.path.join(studies, name))             # refuses a point outside the reach
    load_config(os.path.join(studies, "section6.yaml")).check_reach()
    # the reference node's shipped parameters over its table's defaults: its first two trials pass
    from pam_reference.reference_node import REFERENCE_PARAMS
    with open(os.path.join(SRC, "pam_reference", "config", "reference_paper.yaml")) as fh:
        given = yaml.safe_load(fh)["reference_node"]["ros__parameters"]
    values = {**{p.name: p.default for p in REFERENCE_PARAMS}, **given}
    life = TrialLifecycle(load_set(values["trajectories"]), values["T"], 1.0 / values["rate_hz"], values["first_trial"],
                          1.0, plant_service="/pam/plant/reset", reach=sections.reach(values))
    assert life.trial_reset(True).answer[0]


# -- property: passed references stay inside, refused ones name a sample outside ---------------
term = st.tuples(st.floats(0.0, 3.0), st.floats(0.0, 40.0), st.floats(-math.pi, math.pi))
trajectory = st.tuples(st.lists(term, min_size=1, max_size=2), st.floats(-1.0, 1.0))
reaches = st.builds(Reach, st.floats(0.5, 3.0), st.floats(0.5, 30.0), st.floats(0.0, 0.45), st.floats(0.5, 60.0))


@settings(max_examples=examples(300), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(trajectory, min_size=1, max_size=3), st.data(), reaches, st.integers(1, 6))
def test_a_passed_reference_never_leaves_the_limits_and_a_refusal_names_a_sample_outside(trajs, data, reach, trials):
    ts = TrajectorySet([Sinusoids(terms, offset, name=f"r{i}") for i, (terms, offset) in enumerate(trajs)],
                       data.draw(st.lists(st.integers(0, len(trajs) - 1), min_size=1, max_size=4)))
    T_, dt = 0.5, 1e-3
    why = refusal(ts, reach, trials=trials, T=T_, dt=dt)
    # the references the simulated trials run (pam_offline.runner.run_trial: trajectories.samples(k, T, dt))
    refs = [ts.samples(k, T_, dt) for k in range(trials)]

    def inside(s):
        return (np.all(np.abs(s.x1d) <= reach.angle) and np.all(np.abs(s.x2d) <= reach.velocity_limit)
                and np.all(np.abs(s.dx2d) <= reach.acceleration_limit))
    if why is None:
        assert all(inside(s) for s in refs)
        return
    m = re.fullmatch(r"reference '(r\d)'( trial (\d+))? at sample (\d+) \(t=\S+ s\): (position|velocity|acceleration) "
                     r"(\S+) .*", why)
    assert m, why
    k = int(m.group(3)) if m.group(3) else 0
    assert m.group(2) is not None or len(set(ts.schedule)) == 1
    assert all(inside(s) for s in refs[:k]) and not inside(refs[k]) and refs[k].name == m.group(1)
    i, column = int(m.group(4)), {"position": "x1d", "velocity": "x2d", "acceleration": "dx2d"}[m.group(5)]
    limit = {"x1d": reach.angle, "x2d": reach.velocity_limit, "dx2d": reach.acceleration_limit}[column]
    value = getattr(refs[k], column)[i]
    assert abs(value) > limit and math.isclose(float(m.group(6)), value, rel_tol=1e-3, abs_tol=1e-3)


# -- the trial lifecycle: at start and at each reset --------------------------------------------
def lifecycle(trajectories, first_trial=0, logs=None):
    return TrialLifecycle(trajectories, T, DT, first_trial, 1.0, plant_service="/pam/plant/reset",
                          clock=lambda: 0, wall=lambda: 0.0, reach=Reach(),
                          log=lambda level, text: (logs if logs is not None else []).append((level, text)))


def test_the_lifecycle_refuses_the_reset_of_the_trial_that_leaves_and_changes_nothing():
    ts = TrajectorySet([Sinusoids([(0.5, 1.0, 0.0)], name="slow"), Sinusoids([(2.61, 1.0, 0.0)], name="wide")])
    logs = []
    life = lifecycle(ts, logs=logs)
    step = life.trial_reset(True)
    assert step.answer[0] and step.reset_plant == 0
    life.plant_reset_answered(0, {"start_ns": 0, "x1_0": 0.7, "trial_id": "0123456789abcdef"})
    running = dict(life.status)
    step = life.trial_reset(True)                     # trial 1 runs 'wide'
    line = refusal(ts, first_trial=1)
    assert line.startswith("reference 'wide' trial 1 at sample 0")
    assert step.answer == (False, f"trial refused: {line}")
    assert step.reset_plant is None and step.statuses == [] and life.pending is None
    assert life.status == running and life.k == 0     # trial 0 runs on, k not advanced
    assert ("error", f"trial 1 refused: {line}") in logs


def test_the_lifecycle_refuses_at_construction_a_first_trial_outside_the_reach():
    ts = TrajectorySet([Sinusoids([(0.5, 1.0, 0.0)], name="slow"), Sinusoids([(2.61, 1.0, 0.0)], name="wide")])
    lifecycle(ts, first_trial=0)
    with pytest.raises(ValueError, match=r"^reference 'wide' trial 1 at sample 0 \(t=0 s\): position 2.61 rad"):
        lifecycle(ts, first_trial=1)


# -- the entry points -------------------------------------------------------------------------
def config_file(tmp_path, trajectories: str, schedule: str = "[0, 1]", extra: str = "") -> str:
    path = tmp_path / "cfg.yaml"
    path.write_text(f"trial: {{T: 0.2, t_delta: 0.1}}\ntrials: 2\n{extra}"
                    f"trajectories: {{trajectories: [{trajectories}], schedule: {schedule}}}\n")
    return str(path)


def test_pam_offline_refuses_a_reference_outside_the_reach_before_any_trial_in_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    code = offline_main(["--config", config_file(tmp_path, f"{SLOW}, {WIDE}"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == ("pam_offline: reference 'wide' trial 1 at sample 0 (t=0 s): position 2.61 rad beyond the reach "
                   "2.45 rad (angle_limit 2.5 - margin 0.05)\n")
    assert not out.exists()                            # nothing ran, nothing written


def test_pam_offline_runs_a_set_whose_out_of_reach_trajectory_no_trial_of_the_run_uses(tmp_path, capsys):
    path = config_file(tmp_path, f"{SLOW}, {WIDE}", schedule="[0, 0, 1]")
    assert offline_main(["--config", path, "--controller", "pid", "--quiet"]) == 0    # trials 0 and 1 run 'slow'
    assert "2/2 trials completed" in capsys.readouterr().out


def test_pam_experiment_refuses_before_out_is_touched_and_before_any_node_starts(tmp_path, capsys):
    from pam_bringup.experiment import main as experiment_main, run

    out = tmp_path / "exp"
    path = config_file(tmp_path, f"{SLOW}, {WIDE}", schedule="[0, 0, 0, 1]")
    # trials 0 and 1 run 'slow'; starting at trial 2, the run's trials 2 and 3 include 'wide' at 3
    code = experiment_main(["--config", path, "--out", str(out), "--mode", "lockstep", "--first-trial", "2"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("pam_experiment: reference 'wide' trial 3 at sample 0 (t=0 s): position")
    assert err.count("\n") == 1 and not out.exists()
    cfg = load_config(path)
    with pytest.raises(ConfigError, match="^reference 'wide' trial 3 "):
        run(cfg, "lockstep", str(out), first_trial=2)
    assert not out.exists()                            # refused before the folder, the domain, the nodes


def test_pam_study_refuses_a_point_and_a_seeds_spread_limits_outside_the_reach_before_any_unit(tmp_path, capsys):
    from pam_study.cli import main as study_main
    from pam_study.spec import load_study, spread_values

    base = "base: {trial: {T: 2.0, t_delta: 0.5}}\ncontrollers: [pid]\ntrials: 2\nseeds: 20\n"
    grid = tmp_path / "grid.yaml"
    grid.write_text(base + "grid: {limits.angle_limit: [2.5, 0.9]}\n")
    out = tmp_path / "out"
    assert study_main([str(grid), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"pam_study: {grid}: point 1 {{'limits.angle_limit': 0.9}}: reference "
                          "'paper_odd_cos(0.2pi t)' trial 1 at sample 0 (t=0 s): position 1 rad beyond the reach "
                          "0.85 rad")
    assert err.count("\n") == 1 and not out.exists()
    # the velocity limit spread per seed: 0.7 (1 + 0.2 U(-1, 1)) drops below the references' peak for some seeds
    spread = tmp_path / "spread.yaml"
    spread.write_text(base.replace("t_delta: 0.5}", "t_delta: 0.5}, limits: {velocity_limit: 0.7}")
                      + "spread: {limits.velocity_limit: 0.2}\n")
    with pytest.raises(ValueError, match=r"point 0 \{\} seed (\d+): reference .* velocity"):
        load_study(str(spread))
    try:
        load_study(str(spread))
    except ValueError as exc:
        seed = int(re.search(r"seed (\d+)", str(exc)).group(1))
    peak = max(float(np.max(np.abs(s.x2d))) for _, s in trial_references(paper_pair(), 2.0, 1e-3, 0, 2))
    cfg = load_config(None)
    cfg.set_limits({**cfg.section_values()["limits"], "velocity_limit": 0.7})
    drawn = [spread_values({"limits.velocity_limit": 0.2}, 0, cfg, s)["limits.velocity_limit"] for s in range(20)]
    assert drawn[seed] < peak and all(v >= peak for v in drawn[:seed])     # the first seed whose limit is below


# -- a run with no completed trial --------------------------------------------------------------
def test_a_run_with_no_completed_trial_says_so_with_the_reason_instead_of_nan(capsys):
    diverged = {"k": 0, "status": "diverged", "reason": "angle |x1|=2.6 rad beyond the limit 2.5 rad",
                "constraint_ok": False, "J": None, "max_e1": None, "rms_e1": None}
    summary = {"controller": "barrier", "trials": [diverged, {**diverged, "k": 1, "status": "aborted",
                                                              "reason": "x" * 5000}]}
    print_final(final_summary(summary), 0.15)
    print_final(final_summary({"controller": "pid", "trials": []}), 0.15)
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["== barrier: no trial completed (0/2 trials); constraint held in every trial: NO (1 aborted, "
                     "1 diverged of 2 trials); trial 0 diverged: angle |x1|=2.6 rad beyond the limit 2.5 rad",
                     "== pid: no trial completed: no trial ran"]
    ok = {"k": 0, "status": "ok", "reason": "", "constraint_ok": True, "J": 0.01, "max_e1": 0.002, "rms_e1": 0.001}
    print_final(final_summary({"controller": "barrier", "trials": [ok, diverged]}), 0.15)
    assert "1/2 trials completed" in capsys.readouterr().out


# -- reference_node: a reset refused through the processes ---------------------------------------
@pytest.mark.ros
def test_reference_node_refuses_the_reset_of_a_trial_outside_the_reach_and_a_start_at_it(tmp_path, ros_stack):
    from pam_bringup.experiment import node_parameters

    cfg = load_config(config_file(tmp_path, f"{SLOW}, {WIDE}"))
    line = refusal(cfg.trajectories, cfg.reach, first_trial=1, T=cfg.spec.T, dt=cfg.spec.dt)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False
    stack = ros_stack(params)
    try:
        driver = stack.up("reach_test", peers=True)
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: any(s["k"] == 0 and s["phase"] in ("ended", "aborted")
                                             for s in driver.statuses), 60.0, stack.procs)
        fut = driver.trial_reset.call_async(driver.Trigger.Request())
        assert driver.spin_until(fut.done, 30.0, stack.procs)
        assert (fut.result().success, fut.result().message) == (False, f"trial refused: {line}")
        assert not any(s["k"] == 1 for s in driver.statuses)     # trial 1 never started
        assert f"trial 1 refused: {line}" in stack.node("reference_node").log_text()
        # started at trial 1, the node refuses to start: exit status 2 and the line
        late = stack.start("reference_node", args=["-p", "first_trial:=1"])
        assert late.proc.wait(timeout=60) == 2
        assert f"ReferenceNode: refused: {line}" in late.log_text()
    finally:
        stack.close()

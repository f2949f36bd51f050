"""The trial lifecycle has one owner, the reference node: while a trial runs, the plant refuses a
reset (nothing moves, no reset index spent, so later seeded draws do not shift) and a set of the
parameters the trial is made of (its physics, valve and state limits, watchdog), each with the
reason; between trials both are accepted.  First the ROS-free rules of PlantSide (a trial runs from
the running status latched for the plant's last reset until its end is heard or its sample N was
read), then the same over the three real nodes in lockstep: a hand call of pam/plant/reset and
``pam_ros2 param set`` during a trial are refused and the trial equals the offline trial bit for bit."""
from __future__ import annotations

import os
import signal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cli_run
from lanes import examples
from pam_bringup.experiment import node_parameters
from pam_bringup.processes import executable, leftover_nodes
from pam_contract import contract
from pam_core import sections
from pam_core.ilc.controllers import TrialSpec
from pam_core.plant.model import PamParameters
from pam_core.reference.trajectories import load_set
from pam_core.trial_lifecycle import TrialLifecycle
from pam_hardware.plant_side import TRIAL_FIXED, PlantConfig, PlantSide, ResetRefused
from pam_hardware.sim_backend import SimBackend
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial

U_O = PamParameters.u_o
DT = 1e-3
DT_NS = 1_000_000
T = 0.05                    # N = 50 samples
N = 50


def lockstep_side(logs=None):
    backend = SimBackend(dt=DT, seed=3)
    backend.open()
    config = PlantConfig(dt=DT, u_o=U_O, valve_v_min=-20.0, valve_v_max=25.0, lockstep=True)
    log = (lambda level, text: logs.append(text)) if logs is not None else (lambda level, text: None)
    return PlantSide(backend, config, log=log, bad_kinds=contract.BAD_KINDS)


def running(k, answer, T=T, dt=DT):
    return {"k": k, "phase": "running", "start_ns": answer["start_ns"], "T": T, "dt": dt,
            "trial_id": answer["trial_id"]}


def start_trial(side, k):
    """A reset, then the reference node's running status of trial k for it; the reset answer."""
    answer, _ = side.reset()
    side.trial_status(running(k, answer))
    return answer


def push(side, samples):
    """``samples`` commands, each answering the current stamp (a push on the left valve); the states."""
    return [side.command(side.stamp, U_O + 1.0, U_O - 1.0, side.command_trial) for _ in range(samples)]


def joint(side):
    return side.backend.sim.x1, side.backend.sim.x2


# -- the reset, ROS-free ------------------------------------------------------------------------
def test_a_reset_while_a_trial_runs_is_refused_with_the_reason_moves_nothing_and_spends_no_draw():
    logs = []
    side, twin = lockstep_side(logs), lockstep_side()      # twin: the same trial without the call
    start_trial(side, 0)
    start_trial(twin, 0)
    states = push(side, 10)
    before = (side.stamp, joint(side), side.reset_index, side.steps)
    with pytest.raises(ResetRefused) as refused:
        side.reset()
    assert "trial 0 is running" in str(refused.value) and "reference node" in str(refused.value)
    assert (side.stamp, joint(side), side.reset_index, side.steps) == before       # nothing moved, no draw spent
    assert side.refused["trial_running"] == 1 and "plant reset refused [trial_running] (1 so far)" in logs[-1]
    # the trial goes on exactly as the one that never saw the call, to its sample N
    states += push(side, N - 10)
    assert states == push(twin, N)                                                  # bit for bit
    assert side.running_trial() is None                                             # sample N was read
    # the next reset draws what it draws without the refused call: reset index 1 on both
    mine, twins = side.reset()[0], twin.reset()[0]
    assert {**mine, "trial_id": None} == {**twins, "trial_id": None} and mine["trial_id"] != twins["trial_id"]


def test_a_trial_stops_running_at_its_end_an_idle_status_or_its_sample_n_and_only_for_this_plants_reset():
    side = lockstep_side()
    answer = start_trial(side, 3)
    push(side, 5)
    assert side.running_trial() == 3
    side.trial_status({"k": 2, "phase": "aborted", "reason": "an older trial"})     # not this trial's end
    assert side.running_trial() == 3
    side.trial_status({**running(3, answer), "phase": "ended"})
    assert side.running_trial() is None
    answer = side.reset()[0]                                                         # accepted after the end
    side.trial_status(running(4, answer))
    assert side.running_trial() == 4
    side.trial_status({"k": -1, "phase": "idle"})          # a reference node started afresh: no trial of its runs
    assert side.running_trial() is None
    answer = side.reset()[0]
    side.trial_status(running(5, answer))
    answer_5 = answer
    side.trial_status({**running(6, answer), "start_ns": answer["start_ns"] - DT_NS})   # not this reset's
    assert side.running_trial() == 5
    side.trial_status({**running(6, answer), "trial_id": "0" * 16})                     # another plant's trial
    assert side.running_trial() == 5
    side.trial_status({**running(5, answer), "phase": "aborted", "trial_id": "0" * 16})  # not its end either
    assert side.running_trial() == 5
    side.trial_status(running(5, answer_5, T="soon"))                                  # no window: never locks
    assert side.running_trial() is None
    side.trial_status(running(5, answer_5))
    assert side.running_trial() == 5
    push(side, N)                                             # every state read: the reference node may be gone
    assert side.running_trial() is None and side.reset()[0]["reset_index"] == 3


def test_an_idle_status_ends_the_hold_only_from_the_status_topics_one_publisher():
    logs = []
    side = lockstep_side(logs)
    start_trial(side, 3)
    push(side, 5)
    side.trial_status({"k": -1, "phase": "idle"}, sole_source=False)     # a stray's, beside the reference node
    assert side.running_trial() == 3 and side.refused["foreign_source"] == 1
    assert "an idle status while trial 3 runs" in logs[-1]
    with pytest.raises(ResetRefused):
        side.reset()
    side.trial_status({"k": -1, "phase": "idle"}, sole_source=True)      # the one publisher started afresh
    assert side.running_trial() is None


def test_the_running_trials_abort_puts_the_valves_at_preload_at_once_and_refuses_its_later_commands():
    logs = []
    side = lockstep_side(logs)
    answer = start_trial(side, 3)
    push(side, 5)
    assert side.backend.u != (U_O, U_O)                                  # the trial's push is on the valves
    stamp, steps = side.stamp, side.steps
    side.trial_status({**running(3, answer), "phase": "aborted", "reason": "a new publisher during the trial"})
    assert side.backend.u == (U_O, U_O) and side.running_trial() is None  # at once: no watchdog time-out
    assert "trial 3 aborted by the reference node ('a new publisher during the trial')" in logs[-1]
    for _ in range(3):                                # the controller's commands still in flight: none written
        assert side.command(side.stamp, U_O + 2.0, U_O - 2.0, side.command_trial) is None
    assert side.backend.u == (U_O, U_O) and (side.stamp, side.steps) == (stamp, steps)
    assert side.refused["outside_window"] == 3
    answer = side.reset()[0]                                             # the next trial runs as any
    side.trial_status(running(4, answer))
    push(side, 2)
    assert side.backend.u == (U_O + 1.0, U_O - 1.0) and side.running_trial() == 4


def test_an_abort_of_another_trial_or_after_the_end_moves_no_valve():
    side = lockstep_side()
    answer = start_trial(side, 3)
    push(side, 5)
    u = side.backend.u
    side.trial_status({**running(3, answer), "phase": "aborted", "trial_id": "0" * 16})   # another plant's trial
    side.trial_status({**running(2, answer), "phase": "aborted"})                         # another k
    assert side.backend.u == u and side.running_trial() == 3


def test_realtime_a_trial_stops_running_by_the_plants_own_clock_whoever_is_gone():
    """Realtime: the grid runs on without any command, so a trial whose reference node and controller
    are gone stops running T after its start (the stale-command duty has put the valves at preload)."""
    wall = [10_000_000_000]
    side = PlantSide(SimBackend(dt=DT, seed=3), PlantConfig(dt=DT, u_o=U_O, valve_v_min=-20.0, valve_v_max=25.0),
                     wall=lambda: wall[0], clock=lambda: wall[0], bad_kinds=contract.BAD_KINDS)

    def tick():
        wall[0] += DT_NS
        return side.tick(wall[0])
    tick()
    answer = start_trial(side, 0)
    assert tick()[0] == answer["start_ns"]
    for _ in range(N - 1):
        tick()
    assert side.running_trial() == 0 and side.stamp == answer["start_ns"] + (N - 1) * DT_NS
    with pytest.raises(ResetRefused):
        side.reset()
    tick()                                                                            # sample N read
    assert side.running_trial() is None and side.reset()[0]["reset_index"] == 1


def test_the_reference_node_ends_a_trial_before_it_resets_the_plant_on_every_path():
    """The lifecycle's steps played into a plant side in the shell's order (statuses, then the
    plant reset): superseding mid-trial, a reset after sample N before the summary, after the
    summary, after a supervision abort.  The plant accepts every one; the same reset ahead of the
    trial's end (the order the shell waits for the status readers' acknowledgement to avoid) is
    refused."""
    side, wall = lockstep_side(), [100.0]
    life = TrialLifecycle(load_set("paper"), T, DT, 0, 1.0, plant_service="/pam/plant/reset",
                          clock=lambda: side.stamp, wall=lambda: wall[0])

    def play(step):
        for status in step.statuses:
            side.trial_status(status)
        if step.reset_plant is not None:
            play(life.plant_reset_answered(step.reset_plant, side.reset()[0]))     # ResetRefused: the test fails

    play(life.trial_reset(True))
    push(side, 10)
    play(life.trial_reset(True))                                          # superseding trial 0 at sample 10
    push(side, N)
    play(life.trial_reset(True))                                          # trial 1 past sample N, no summary yet
    push(side, 5)
    play(life.summary({"k": 2, "status": "aborted", "reason": "diverged"}))   # the controller ended it early
    play(life.trial_reset(True))
    push(side, 5)
    wall[0] += T + 2.0                                                    # the controller silent: supervision
    play(life.tick(True, 5.0, 1.0))
    play(life.trial_reset(True))
    assert (life.status["k"], life.status["phase"]) == (4, "running")
    assert [(k, v["lifecycle_status"]) for k, v in life.verdicts.items()] == [(k, "aborted") for k in range(4)]
    assert side.reset_index == 5 and side.refused.get("trial_running", 0) == 0
    push(side, 5)
    step = life.trial_reset(True)                                         # the plant hears the reset first
    with pytest.raises(ResetRefused, match="trial 4 is running"):
        side.reset()
    play(step)                                                            # then the end: accepted
    assert side.reset_index == 6


EVENTS = st.one_of(st.tuples(st.just("commands"), st.integers(1, 30)), st.tuples(st.just("reset"), st.just(0)),
                   st.tuples(st.just("running"), st.integers(0, 3)), st.tuples(st.just("end"), st.integers(0, 3)),
                   st.tuples(st.just("idle"), st.just(0)), st.tuples(st.just("stray_end"), st.integers(0, 3)))


@settings(max_examples=examples(300), deadline=None)
@given(st.lists(EVENTS, max_size=40))
def test_any_interleaving_refuses_a_reset_exactly_while_a_trial_runs_and_a_refused_one_spends_no_draw(events):
    """Commands, hand resets and the reference node's statuses in any order: a reset is refused
    exactly while the trial of the last reset's running status is neither ended (its k, or idle;
    a running status heard after its end arms nothing) nor past its sample N, and so is a set of valve_v_max; a refused reset leaves the stamp, the
    joint and the reset index as they were, and the accepted ones draw the seeded starts 0, 1, 2, ...
    in order, as if the refused ones had never been called."""
    side, draws = lockstep_side(), SimBackend(dt=DT, seed=3)
    # the last accepted reset; the k running on it; commands since; the k of the last running status
    # taken on it (an idle status releases the hold but not that); that trial's end heard (for good)
    answer, runs, since, armed, ended = None, None, 0, None, False
    for kind, arg in events:
        if kind == "commands":
            push(side, arg)
            since += arg
        elif kind == "running" and answer is not None:
            side.trial_status(running(arg, answer))
            runs, armed = (runs, armed) if ended else (arg, arg)
        elif kind == "end":             # the reference node's end of trial k (this reset's trial id)
            side.trial_status({"k": arg, "phase": "ended" if arg % 2 else "aborted",
                               "trial_id": answer["trial_id"] if answer else None})
            ended = ended or arg == armed
            runs = None if arg == runs else runs
        elif kind == "stray_end":       # an end of another trial id (a stray): releases nothing
            side.trial_status({"k": arg, "phase": "aborted", "trial_id": "f" * 16})
        elif kind == "idle":
            side.trial_status({"k": -1, "phase": "idle"})
            runs = None
        elif kind == "reset":
            open_now = runs is not None and since < N
            assert (side.parameter_refusal({"valve_v_max": 1.0}) is not None) == open_now
            before = (side.stamp, joint(side), side.reset_index)
            if open_now:
                with pytest.raises(ResetRefused, match=f"trial {runs} is running"):
                    side.reset()
                assert (side.stamp, joint(side), side.reset_index) == before
            else:
                answer = side.reset()[0]
                assert (answer["x1_0"], answer["x2_0"]) == draws.home(0.7, 1.0)    # the next seeded draw
                runs, since, armed, ended = None, 0, None, False


# -- the parameters, ROS-free -------------------------------------------------------------------
def test_the_trials_parameters_are_read_only_while_it_runs_with_the_reason_and_settable_between_trials():
    assert {"u_o", "J", "delta_u", "valve_v_min", "valve_v_max", "valve_rate_limit", "angle_limit",
            "velocity_limit", "a_sin", "substeps", "x1_0_spread", "command_timeout_s"} <= TRIAL_FIXED
    assert {s.name for s in sections.PLANT + sections.VALVES + sections.LIMITS} <= TRIAL_FIXED
    side = lockstep_side()
    assert side.parameter_refusal({"valve_v_max": 1000.0}) is None                   # no trial yet
    answer = start_trial(side, 7)
    push(side, 3)
    why = side.parameter_refusal({"valve_v_max": 1000.0, "u_o": 3.0, "fault.drop_states": 0.5})
    assert why.startswith("u_o, valve_v_max: read-only while trial 7 runs") and "set it between trials" in why
    assert "fault" not in why
    assert "J: read-only while trial 7 runs" in side.parameter_refusal({"J": 1.0})
    # what does not change the trial stays settable: faults, logging, the next reset's settings
    for name in ("fault.drop_states", "miss_burst_warn", "lockstep_resend_s", "reset_timeout_s", "start_pose_rad"):
        assert side.parameter_refusal({name: 1.0}) is None, name
    # a backend's own table, as plant_node passes it
    assert "backend.gain" in side.parameter_refusal({"backend.gain": 2.0}, TRIAL_FIXED | {"backend.gain"})
    side.trial_status({**running(7, answer), "phase": "aborted", "reason": "diverged"})
    assert side.parameter_refusal({"valve_v_max": 1000.0, "J": 1.0}) is None


# -- over the three real nodes ------------------------------------------------------------------
PAM_ROS2 = executable("pam_tools", "pam_ros2")


@pytest.mark.ros
def test_a_hand_reset_and_physics_sets_during_a_trial_are_refused_and_the_trials_equal_offline(
        tmp_path, ros_domain_id, ros_stack):
    cfg = load_config(None, trials=2, seed=4)
    cfg.spec = TrialSpec(T=1.0, dt=DT, t_delta=0.5, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True,
                             sensor_timeout_s=600.0)      # the controller is held below: no stale-sensor abort
    params["ilc_node"]["auto_advance"] = False
    params["reference_node"]["supervision_margin_s"] = 600.0
    v_max = params["plant_node"]["valve_v_max"]
    stack = ros_stack(params)
    ilc = None
    try:
        driver = stack.up("lifecycle_owner_test", follow_samples=True)
        procs = stack.procs
        hand = driver.node.create_client(driver.Trigger, contract.PLANT_RESET)
        assert driver.spin_until(hand.service_is_ready, 30.0, procs)
        assert driver.set_parameters("/plant_node", {"miss_burst_warn": 10}, procs)[0].successful   # no trial yet
        stack.trial_until_sample(0, 200)
        # the controller held (SIGSTOP) inside trial 0: in lockstep the trial waits for it, so every
        # call below lands inside the trial, whatever the machine's load
        ilc = stack.node("ilc_node")
        os.killpg(ilc.pid, signal.SIGSTOP)
        answer = driver.call(hand, driver.Trigger.Request(), 30.0, procs)
        assert not answer.success and "plant reset refused: trial 0 is running" in answer.message, answer.message
        out = cli_run.run(PAM_ROS2, "param", "set", "/plant_node", "valve_v_max", "1000.0", "--timeout", "60")
        assert out.returncode == 1 and "Setting parameter failed: valve_v_max: read-only while trial 0 runs" \
            in out.stderr, (out.stdout, out.stderr)
        for name, value in (("u_o", 3.0), ("J", 0.5)):
            result = driver.set_parameters("/plant_node", {name: value}, procs)[0]
            assert not result.successful and f"{name}: read-only while trial 0 runs" in result.reason, result.reason
        assert driver.set_parameters("/plant_node", {"miss_burst_warn": 20}, procs)[0].successful
        os.killpg(ilc.pid, signal.SIGCONT)
        ilc = None
        assert driver.spin_until(lambda: 0 in driver.summaries and any(
            s["k"] == 0 and s["phase"] == "ended" for s in driver.statuses), 60.0, procs)
        # between trials the same sets are accepted (and the range put back for trial 1)
        for value in (1000.0, v_max):
            assert driver.set_parameters("/plant_node", {"valve_v_max": value}, procs)[0].successful
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: 1 in driver.summaries, 60.0, procs)
    finally:
        if ilc is not None:
            os.killpg(ilc.pid, signal.SIGCONT)
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    assert [s["k"] for s in driver.statuses if s["phase"] == "running"] == [0, 1]
    assert not [s for s in driver.statuses if s["phase"] == "aborted"]
    plant, ctrl, valves = build(cfg)
    for k in (0, 1):
        expected = run_trial(cfg, plant, ctrl, valves, k).summary_entry()
        got = driver.summaries[k]
        assert got["status"] == "ok", got
        # bit for bit: trial 0 with the refused calls in it, trial 1's draw not shifted by them
        assert (got["x1_0"], got["J"]) == (expected["x1_0"], expected["J"]), k

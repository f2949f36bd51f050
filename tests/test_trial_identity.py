"""The trial identity, without processes: the plant side (pam_hardware.plant_side.PlantSide over
the simulator backend) issues a trial id at each reset and applies only that trial's commands,
stamped inside its window and not ahead of its clock; the controller side (ControllerSide) arms
and ends trials only on a status and a reference of one id, and its shell's source rule
(source_refusal).  What the valves got is read at the backend."""
from __future__ import annotations

import re

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from pam_core.ilc.controller_side import REFERENCE_NODE, UNKNOWN_NODE, source_refusal
from pam_core.trial_lifecycle import NO_TRIAL, TRIAL_ID_LEN, is_trial_id, new_trial_id
from pam_hardware.sim_backend import SimBackend
from test_controller_side import DT_NS as CTRL_DT_NS
from test_controller_side import START, X1_0, Side, ref, running
from test_plant_side import DT_NS, U_O, Rig, started

V_MIN, V_MAX = 0.0, 10.0


def sim_rig(lockstep=False):
    b = SimBackend(dt=1e-3, seed=3)
    return Rig(b, lambda: b.u, lockstep=lockstep)


def clamp(u):
    return min(max(u, V_MIN), V_MAX)


def status_of(rig, answer, T=0.01, **over):
    return {"phase": "running", "k": 0, "start_ns": answer["start_ns"], "T": T, "dt": 1e-3,
            "trial_id": answer["trial_id"], **over}


# -- the plant side ---------------------------------------------------------------------------
def test_each_reset_issues_a_new_trial_id_of_fixed_length_in_its_answer():
    rig = sim_rig()
    ids = [rig.side.reset()[0]["trial_id"] for _ in range(20)]
    assert all(re.fullmatch(f"[0-9a-f]{{{TRIAL_ID_LEN}}}", i) for i in ids) and len(set(ids)) == 20
    assert rig.side.trial_id == ids[-1] and rig.side.command_trial == ids[-1].encode("ascii")
    assert all(is_trial_id(new_trial_id()) for _ in range(100)) and not is_trial_id(NO_TRIAL)


def test_before_any_reset_every_command_is_refused_as_foreign_and_nothing_is_written():
    rig = sim_rig()
    s = rig.tick()
    for trial in (b"", NO_TRIAL.encode(), b"0123456789abcdef"):
        assert rig.side.command(s[0], 9.0, 9.0, trial) is None
    assert rig.applied() == (U_O, U_O) and rig.side.refusals.nonzero() == {"foreign_trial": 3}
    assert "no trial: the plant was not reset" in rig.log_text()


def test_a_command_of_another_trial_is_refused_as_foreign_and_one_of_the_trial_just_ended_as_previous():
    rig = sim_rig()
    answer, s = started(rig)
    before = rig.side.command_trial
    rig.side.command(s[0], 8.0, 1.0, before)
    assert rig.applied() == (8.0, 1.0)
    answer, _ = rig.side.reset()
    s = rig.tick()
    rig.side.command(s[0], 9.0, 9.0, before)                              # a late command of the trial before
    rig.side.command(s[0], 9.0, 9.0, b"fedcba9876543210")                 # a stranger's
    rig.side.command(s[0], 9.0, 9.0, b"x" * 5000)                         # anything at all in frame_id
    assert rig.applied() == (U_O, U_O) and rig.side.holding
    assert rig.side.refusals.nonzero() == {"previous_trial": 1, "foreign_trial": 2}
    rig.side.command(s[0], 7.0, 2.0, rig.side.command_trial)              # the current trial's: applied
    assert rig.applied() == (7.0, 2.0)


def test_a_command_stamped_after_the_trials_last_sample_is_refused_and_the_valves_go_to_preload():
    rig = sim_rig(lockstep=True)
    answer, state = rig.side.reset()
    rig.side.trial_status(status_of(rig, answer, T=0.005))               # N = 5 samples after the first command
    for _ in range(6):                                                   # samples 0..5: the trial's window
        state = rig.side.command(state[0], 6.0, 3.0, rig.side.command_trial)
    assert rig.side.steps == 6 and rig.applied() == (6.0, 3.0)
    assert rig.side.command(state[0], 9.0, 9.0, rig.side.command_trial) is None     # sample 6: past the window
    assert rig.side.steps == 6 and rig.applied() == (U_O, U_O)           # the trial is over
    assert rig.side.refusals.nonzero() == {"outside_window": 1}


def test_a_status_of_another_trial_id_or_start_sets_no_window():
    rig = sim_rig(lockstep=True)
    answer, state = rig.side.reset()
    rig.side.trial_status(status_of(rig, answer, T=0.001, trial_id="fedcba9876543210"))
    rig.side.trial_status(status_of(rig, answer, T=0.001, start_ns=answer["start_ns"] + DT_NS))
    rig.side.trial_status(status_of(rig, answer, T=float("nan")))
    for _ in range(10):                                                  # no end: 10 samples all applied
        state = rig.side.command(state[0], 6.0, 3.0, rig.side.command_trial)
    assert rig.side.steps == 10 and sum(rig.side.refused.values()) == 0


def test_a_command_more_than_a_period_ahead_of_the_plants_clock_is_refused_and_locks_nobody_out():
    rig = sim_rig()
    answer, s = started(rig)
    for ahead in (2, 1000, 10**9):                                        # even of the current trial's id
        rig.side.command(s[0] + ahead * DT_NS, 9.0, 9.0, rig.side.command_trial)
    assert rig.applied() == (U_O, U_O) and rig.side.refusals.nonzero() == {"ahead_of_clock": 3}
    rig.side.command(s[0] + DT_NS, 4.0, 4.0, rig.side.command_trial)       # one period ahead: taken
    assert rig.applied() == (4.0, 4.0)
    s = rig.tick()
    s = rig.tick()
    rig.side.command(s[0], 5.0, 6.0, rig.side.command_trial)              # the controller's next answer
    assert rig.applied() == (5.0, 6.0)
    assert "more than a period ahead of the plant's state" in rig.log_text()


def test_within_a_trial_stamps_never_go_back_and_a_stamp_before_its_start_is_outside_its_window():
    rig = sim_rig(lockstep=True)
    answer, state = rig.side.reset()
    rig.side.command(state[0], 6.0, 3.0, rig.side.command_trial)
    assert rig.side.command(state[0] - DT_NS, 9.0, 9.0, rig.side.command_trial) is None
    assert rig.side.refusals.nonzero() == {"outside_window": 1}
    answer, state = rig.side.reset()                                      # the next trial: its own window
    assert rig.side.command(state[0], 7.0, 2.0, rig.side.command_trial) is not None
    assert rig.applied() == (7.0, 2.0)
    rig.side.command(state[0] + DT_NS, 8.0, 2.0, rig.side.command_trial)
    rig.side.command(state[0], 9.0, 9.0, rig.side.command_trial)          # older than the last accepted
    assert rig.side.refusals.nonzero() == {"outside_window": 1, "stamp_backwards": 1}


def test_refusals_by_kind_are_logged_once_a_second_with_the_count():
    rig = sim_rig()
    answer, s = started(rig)
    for _ in range(50):
        rig.side.command(s[0], 9.0, 9.0, b"fedcba9876543210")
    assert rig.side.refused["foreign_trial"] == 50
    assert rig.log_text().count("refused [foreign_trial]") == 1 and "(1 so far)" in rig.log_text()
    rig.clock.advance(1.0)
    rig.side.command(s[0], 9.0, 9.0, b"fedcba9876543210")
    assert "refused [foreign_trial] (51 so far)" in rig.log_text()


# -- any interleaving ---------------------------------------------------------------------------
OPS = st.one_of(
    st.tuples(st.just("tick"), st.integers(1, 3)),
    st.tuples(st.just("valid"), st.floats(-50, 50), st.floats(-50, 50)),
    st.tuples(st.just("foreign"), st.integers(-3, 3), st.binary(max_size=20)),
    st.tuples(st.just("previous"), st.integers(-3, 3)),
    st.tuples(st.just("stale"), st.integers(1, 5)),
    st.tuples(st.just("ahead"), st.integers(2, 10**6)),
    st.tuples(st.just("outside"), st.integers(1, 5)),
    st.tuples(st.just("reset"), st.just(0)),
)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(OPS, max_size=60))
def test_no_interleaving_of_foreign_stale_ahead_and_outside_commands_moves_the_valves_off_the_trials_own(ops):
    # the valves only ever hold the preload or a clamped valid command of the current trial, and
    # every valid command (the answer to the newest state) is applied, whatever came before it
    b = SimBackend(dt=1e-3, seed=3)
    rig = Rig(b, lambda: b.u)
    answer, s = started(rig)
    rig.side.trial_status(status_of(rig, answer, T=0.05))
    allowed, last, previous = {(U_O, U_O)}, None, None
    for op in ops:
        stamp, trial, refused = s[0], rig.side.command_trial, rig.side.refusals.total
        if op[0] == "tick":
            for _ in range(op[1]):
                s = rig.tick() or s
            continue
        if op[0] == "reset":           # as the reference node does it: the trial's end, then the reset
            rig.side.trial_status(status_of(rig, answer, T=0.05, phase="ended"))
            previous = rig.side.command_trial
            answer, s = started(rig)
            rig.side.trial_status(status_of(rig, answer, T=0.05))
            allowed, last = {(U_O, U_O)}, None
            assert rig.applied() == (U_O, U_O)
            continue
        if op[0] == "valid":
            if s[0] > answer["start_ns"] + 50 * DT_NS:
                continue                                                 # past the window: not valid any more
            u = (clamp(op[1]), clamp(op[2]))
            rig.side.command(stamp, op[1], op[2], trial)
            allowed.add(u)
            last = stamp
            assert rig.applied() == u and rig.side.refusals.total == refused
            continue
        if op[0] == "foreign":
            stamp, trial = stamp + op[1] * DT_NS, op[2] if op[2] != trial else b"not this trial"
        elif op[0] == "previous":
            stamp, trial = stamp + op[1] * DT_NS, previous if previous is not None else b""
        elif op[0] == "stale":
            stamp = (last if last is not None else answer["start_ns"]) - op[1] * DT_NS
        elif op[0] == "ahead":
            stamp += op[1] * DT_NS
        elif op[0] == "outside":        # after the trial's sample N (while no command set its sample 0), or before it
            stamp = answer["start_ns"] + (50 + op[1]) * DT_NS if last is None else answer["start_ns"] - op[1] * DT_NS
        rig.side.command(stamp, 9.5, 0.5, trial)
        assert rig.side.refusals.total == refused + 1, op
        assert rig.applied() in allowed, op
    assert rig.applied() in allowed


# -- the controller side ------------------------------------------------------------------------
TRIAL_A, TRIAL_B = "00000000000000aa", "00000000000000bb"


def start_with_id(s, k=0, trial_id=TRIAL_A, start_ns=START):
    out = s.side.reference(k, ref(k), trial_id)
    return out + s.side.trial_status(running(k, start_ns, trial_id=trial_id))


def test_a_trial_arms_only_on_a_status_and_a_reference_of_one_id_and_its_commands_carry_it():
    s = Side()
    s.side.reference(0, ref(0), TRIAL_B)
    s.side.trial_status(running(0, trial_id=TRIAL_A))
    assert s.side.trial is None                                           # ids differ: nothing armed
    s.side.reference(0, ref(0), TRIAL_A)
    assert s.side.trial.k == 0 and s.side.trial_id == TRIAL_A


def test_a_status_or_reference_of_the_running_trials_k_with_another_id_is_refused_and_ends_nothing():
    s = Side()
    start_with_id(s)
    s.state(START, X1_0, 0.0)
    assert s.side.trial_status({"k": 0, "phase": "aborted", "reason": "stray", "trial_id": TRIAL_B}) == ()
    assert s.side.reference(0, ref(0), TRIAL_B) == ()
    assert s.side.trial.k == 0 and s.side.refusals.counts["foreign_trial"] == 2
    s.state(START + CTRL_DT_NS, X1_0, 0.0)
    assert len(s.answers(START + CTRL_DT_NS)) == 1                         # still answered
    done = s.finished(s.side.trial_status({"k": 0, "phase": "aborted", "reason": "reset", "trial_id": TRIAL_A}))
    assert done.status == "aborted"                                       # its own id: ended


def test_a_stray_running_status_of_another_k_supersedes_nothing_without_its_reference():
    s = Side()
    start_with_id(s)
    s.state(START, X1_0, 0.0)
    for k in (1, 7, 99):
        assert s.side.trial_status(running(k, START + 10**9, trial_id=TRIAL_B)) == ()
    assert s.side.trial.k == 0
    s.state(START + CTRL_DT_NS, X1_0, 0.0)
    assert len(s.answers(START + CTRL_DT_NS)) == 1                         # still answered
    s.side.reference(99, ref(1), TRIAL_A)                                 # a reference of another id: no pair
    assert s.side.trial.k == 0


def test_a_stray_running_status_heard_before_the_ilc_armed_does_not_keep_it_from_arming_its_trial():
    # the stack's status of trial 0, then a stray latched running status of k=7 before trial 0's
    # reference: the trial still arms when its reference comes (the stray's hid it once)
    s = Side()
    s.side.trial_status(running(0, trial_id=TRIAL_A))
    s.side.trial_status(running(7, START + 10**9, trial_id=TRIAL_B))
    s.side.reference(0, ref(0), TRIAL_A)
    assert s.side.trial is not None and s.side.trial.k == 0 and s.side.trial.trial_id == TRIAL_A
    # a stray end of trial 0 (another id) does not drop its running status either
    s2 = Side()
    s2.side.trial_status(running(0, trial_id=TRIAL_A))
    s2.side.trial_status({"k": 0, "phase": "aborted", "reason": "stray", "trial_id": TRIAL_B})
    s2.side.reference(0, ref(0), TRIAL_A)
    assert s2.side.trial is not None and s2.side.trial.k == 0


@pytest.mark.parametrize("publishers, refused", [
    ([(REFERENCE_NODE, "/")], False),
    ([(REFERENCE_NODE, "/"), ("stranger", "/")], False),                  # among them: the trial rules decide
    ([], False),                                                          # not discovered yet
    ([(UNKNOWN_NODE, "/")], False),
    ([("stranger", "/")], True),
    ([(REFERENCE_NODE, "/rig2")], True),                                  # another stack's
])
def test_the_source_rule_refuses_what_cannot_be_the_stacks_reference_node(publishers, refused):
    why = source_refusal(publishers, "/")
    assert (why is not None) == refused
    if refused:
        assert why.startswith("not from the stack's reference node /reference_node (publishers: ")


# -- through the processes ------------------------------------------------------------------------
def stranger_command(stamp, frame_id):
    """What a careless ``ros2 topic pub`` sends: huge efforts, any stamp, any frame_id."""
    from sensor_msgs.msg import JointState

    from pam_contract import contract

    msg = JointState(name=list(contract.VALVE_NAMES), position=[0.0, 0.0], velocity=[0.0, 0.0], effort=[1e9, -1e9])
    msg.header.stamp = contract.to_time(stamp)
    msg.header.frame_id = frame_id
    return msg


@pytest.mark.ros
def test_a_stranger_on_the_valve_topic_moves_no_valve_and_the_lockstep_trial_equals_offline(
        tmp_path, ros_domain_id, ros_stack):
    # a stranger publishes valve commands every millisecond (no trial id, a made-up one, the real
    # trial's id copied from its status but stamped far ahead): the trial completes as offline (bit
    # for bit: lockstep), and the plant's /diagnostics names what it refused (a stray trial status is
    # the unit tests' above: through processes the ILC's graph-based source rule is not yet reliable).  The reference node's graph guard is off: it would refuse the
    # reset with the stranger on the graph (tests/test_graph_guard.py); this is the layer beneath it
    from sensor_msgs.msg import JointState

    from pam_bringup.experiment import node_parameters
    from pam_bringup.processes import leftover_nodes
    from pam_contract import contract
    from pam_core.ilc.controllers import TrialSpec
    from pam_offline.config import load_config
    from pam_offline.runner import run_experiment
    from test_diagnostics import DiagnosticsLog

    def config():
        cfg = load_config(None, trials=1, seed=3)
        cfg.spec = TrialSpec(T=1.0, dt=1e-3, t_delta=0.5, b_eps=0.15)
        cfg.validate()
        return cfg

    params = node_parameters(config(), "lockstep", 1000.0, str(tmp_path / "run"), first_trial=0, fresh=True)
    params["ilc_node"].update(auto_advance=False)
    params["reference_node"]["graph_guard"] = False
    stack = ros_stack(params, "lockstep")
    try:
        driver = stack.up("identity_test", peers=True)
        n, procs = driver.node, stack.procs
        log = DiagnosticsLog(driver)
        stranger = n.create_publisher(JointState, contract.VALVE_COMMAND, contract.LOOP_QOS)
        latest = [0]
        n.create_subscription(JointState, contract.JOINT_STATE,
                              lambda m: latest.__setitem__(0, contract.joint_state_from(m)[0]), contract.LOOP_QOS)

        def running_id():
            ids = [s.get("trial_id") for s in driver.statuses if s["phase"] == "running" and s["k"] == 0]
            return ids[-1] if ids else None

        def intrude():
            for frame, ahead in (("", 0), ("fedcba9876543210", 0), ("", 10**15), (running_id() or "", 10**12)):
                stranger.publish(stranger_command(latest[0] + ahead, frame))
        n.create_timer(1e-3, intrude)
        assert driver.spin_until(lambda: stranger.get_subscription_count() >= 1, 30.0, procs)
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: running_id() is not None, 30.0, procs)
        assert driver.spin_until(lambda: 0 in driver.summaries, 120.0, procs), \
            (stack.node("ilc_node").log_text()[-3000:], stack.node("plant_node").log_text()[-1500:])

        def plant_refused():
            # the copies of the real id stamped ahead: ahead of the clock during the trial, outside its
            # window once it ended (the lockstep trial may end before the stranger has read its id)
            best = (0, 0)
            for _, _, values, _ in log.items:
                counts = (int(values.get("bad_messages.foreign_trial", 0)),
                          int(values.get("bad_messages.ahead_of_clock", 0)) + int(values.get("bad_messages.outside_window", 0)))
                best = max(best, counts, key=min)
            return best
        assert driver.spin_until(lambda: min(plant_refused()) > 0, 10.0, procs)
        summary = driver.summaries[0]
        plant_log = stack.node("plant_node").log_text()
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    assert summary["status"] == "ok", summary
    assert "valve command refused [foreign_trial]" in plant_log
    assert "valve command refused [ahead_of_clock]" in plant_log or "valve command refused [outside_window]" in plant_log
    offline, _, _ = run_experiment(config(), out_dir=str(tmp_path / "offline"))
    assert summary["J"] == pytest.approx(offline["trials"][0]["J"], rel=1e-9, abs=1e-12)
    assert summary["max_u"] == pytest.approx(offline["trials"][0]["max_u"], rel=1e-9, abs=1e-12)

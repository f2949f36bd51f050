"""The controller side (pam_core.ilc.controller_side.ControllerSide), without processes: arming
and which trial, the done set, stamp -> sample index, the state rules (stamps going back, sample 0
at the first state at or after the start, a re-sent state answered again, late join), the status
rules (superseded, reset during the trial), the shared facts, the stale-sensor watchdog, the
running smallest barrier margin, the trial's end (summary entry, counters, the next trial), the
weights policy (one owner, resume, fresh start, archive, a trial whose learning could not be stored:
not ok, no next trial, the memory back to the stored one) and the refusals it counts.

Every test drives a real barrier controller on the paper's references; the commands are checked
against a TrialRunner (the object pam_offline drives) fed the same states."""
from __future__ import annotations

import os
import re
import shutil
import socket

import numpy as np
import pytest

from pam_core import durable
from pam_core.actuation import ValveLimits, ValveStage
from pam_core.ilc.controller_side import ControllerConfig, ControllerSide
from pam_core.ilc.controllers import REGISTRY, TrialSpec, make_controller
from pam_core.ilc.error_tracking import shapes
from pam_core.ilc.safety import StateLimits
from pam_core.ilc.trial_runner import TrialRunner
from pam_core.ilc.weights_store import WeightStore, file_name
from pam_core.plant.model import PamParameters
from pam_core.reference.trajectories import paper_pair

T, DT, T_DELTA, B_EPS = 1.0, 1e-3, 0.5, 0.15
DT_NS = 1_000_000
START = 5_000_000_000
X1_0 = 0.74
SPEC = TrialSpec(T=T, dt=DT, t_delta=T_DELTA, b_eps=B_EPS)
N = SPEC.samples - 1
REFS = paper_pair()


def ref(k=0):
    return REFS.samples(k, T, DT)


def values(**over):
    """The ILC node's parameter values (its names, the core's defaults)."""
    v = {"controller": "barrier", "rate_hz": 1.0 / DT, "T": T, "t_delta": T_DELTA, "b_eps": B_EPS,
         "u_o": PamParameters.u_o, "delta_u": PamParameters.delta_u, "valve_v_min": ValveLimits.v_min,
         "valve_v_max": ValveLimits.v_max, "valve_rate_limit": ValveLimits.rate_limit,
         "angle_limit": StateLimits.angle, "velocity_limit": StateLimits.velocity, "frozen_sensor_s": 0.25,
         "weights_dir": "", "fresh_start": False, "archive_weights": False, "state_every": 10,
         "signals_block": 100}
    v.update({f"barrier.{s.name}": s.default for s in REGISTRY["barrier"].PARAMS})
    v.update(over)
    return v


class Clock:
    """A clock that the test moves (monotonic s, or perf-counter ns)."""

    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class Collector:
    """The garbage collector's switch, as the side calls it."""

    def __init__(self):
        self.calls = []

    def disable(self):
        self.calls.append("disable")

    def enable(self):
        self.calls.append("enable")

    def collect(self):
        self.calls.append("collect")


class Side:
    """One ControllerSide with its clock, log, collector and the commands it sent; unless
    ``late``, it saw the experiment idle before the first trial (no late join)."""

    def __init__(self, settings=None, late=False, **over):
        self.clock, self.gc, self.logs, self.sent = Clock(), Collector(), [], []
        self.settings = {"sensor_timeout_s": 0.5, "auto_advance": False, "last_trial": -1, **(settings or {})}
        self.perf = Clock(0)
        self.side = ControllerSide(ControllerConfig.from_values(values(**over)), self.settings,
                                   log=lambda level, text: self.logs.append((level, text)), clock=self.clock,
                                   perf=self.perf, bad_kinds=("stamp_backwards", "reference_grid", "record"),
                                   collector=self.gc)
        if not late:
            self.side.trial_status({"k": 0, "phase": "idle"})

    def send(self, stamp, u_l, u_r):
        self.sent.append((stamp, u_l, u_r))

    def start(self, k=0, start_ns=START, x1_0=X1_0, reference=None, **status):
        out = self.side.reference(k, reference if reference is not None else ref(k))
        return out + self.side.trial_status(running(k, start_ns, x1_0, **status))

    def state(self, stamp, x1, x2):
        """The state, arrived 250 us before now (the perf clock one period on)."""
        self.perf.t += DT_NS
        return self.side.state(stamp, x1, x2, self.send, arrived_ns=self.perf.t - 250_000)

    def answers(self, stamp):
        return [(u_l, u_r) for s, u_l, u_r in self.sent if s == stamp]

    def finished(self, outputs):
        done = [o.finished for o in outputs if o.finished is not None]
        return done[0] if len(done) == 1 else done

    def logged(self, text):
        return [t for _, t in self.logs if text in t]


def running(k, start_ns=START, x1_0=X1_0, **extra):
    return {"k": k, "phase": "running", "reason": "", "start_ns": start_ns, "T": T, "dt": DT,
            "reference": "paper", "x1_0": x1_0, **extra}


def path(n, k=0):
    """A joint that tracks trial k's reference from X1_0 on, as (29)-(30) prescribe, with a
    small, never-repeating error: (x1, x2) of samples 0 .. n-1."""
    r = ref(k)
    h1, h2, _ = shapes(SPEC.t, T_DELTA)
    e1_0 = X1_0 - r.x1d[0]
    i = np.arange(SPEC.samples)
    x1 = r.x1d + e1_0 * h1 + 1e-4 * np.sin(0.01 * i)
    x2 = r.x2d + e1_0 * h2 + 1e-2 * np.cos(0.01 * i)
    return x1[:n], x2[:n]


def offline(samples, k=0, controller=None):
    """The commands a TrialRunner gives for ``samples`` [(i, x1, x2)] of trial k (announced x1_0)."""
    ctrl = controller or make_controller("barrier", {}, SPEC)
    runner = TrialRunner(ctrl, ValveStage(PamParameters.u_o, PamParameters.delta_u, ValveLimits(), DT), SPEC,
                         StateLimits(), frozen_limit=round(0.25 / DT))
    runner.prepare(k, ref(k), X1_0)
    return [runner.sample(i, x1, x2) for i, x1, x2 in samples], runner


def run_to_end(s, k=0, start_ns=START):
    """Trial k answered sample by sample to its end (``path``); every output, in order."""
    x1, x2 = path(N + 1, k)
    out = []
    for i in range(N + 1):
        out += s.state(start_ns + i * DT_NS, float(x1[i]), float(x2[i]))
    return out


# -- arming --------------------------------------------------------------------------------------
def test_a_trial_arms_once_both_its_running_status_and_its_reference_are_here_in_either_order():
    s = Side(late=True)
    assert s.side.trial_status(running(0)) == () and s.side.trial is None      # no reference yet
    assert s.state(START, X1_0, 0.0) == () and s.sent == []
    s.side.reference(0, ref(0))
    assert s.side.trial.k == 0 and s.gc.calls == ["disable"]                  # no collector pause in a trial
    s2 = Side(late=True)
    s2.side.reference(0, ref(0))
    assert s2.side.trial is None                                              # no status yet
    s2.side.trial_status({"k": 0, "phase": "idle"})
    assert s2.side.trial is None
    s2.side.trial_status(running(0))
    assert s2.side.trial.k == 0
    s2.side.trial_status(running(0))                                          # the same status again: no re-arm
    assert s2.gc.calls == ["disable"]


def test_a_trial_finished_here_or_already_learned_is_never_armed_again_and_another_k_is_warned():
    s = Side()
    s.start(0)
    s.side.trial_status({"k": 0, "phase": "aborted", "reason": "reset"})
    assert s.side.trial is None and s.side.done == {0} and s.side.next_k == 1
    s.side.trial_status(running(0))                                           # its status again (latched)
    assert s.side.trial is None
    s.start(3)                                                                # a trial the memory does not expect
    assert s.side.trial.k == 3 and s.logged("trial 3 starts; the learned memory expects trial 1")
    s.side.trial_status({"k": 3, "phase": "ended"})
    s.side.reference(2, ref(2))
    s.side.trial_status(running(2))                                           # below next_k = 4: learned already
    assert s.side.trial is None


# -- stamp -> sample index, the state rules --------------------------------------------------------
def test_sample_0_is_the_first_state_at_or_after_the_start_stamp_and_the_index_follows_the_stamp():
    s = Side()
    s.start(0)
    assert s.state(START - DT_NS, X1_0, 0.0) == () and s.sent == []           # before the start: ignored
    first = START + 3 * DT_NS                                                 # the plant's first state came late
    x1, x2 = path(4)
    for n in range(3):
        s.state(first + n * DT_NS, float(x1[n]), float(x2[n]))
    s.state(first + 5 * DT_NS, float(x1[3]), float(x2[3]))                     # samples 3 and 4 never arrived
    expected, runner = offline([(0, x1[0], x2[0]), (1, x1[1], x2[1]), (2, x1[2], x2[2]), (5, x1[3], x2[3])])
    assert [(u_l, u_r) for _, u_l, u_r in s.sent] == expected                  # bit for bit
    assert [st for st, _, _ in s.sent] == [first, first + DT_NS, first + 2 * DT_NS, first + 5 * DT_NS]
    assert s.side.runner.next_i == 6 and s.side.runner.filled == 2 == runner.filled


def test_a_stamp_older_than_the_last_answered_is_refused_counted_and_never_computed():
    s = Side()
    s.start(0)
    s.state(START, X1_0, 0.0)
    s.state(START + DT_NS, X1_0 + 1e-5, 0.01)
    assert s.state(START, 0.9, 5.0) == ()
    assert s.side.refusals.counts["stamp_backwards"] == 1 and s.side.runner.next_i == 2
    assert s.logged("joint state refused [stamp_backwards] (1 so far): stamp 5000000000 ns is older")
    s.state(START + 2 * DT_NS, X1_0 + 3e-5, 0.02)
    expected, _ = offline([(0, X1_0, 0.0), (1, X1_0 + 1e-5, 0.01), (2, X1_0 + 3e-5, 0.02)])
    assert [(u_l, u_r) for _, u_l, u_r in s.sent] == expected                  # the refused state reached nothing


def test_a_state_sent_again_is_answered_with_the_same_command_and_computed_once():
    s = Side()
    s.start(0)
    s.state(START, X1_0, 0.0)
    s.state(START + DT_NS, X1_0 + 1e-5, 0.01)
    s.state(START + DT_NS, X1_0 + 1e-5, 0.01)                                 # the plant re-sent it
    s.state(START + DT_NS, 0.5, 3.0)                                          # a re-send never recomputes
    assert s.answers(START + DT_NS) == [s.answers(START + DT_NS)[0]] * 3
    assert s.side.runner.next_i == 2 and len(s.side.runner.X1) == 2
    assert s.state(START + DT_NS // 3, X1_0, 0.0) == () and len(s.sent) == 4  # an older sample: no answer


def test_a_late_join_is_accepted_at_the_held_start_pose_and_refused_once_the_trial_moved():
    held = Side(late=True)
    held.start(0)                                       # the first status this side sees is a running one
    held.state(START + 40 * DT_NS, X1_0 + 5e-4, 1e-3)   # the plant still holds the pose: the trial is taken over
    assert held.side.trial is not None and len(held.sent) == 1
    moved = Side(late=True)
    moved.start(0)
    out = moved.state(START + 40 * DT_NS, X1_0 + 0.05, 0.4)
    done = moved.finished(out)
    assert moved.sent == [] and done.status == "aborted" and "trial 0 was already under way" in done.reason
    assert moved.side.trial is None and not moved.side.runner.begun
    # a side that saw the trial start (its first status idle) never applies the rule
    seen = Side()
    seen.start(0)
    seen.state(START, X1_0 + 0.05, 0.4)
    assert len(seen.sent) == 1 and seen.side.trial is not None


# -- the status rules, the shared facts, the watchdog ------------------------------------------
def test_a_running_status_of_another_trial_supersedes_the_running_one_once_its_reference_is_here():
    s = Side()
    s.start(0)
    s.state(START, X1_0, 0.0)
    assert s.side.trial_status(running(1, START + 10**9)) == ()
    assert s.side.trial.k == 0                            # a status alone (a stray's) ends nothing
    done = s.finished(s.side.reference(1, ref(1)))
    assert (done.k, done.status, done.reason) == (0, "aborted", "superseded by trial 1")
    assert s.side.trial.k == 1
    s.state(START + 10**9, X1_0, 0.0)
    expected, _ = offline([(0, X1_0, 0.0)], k=1)          # nothing learned from the aborted trial 0
    assert s.answers(START + 10**9) == expected


def test_an_ended_or_aborted_status_of_the_running_trial_ends_it_at_once():
    s = Side()
    s.start(0)
    s.state(START, X1_0, 0.0)
    done = s.finished(s.side.trial_status({"k": 0, "phase": "aborted", "reason": "superseded by a trial reset"}))
    assert done.status == "aborted" and done.reason == "trial reset during the trial: superseded by a trial reset"
    assert s.state(START + DT_NS, X1_0, 0.0) == () and len(s.sent) == 1       # the reset pose is no sample


def test_a_trial_whose_facts_do_not_match_is_refused_as_reference_grid_and_aborted_unlearned():
    s = Side()
    short = ref(0)
    short = type(short)(short.t[:-1], short.x1d[:-1], short.x2d[:-1], short.dx2d[:-1], short.name)
    done = s.finished(s.start(0, reference=short))
    assert done.status == "aborted" and f"{N} samples" in done.reason and s.side.refusals.counts["reference_grid"] == 1
    assert s.logged("reference refused [reference_grid] (1 so far)")
    done = s.finished(s.start(1, dt=2e-3))
    assert done.status == "aborted" and "dt=0.002" in done.reason
    done = s.finished(s.start(2, u_o=3.0))
    assert "u_o=3.0 (plant) vs 2.5 (controller)" in done.reason and s.side.refusals.counts["reference_grid"] == 3
    assert s.gc.calls == ["enable", "collect"] * 3         # never disabled for a trial that never ran
    # nothing learned from any of them: trial 3 answers as a controller that never learned
    s.start(3)
    s.state(START, X1_0, 0.0)
    assert s.answers(START) == offline([(0, X1_0, 0.0)], k=3)[0]


def test_a_superseding_status_whose_trial_does_not_match_ends_both_in_order():
    s = Side()
    s.start(0)
    s.side.reference(1, ref(1))
    out = s.side.trial_status(running(1, dt=2e-3))
    assert [(o.finished.k, o.finished.reason[:10]) for o in out] == [(0, "superseded"), (1, "trial k=1 ")]


def test_the_stale_sensor_watchdog_ends_the_trial_after_the_timeout_read_at_arming():
    s = Side(settings={"sensor_timeout_s": 2.0})
    s.start(0)
    s.state(START, X1_0, 0.0)
    s.clock.t += 1.9
    assert s.side.watchdog() == ()
    s.state(START + DT_NS, X1_0, 0.01)                   # a state resets it
    s.clock.t += 1.9
    assert s.side.watchdog() == ()
    s.clock.t += 0.2
    done = s.finished(s.side.watchdog())
    assert done.status == "aborted" and done.reason == "stale sensor: no joint state for 2.0 s"


def test_the_plants_hold_before_sample_0_keeps_the_sensor_watchdog_fed_and_computes_nothing():
    s = Side(settings={"sensor_timeout_s": 0.02})
    s.start(0)
    sent = []
    for n in range(50, 0, -1):                         # the hold: stamped before start_ns, 1 ms apart
        s.clock.t += 1e-3
        assert s.side.state(START - n * DT_NS, X1_0, 0.0, lambda *a: sent.append(a)) == ()
        assert s.side.watchdog() == ()                 # 50 ms past arming, a 20 ms timeout: not stale
    assert sent == [] and not s.side.runner.begun       # no sample computed, no command
    s.state(START, X1_0, 0.0)
    assert s.answers(START) == offline([(0, X1_0, 0.0)])[0]      # sample 0 is the state at start_ns


# -- margins, the trial's end ----------------------------------------------------------------------
def test_the_margin_min_is_the_smallest_barrier_margin_over_the_blocks_sent_and_the_tail():
    s = Side()
    s.start(0)
    x1, x2 = path(250)
    blocks = []
    for i in range(250):
        for out in s.state(START + i * DT_NS, float(x1[i]), float(x2[i])):
            if out.signals is not None:
                blocks.append(out.signals)
    assert [len(b) for b in blocks] == [100, 100]          # the last 50 samples not sent yet
    col = s.side.field_names.index("margin")
    margins = np.asarray(s.side.ctrl.recorded()["margin"][:250])
    assert np.array_equal(np.concatenate(blocks)[:, col], margins[:200])
    assert s.side.margin_min() == float(margins.min())
    values, _, _ = s.side.diagnostics(1, {})
    assert values["margin_min"] == float(margins.min()) and values["sample"] == 249
    assert values["margin"] == s.side.ctrl.last()["margin"]
    s.side.trial_status({"k": 0, "phase": "aborted", "reason": "x"})
    last = s.side.last_summary
    assert s.side.margin_min() == pytest.approx(B_EPS - last["J"])  # the last trial's, between trials


def test_a_trial_to_its_end_gives_the_runners_summary_entry_with_loop_figures_counters_and_the_next_request():
    s = Side(settings={"auto_advance": True, "last_trial": 1})
    s.start(0)
    out = run_to_end(s)
    done = s.finished(out)
    x1, x2 = path(N + 1)
    _, runner = offline([(i, float(x1[i]), float(x2[i])) for i in range(N + 1)])
    expected = runner.finish().entry
    assert done.status == "ok" and done.request_next and done.J == expected["J"]
    assert s.side.end_line(done) == ("info", f"trial 0 ok; J = {done.J:.6f} rad")
    assert {k: done.entry[k] for k in expected} == expected                  # the TrialRunner's entry, bit for bit
    assert done.entry["filled_samples"] == 0 and done.entry["ilc_states"] == N + 1
    assert done.entry["ilc_longest_gap"] == 0 and "ilc_states_missed" not in done.entry
    assert done.entry["ilc_compute_max_ms"] == pytest.approx(0.25)           # arrival -> sent, on the perf clock
    assert done.entry["ilc_state_period_max_ms"] == pytest.approx(1.0)
    assert len(done.columns["x1"]) == N + 1 and "weights" not in done.entry
    assert sum(len(o.signals) for o in out if o.signals is not None) + len(done.signals) == N + 1
    assert s.gc.calls == ["disable", "enable", "collect"]
    values, counters, problems = s.side.diagnostics(1, {"rate_hz": 1.0})
    assert (values["trials_ok"], values["last_trial"], values["last_status"]) == (1, 0, "ok")
    assert values["phase"] == "running"                   # the latched status's phase, between trials
    saturated = done.entry["saturated"]
    assert counters == {"samples": N + 1, "saturated": saturated, "filled_samples": 0}
    assert problems == [] and values["rate_hz"] == 1.0 and values["next_k"] == 1
    # trial 1 is the last_trial: its end asks for no further trial; a gap is counted
    s.start(1)
    s.state(START, X1_0, 0.0)
    s.state(START + 4 * DT_NS, X1_0, 0.01)
    done = s.finished(s.side.trial_status({"k": 1, "phase": "aborted", "reason": "reset"}))
    assert not done.request_next and done.entry["filled_samples"] == 3 and done.entry["ilc_longest_gap"] == 3
    values, counters, problems = s.side.diagnostics(0, {})
    assert counters == {"samples": N + 1 + 5, "saturated": saturated + done.entry["saturated"], "filled_samples": 3}
    assert values["trials_aborted"] == 1 and values["filled_samples_trial"] == 3
    assert values["joint_state_publishers"] == 0
    assert problems == ["trial 1 aborted: trial reset during the trial: reset"]


def test_shutdown_drops_the_running_trial_unlearned_and_arms_nothing_after():
    s = Side()
    s.start(0)
    s.state(START, X1_0, 0.0)
    s.state(START + DT_NS, X1_0, 0.01)
    assert s.side.shutdown() == (0, START + DT_NS, 2)
    assert s.side.trial is None and s.side.trial_counts == {}
    assert s.start(1) == () and s.side.trial is None and s.side.shutdown() is None


# -- the weights store ----------------------------------------------------------------------------
def learn(weights_dir, trials, close=True, **over):
    """A side on ``weights_dir`` that runs ``trials`` trials to their end; with ``close`` it then
    releases the directory, as a node that stopped (another side may own it)."""
    s = Side(weights_dir=str(weights_dir), **over)
    for k in trials:
        s.start(k)
        done = s.finished(run_to_end(s, k))
        assert done.status == "ok" and done.entry["weights"].endswith(f"trial_{k:06d}.weights.npz")
    if close:
        s.side.close()
    return s


def test_a_side_resumes_from_the_newest_weights_and_its_next_trial_equals_one_that_never_stopped(tmp_path):
    weights = tmp_path / "weights"
    first = learn(weights, (0, 1))
    assert first.side.describe_start().endswith("fresh start")
    again = Side(weights_dir=str(weights))
    assert again.side.next_k == 2 and again.side.resumed_from.endswith("trial_000001.weights.npz")
    assert "resumed from" in again.side.describe_start() and "(next trial 2)" in again.side.describe_start()
    for s in (first, again):
        s.start(2)
        s.state(START, X1_0, 0.0)
        s.state(START + DT_NS, X1_0 + 1e-5, 0.01)
    assert again.sent == first.sent[-2:]                    # the same memory: the same commands


def test_a_fresh_start_on_weights_is_refused_unless_archived_and_the_archive_moves_them(tmp_path):
    weights = tmp_path / "weights"
    learn(weights, (0,))
    with pytest.raises(ValueError, match="fresh_start with archive_weights:=true moves them aside"):
        Side(weights_dir=str(weights), fresh_start=True)
    assert os.listdir(weights) == ["trial_000000.weights.npz"]
    s = Side(weights_dir=str(weights), fresh_start=True, archive_weights=True)
    assert s.side.next_k == 0 and s.side.describe_start().endswith("fresh start (explicit)")
    assert os.listdir(s.side.archived_to) == ["trial_000000.weights.npz"]
    assert [n for n in os.listdir(weights) if n.endswith(".npz")] == []
    assert s.logged(f"fresh start: the earlier weights moved to {s.side.archived_to}")


def test_a_second_side_on_the_weights_of_a_running_one_is_refused_naming_the_holder_and_moves_nothing(tmp_path):
    weights = tmp_path / "weights"
    first = learn(weights, (0,), close=False)
    holder = f"in use by pid {os.getpid()} \\(.*\\) on host {re.escape(socket.gethostname())} since "
    with pytest.raises(ValueError, match=f"^weights_dir={re.escape(repr(str(weights)))}: .*{holder}") as refused:
        Side(weights_dir=str(weights), fresh_start=True, archive_weights=True)
    assert "archive_weights:=true moves them aside" not in str(refused.value)
    assert os.listdir(weights) == ["trial_000000.weights.npz"]     # refused before anything was archived
    first.side.shutdown()                                         # the node's stop releases the directory
    again = Side(weights_dir=str(weights))
    assert again.side.next_k == 1 and again.side.store.owned


def test_weights_of_another_controller_stop_the_start_naming_the_difference(tmp_path):
    weights = tmp_path / "weights"
    learn(weights, (0,), **{"barrier.c": 4.0})
    with pytest.raises(ValueError, match="learned with other parameters.*c: file 4.0, now 5.0"):
        Side(weights_dir=str(weights))


def test_a_save_into_a_directory_gone_under_the_side_is_not_stored_and_the_summary_goes_out_without_weights(
        tmp_path):
    weights = tmp_path / "weights"
    s = Side(weights_dir=str(weights))
    shutil.rmtree(weights)                                # the directory is gone under the running side
    s.start(0)
    done = s.finished(run_to_end(s))
    final = os.path.join(str(weights), file_name(0))
    assert done.status == "not_stored" and "weights" not in done.entry
    assert done.reason == f"weights not stored: cannot write {final}: No such file or directory"
    assert (done.entry["status"], done.entry["reason"]) == (done.status, done.reason)
    assert s.side.next_k == 0                             # nothing stored: a restart starts at trial 0
    level, line = s.side.end_line(done)
    assert level == "error" and line.startswith(f"trial 0 not_stored: {done.reason}; J = ")
    assert line.endswith("the learning is back to no stored weights (a fresh memory), and a restart resumes at trial 0")


def learned_then_not_stored(weights):
    """A side (auto_advance) that stored trial 0 and whose store of trial 1 fails with ENOSPC."""
    s = Side(settings={"auto_advance": True}, weights_dir=str(weights))
    s.start(0)
    assert s.finished(run_to_end(s, 0)).request_next
    with durable.inject("*/weights/trial_000001.weights.npz") as fault:
        s.start(1)
        done = s.finished(run_to_end(s, 1))
    assert fault.seen == 1
    return s, done


def test_a_trial_whose_weights_cannot_be_written_is_not_stored_asks_for_no_next_trial_and_diagnostics_show_it(
        tmp_path):
    weights = tmp_path / "weights"
    s, done = learned_then_not_stored(weights)
    final = os.path.join(str(weights), file_name(1))
    reason = f"weights not stored: cannot write {final}: No space left on device"
    assert (done.status, done.reason, done.request_next) == ("not_stored", reason, False)
    assert "weights" not in done.entry and done.entry["status"] == "not_stored" and done.entry["reason"] == reason
    assert done.entry["constraint_ok"] and len(done.columns["x1"]) == N + 1     # the trial itself ran whole
    assert sorted(os.listdir(weights)) == [file_name(0)]                       # no temporary file, nothing half
    values, _, problems = s.side.diagnostics(1, {})
    assert (values["last_status"], values["trials_ok"], values["trials_not_stored"]) == ("not_stored", 1, 1)
    assert values["next_k"] == 1 and problems == [f"trial 1 not_stored: {reason}"]
    assert s.side.end_line(done) == ("error", f"trial 1 not_stored: {reason}; J = {done.J:.6f} rad; no next trial "
                                     f"requested: the learning is back to trial 0's stored weights, and a restart "
                                     f"resumes at trial 1")
    assert s.logs == []                                   # the node logs that one line (end_line), nothing else


def test_after_a_trial_not_stored_the_side_teaches_on_from_the_stored_memory_as_a_restart_does(tmp_path):
    weights = tmp_path / "weights"
    s, _ = learned_then_not_stored(weights)
    stored0 = make_controller("barrier", {}, SPEC)
    stored0.load_memory(WeightStore(str(weights), writable=False).load(file_name(0)).memory, 0)
    samples = [(0, X1_0, 0.0), (1, X1_0 + 1e-5, 0.01)]
    want, _ = offline(samples, k=2, controller=stored0)
    s.start(2)                                           # asked for by hand: the memory of trial 0, not of 1
    for i, x1, x2 in samples:
        s.state(START + i * DT_NS, x1, x2)
    assert [(u_l, u_r) for _, u_l, u_r in s.sent[-2:]] == want          # (trials 0 and 1 had these stamps too)
    assert want != offline(samples, k=2)[0]                                 # and a fresh memory would differ
    s.side.shutdown()
    again = Side(weights_dir=str(weights))                # the restart: from the last stored trial, trial 1 again
    assert again.side.next_k == 1 and again.side.resumed_from.endswith(file_name(0))


# -- refusals -----------------------------------------------------------------------------------
def test_a_trial_status_that_is_no_record_is_counted_as_record():
    from pam_contract import contract, records

    s = Side(late=True)
    for field, value in (("phase", 4), ("phase", 255), ("reference", "x" * (records.TEXT_MAX + 1))):
        msg = records.status_msg(running(0))
        setattr(msg, field, value)
        with pytest.raises(contract.BadMessage) as bad:
            records.status_from(msg)                        # the node's decoding
        s.side.refuse("trial status", bad.value.kind, str(bad.value))
    s.side.trial_status({"k": 0})                           # JSON, but not a status: the side's own rule
    s.side.trial_status({"k": 0, "phase": "running"})       # running without start_ns, T, dt
    assert s.side.refusals.counts["record"] == 5 and s.side.status is None
    assert s.logged("trial status refused [record] (1 so far)")
    assert len(s.logged("refused [record]")) == 1           # once a second per kind
    s.clock.t += 1.0
    s.side.trial_status({"phase": "idle"})
    assert s.logged("trial status refused [record] (6 so far): trial status lacks ['k']")


# -- the config --------------------------------------------------------------------------------
@pytest.mark.parametrize("over, message", [
    ({"valve_v_min": 30.0}, "valve_v_min=30.0 must be below valve_v_max=25.0"),
    ({"u_o": 26.0, "valve_v_max": 25.0}, "u_o=26.0 outside the valve range"),
    ({"t_delta": 1.5}, "t_delta must lie in (0, T)"),
    ({"T": 1e5, "rate_hz": 20000.0}, "over the budget"),
])
def test_the_config_refuses_values_that_do_not_hold_together(over, message):
    with pytest.raises(ValueError) as exc:
        ControllerConfig.from_values(values(**over))
    assert message in str(exc.value)

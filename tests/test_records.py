"""The typed records of the trial protocol (pam_contract.records, pam_interfaces) without processes:
the records the core produces (status_record, the controller's summary entry with its loop figures,
summary.json's entry with the verdict and the plant's loop figures, TrialLoop's figures) become
messages whose every field holds the record's value, and come back from them (and from their
serialized bytes) as the same record, key for key and in order: the file entry and the message are
one definition.  What a typed message can still carry that no record holds is refused by kind."""
from __future__ import annotations

import math

import pytest
from rclpy.serialization import deserialize_message, serialize_message

from pam_bringup.experiment import e1_at_missed_run
from pam_contract import contract, records
from pam_core import strict_json
from pam_core.actuation import ValveLimits, ValveStage
from pam_core.ilc.controller_loop import ControllerLoopFigures
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.safety import StateLimits
from pam_core.ilc.trial import make_trace
from pam_core.ilc.trial_runner import TrialRunner
from pam_core.loop_stats import TrialLoop, miss_burst
from pam_core.plant.model import PamParameters
from pam_core.reference.trajectories import paper_pair
from pam_core.trial_lifecycle import PHASES, new_trial_id, status_record, trial_verdict
from pam_interfaces.msg import ControllerLoop, PlantLoop, TrialStatus, TrialSummary, Verdict

DT, DT_NS, X1_0 = 1e-3, 1_000_000, 0.74
SPEC = TrialSpec(T=0.2, dt=DT, t_delta=0.1, b_eps=0.15)
FACTS = {"u_o": 4.5, "valve_v_min": 0.0, "valve_v_max": 10.0}


def ilc_entry(k=3, x1_0=X1_0, weights="/tmp/w/trial_000003.npz", samples=SPEC.samples):
    """The controller's summary entry of one trial (ControllerSide's: the TrialRunner's entry, its
    loop figures, the weights file), the joint tracking the reference with a small error over its
    first ``samples`` (all: it ran to its end; fewer: aborted); and the trial's trace."""
    ref = paper_pair().samples(k, SPEC.T, DT)
    runner = TrialRunner(make_controller("barrier", {}, SPEC),
                         ValveStage(PamParameters.u_o, PamParameters.delta_u, ValveLimits(), DT), SPEC, StateLimits())
    runner.prepare(k, ref, x1_0)
    figures = ControllerLoopFigures(DT)
    for i in range(samples):
        runner.sample(i, float(ref.x1d[i]) + 1e-3 * math.sin(i), float(ref.x2d[i]))
        figures.record(i * DT_NS + 40_000, i * DT_NS + 40_000 + 90_000 + 1000 * (i % 7), i)
    rec = runner.finish() if samples == SPEC.samples else runner.finish("aborted", "stale sensor")
    entry = {**rec.entry, **figures.figures(runner.longest_gap)}
    if weights:
        entry["weights"] = weights
    trace = make_trace(SPEC, ref, rec.entry["x1_0"], *(rec.columns[c] for c in ("x1", "x2", "u", "u_l", "u_r")))
    return entry, trace


def plant_loop(k=3, missed=(40, 41, 42, 77), warn_at=3):
    """The plant's loop figures of trial k (TrialLoop.figures and the plant node's burst warning)."""
    loop = TrialLoop(DT_NS)
    for i in range(SPEC.samples):
        loop.tick(i * DT_NS, i * DT_NS + 2000, 2000)
        loop.device(i * DT_NS, 30_000)
        loop.answer(i * DT_NS, i * DT_NS + (3 if i in missed else 1) * DT_NS // 2, 20_000)
    loop.overrun(1)
    record = loop.figures(k, 0, SPEC.samples - 1, complete=True)
    warning = miss_burst(record, warn_at)
    if warning is not None:
        record["warning"] = warning
    return record


def file_entry(entry, trace, end, loop, realtime=True):
    """summary.json's entry as pam_experiment writes it: the controller's summary with the one
    verdict over it, without the weights file, and in realtime the plant's loop figures."""
    out = dict(entry)
    out.update(trial_verdict(out, end))
    out.pop("weights", None)
    if realtime:
        out["loop"] = records.summary_loop(loop, e1_at_missed_run(trace, loop)) if loop else None
    return out


def file_form(record) -> str:
    return strict_json.dumps(record)


def through_the_wire(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def same(a, b) -> bool:
    return (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)) or a == b


def check_fields(msg, record, fields):
    """Every field of ``fields`` in ``msg`` holds the record's value in its kind's form."""
    for key, name, kind in fields:
        value, held = record.get(key), getattr(msg, name)
        want = {"figure": lambda v: math.nan if v is None else float(v), "fact": lambda v: math.nan if v is None else v,
                "index": lambda v: -1 if v is None else v, "word": lambda v: v or "", "note": lambda v: v or "",
                "phase": PHASES.index}.get(kind, lambda v: v)(value)
        assert same(held, want), (key, name, held, want)


def table_keys(*tables):
    return [key for table in tables for key, _, _ in table]


# -- the trial summary ---------------------------------------------------------------------------
def test_the_controllers_summary_entry_travels_as_a_trial_summary_field_for_field_and_comes_back_the_same():
    entry, _ = ilc_entry()
    assert list(entry) == table_keys(records.TRIAL_FIELDS, records.CONTROLLER_LOOP_FIELDS, records.WEIGHTS_FIELD)
    msg = through_the_wire(records.summary_msg(entry))
    check_fields(msg, entry, records.TRIAL_FIELDS + records.WEIGHTS_FIELD)
    check_fields(msg.controller_loop[0], entry, records.CONTROLLER_LOOP_FIELDS)
    assert msg.verdict == [] and msg.plant_loop == [] and not msg.plant_loop_due
    back = records.summary_from(msg)
    assert list(back) == list(entry) and file_form(back) == file_form(entry)
    assert back["J"] == entry["J"] and back["ilc_compute_max_ms"] == entry["ilc_compute_max_ms"]


def test_summary_json_s_realtime_entry_has_no_field_the_message_lacks_and_comes_back_the_same():
    entry, trace = ilc_entry()
    loop = plant_loop()
    end = status_record(3, "ended", trial_id=new_trial_id())
    written = file_entry(records.summary_from(records.summary_msg(entry)), trace, end, loop)   # as the driver heard it
    assert written["loop"]["warning"] and written["loop"]["missed_run_start"] == 40
    assert written["loop"]["e1_at_missed_run"] is not None
    covered = table_keys(records.TRIAL_FIELDS, records.CONTROLLER_LOOP_FIELDS, records.VERDICT_FIELDS) + ["loop"]
    assert list(written) == covered                   # every key of the file entry is one of the message's
    assert set(written["loop"]) == set(records.SUMMARY_LOOP_KEYS) | {"e1_at_missed_run"}
    msg = through_the_wire(records.summary_msg(written))
    check_fields(msg, written, records.TRIAL_FIELDS)
    check_fields(msg.verdict[0], written, records.VERDICT_FIELDS)
    plant = {key: written["loop"][key] for key in records.SUMMARY_LOOP_KEYS}
    check_fields(msg.plant_loop[0], plant, [f for f in records.PLANT_LOOP_FIELDS if f[0] in plant])
    assert msg.plant_loop_due and msg.plant_loop[0].k == 3
    assert msg.e1_at_missed_run == written["loop"]["e1_at_missed_run"]
    assert math.isnan(msg.plant_loop[0].tick_lateness_p99_ms)      # not in the file's loop: not known there
    assert file_form(records.summary_from(msg)) == file_form(written)


@pytest.mark.parametrize("case", ["lockstep", "realtime, loop not heard", "no summary, end not heard",
                                  "aborted at once"])
def test_every_shape_of_a_file_entry_comes_back_from_its_message_as_summary_json_holds_it(case):
    entry, trace = ilc_entry(x1_0=None, weights="", samples=0 if case == "aborted at once" else SPEC.samples)
    end = None if case == "no summary, end not heard" else status_record(3, "aborted", "stale sensor")
    written = file_entry(entry, trace, end, None, realtime=case != "lockstep")
    if case == "no summary, end not heard":
        written.update(trial_verdict(None, None))
    if case == "aborted at once":
        assert math.isnan(written["x1_0"])
    back = records.summary_from(through_the_wire(records.summary_msg(written)))
    assert list(back) == list(written) and file_form(back) == file_form(written)
    assert ("loop" in back) == (case != "lockstep") and back.get("loop", None) is None


def test_a_not_finite_figure_comes_back_none_as_the_json_form_gave_it():
    entry, _ = ilc_entry()
    entry.update(J=math.nan, max_u=math.inf, ilc_compute_p99_ms=-math.inf)
    back = records.summary_from(records.summary_msg(entry))
    assert back["J"] is None and back["max_u"] is None and back["ilc_compute_p99_ms"] is None
    assert file_form(back) == file_form(entry)


# -- the trial status -------------------------------------------------------------------------------
@pytest.mark.parametrize("phase", PHASES)
def test_a_status_record_travels_as_a_trial_status_and_comes_back_the_same(phase):
    trial_id = new_trial_id()
    for x1_0, facts in ((None, None), (0.731, FACTS), (0.5, {"u_o": 4.0})):
        record = status_record(7, phase, "why" if phase == "aborted" else "", 5_000_000_000, 7.0, DT, "paper",
                               x1_0, facts, trial_id)
        msg = through_the_wire(records.status_msg(record))
        check_fields(msg, record, records.STATUS_FIELDS)
        assert msg.phase == getattr(TrialStatus, phase.upper())
        back = records.status_from(msg)
        assert back == record and list(back) == list(record)      # a fact only where stated, None for x1_0


def test_the_status_table_holds_every_key_status_record_gives():
    record = status_record(0, "running", facts=FACTS, x1_0=0.1)
    assert list(record) == table_keys(records.STATUS_FIELDS)


def test_a_status_whose_phase_is_none_of_the_phases_or_whose_times_are_not_finite_is_refused_by_kind():
    good = records.status_msg(status_record(1, "running", "", 10, 7.0, DT, "paper", None, FACTS, new_trial_id()))
    for field, value, kind in (("phase", len(PHASES), "record"), ("phase", 255, "record"),
                               ("duration", math.nan, "non_finite"), ("dt", math.inf, "non_finite"),
                               ("reason", "x" * (records.TEXT_MAX + 1), "record"),
                               ("trial_id", "0" * (records.TEXT_MAX + 1), "record")):
        msg = records.status_msg(records.status_from(good))
        setattr(msg, field, value)
        with pytest.raises(contract.BadMessage) as bad:
            records.status_from(through_the_wire(msg))
        assert bad.value.kind == kind and bad.value.kind in contract.BAD_KINDS, (field, value)
    assert records.status_from(good)["phase"] == "running"


def test_an_oversize_text_is_cut_by_the_builder_so_that_the_stacks_own_readers_take_it():
    entry, _ = ilc_entry()
    entry["reason"] = "r" * (3 * records.TEXT_MAX)
    back = records.summary_from(records.summary_msg(entry))
    assert len(back["reason"]) == records.TEXT_MAX and back["reason"].endswith("[cut]")
    msg = records.summary_msg(entry)
    msg.reason = "r" * (records.TEXT_MAX + 1)
    with pytest.raises(contract.BadMessage) as bad:
        records.summary_from(msg)
    assert bad.value.kind == "record" and "more than 4096" in str(bad.value)


# -- the plant's loop figures ------------------------------------------------------------------------
def test_the_plants_loop_figures_travel_as_a_plant_loop_field_for_field_and_come_back_the_same():
    for record in (plant_loop(), plant_loop(missed=(), warn_at=3), plant_loop(missed=(5,), warn_at=0)):
        assert set(record) <= set(table_keys(records.PLANT_LOOP_FIELDS))
        msg = through_the_wire(records.plant_loop_msg(record))
        assert isinstance(msg, PlantLoop)
        check_fields(msg, record, records.PLANT_LOOP_FIELDS)
        back = records.plant_loop_from(msg)
        assert file_form(back) == file_form(record) and list(back) == list(record)
    assert records.plant_loop_from(records.plant_loop_msg(plant_loop(missed=())))["missed_run_start"] is None


def test_every_field_of_the_three_messages_is_in_one_table():
    """A field added to a .msg without a table row (or a row without its field) fails here."""
    def names(cls):
        return set(cls.get_fields_and_field_types())
    summary_rows = {name for _, name, _ in records.TRIAL_FIELDS + records.WEIGHTS_FIELD + (records.E1_AT_MISSED_RUN,)}
    assert names(TrialSummary) == summary_rows | {"controller_loop", "verdict", "plant_loop_due", "plant_loop"}
    assert names(TrialStatus) == {name for _, name, _ in records.STATUS_FIELDS}
    assert names(PlantLoop) == {name for _, name, _ in records.PLANT_LOOP_FIELDS}
    assert names(ControllerLoop) == {name for _, name, _ in records.CONTROLLER_LOOP_FIELDS}
    assert names(Verdict) == {name for _, name, _ in records.VERDICT_FIELDS}
    assert contract.TYPES[contract.TRIAL_STATUS] is TrialStatus and contract.TYPES[contract.PLANT_LOOP] is PlantLoop
    assert contract.TYPES[contract.TRIAL_SUMMARY] is TrialSummary

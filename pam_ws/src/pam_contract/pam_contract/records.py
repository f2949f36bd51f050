"""The trial protocol's records both ways: the dicts the core builds and the files hold
(pam_core.trial_lifecycle.status_record, the controller's summary entry and summary.json's trial
entry, pam_core.loop_stats.TrialLoop.figures) and the typed messages of pam_interfaces that carry
them on the topics (pam/trial/status, pam/trial/summary, pam/plant/loop; docs/interfaces.md).

Each message has one table of its fields: the record's key, the message's field and the kind of
value, which says how it travels both ways.  The builders (``*_msg``) and the readers (``*_from``)
read the same table, so a file entry and its message cannot drift apart.  A reader gives the record
the JSON form of the topic gave before: a figure the message carries as NaN (no sample, not known)
comes back None, as a strict-JSON ``null`` did, and summary.json writes it as ``null``.

A message is refused as a whole (BadMessage, one of contract.BAD_KINDS) when a typed message still
carries what no record holds: a phase outside TrialStatus's constants or a text longer than TEXT_MAX
("record"), a trial length or period that is not finite ("non_finite").
"""
from __future__ import annotations

import math

from pam_interfaces.msg import ControllerLoop, PlantLoop, TrialStatus, TrialSummary, Verdict

from pam_contract.contract import BadMessage
from pam_core.loop_stats import SUMMARY_LOOP_KEYS      # summary.json's loop keys: one list, in the core
from pam_core.trial_lifecycle import PHASES

TEXT_MAX = 4096          # characters of any text field a reader takes (a reason, a name, a path)
_CUT = " [cut]"
NAN = float("nan")

# The kinds of value (what the record holds <-> what the message holds):
#   int      an integer <-> int64
#   flag     a bool <-> bool
#   text     a str <-> string (at most TEXT_MAX characters)
#   finite   a finite float <-> float64 (a reader refuses a non-finite one: non_finite)
#   figure   a float, None where not known or not finite <-> float64, NaN there
#   index    an int, None where there is none <-> int64, -1 there
#   word     a str, None where that side said nothing <-> string, "" there
#   fact     a float, the key absent where not stated <-> float64, NaN there
#   note     a str, the key absent where there is none <-> string, "" there
#   phase    one of PHASES <-> uint8, its index (TrialStatus.IDLE ...)
_FLOATS = ("finite", "figure", "fact")

# pam/trial/status: pam_core.trial_lifecycle.status_record's keys, in its order
STATUS_FIELDS = (("k", "k", "int"), ("phase", "phase", "phase"), ("reason", "reason", "text"),
                 ("start_ns", "start_ns", "int"), ("T", "duration", "finite"), ("dt", "dt", "finite"),
                 ("reference", "reference", "text"), ("x1_0", "x1_0", "figure"), ("trial_id", "trial_id", "text"),
                 ("u_o", "u_o", "fact"), ("valve_v_min", "valve_v_min", "fact"),
                 ("valve_v_max", "valve_v_max", "fact"))
# pam/plant/loop: pam_core.loop_stats.TrialLoop.figures and the plant node's burst warning
PLANT_LOOP_FIELDS = (("k", "k", "int"), ("samples", "samples", "int"), ("on_time", "on_time", "figure"),
                     ("latency_p50_ms", "latency_p50_ms", "figure"), ("latency_p99_ms", "latency_p99_ms", "figure"),
                     ("latency_max_ms", "latency_max_ms", "figure"), ("overruns", "overruns", "int"),
                     ("missed", "missed", "int"), ("missed_run_max", "missed_run_max", "int"),
                     ("missed_run_start", "missed_run_start", "index"),
                     ("period_jitter_p99_ms", "period_jitter_p99_ms", "figure"),
                     ("tick_lateness_p99_ms", "tick_lateness_p99_ms", "figure"),
                     ("device_io_p50_ms", "device_io_p50_ms", "figure"),
                     ("device_io_p99_ms", "device_io_p99_ms", "figure"),
                     ("device_io_max_ms", "device_io_max_ms", "figure"), ("warning", "warning", "note"))
# the trial's own figures of the summary entry (pam_core.ilc.trial_runner's entry, in its order)
TRIAL_FIELDS = (("k", "k", "int"), ("x1_0", "x1_0", "figure"), ("J", "j", "figure"),
                ("max_e1", "max_e1", "figure"), ("rms_e1", "rms_e1", "figure"), ("max_e2", "max_e2", "figure"),
                ("max_u", "max_u", "figure"), ("tv_u", "tv_u", "figure"), ("constraint_ok", "constraint_ok", "flag"),
                ("status", "status", "text"), ("reason", "reason", "text"), ("saturated", "saturated", "int"),
                ("reference", "reference", "text"), ("filled_samples", "filled_samples", "int"))
# the controller's loop figures (pam_core.ilc.controller_loop.ControllerLoopFigures), flat in the entry
CONTROLLER_LOOP_FIELDS = (("ilc_states", "states", "int"), ("ilc_longest_gap", "longest_gap", "int"),
                          ("ilc_state_period_jitter_p99_ms", "period_jitter_p99_ms", "figure"),
                          ("ilc_state_period_max_ms", "period_max_ms", "figure"),
                          ("ilc_compute_p50_ms", "compute_p50_ms", "figure"),
                          ("ilc_compute_p99_ms", "compute_p99_ms", "figure"),
                          ("ilc_compute_max_ms", "compute_max_ms", "figure"))
WEIGHTS_FIELD = (("weights", "weights", "note"),)
# both sides of the verdict (pam_core.trial_lifecycle.trial_verdict), flat in summary.json's entry
VERDICT_FIELDS = (("controller_status", "controller_status", "word"),
                  ("controller_reason", "controller_reason", "text"),
                  ("lifecycle_status", "lifecycle_status", "word"), ("lifecycle_reason", "lifecycle_reason", "text"))
E1_AT_MISSED_RUN = ("e1_at_missed_run", "e1_at_missed_run", "figure")


# -- one value, both ways ----------------------------------------------------------------------------
def _to_field(kind: str, key: str, record: dict):
    """The message's value of the record's ``key`` (a text cut to TEXT_MAX); ValueError for a value
    the core never gives (an integer or a finite float missing, a phase none of PHASES)."""
    value = record.get(key)
    if kind in _FLOATS:
        if value is None:
            if kind == "finite":
                raise ValueError(f"{key} is missing")
            return NAN
        return float(value)
    if kind == "int":
        if value is None or isinstance(value, bool):
            raise ValueError(f"{key}={value!r} is not an integer")
        return int(value)
    if kind == "index":
        return -1 if value is None else int(value)
    if kind == "flag":
        return bool(value)
    if kind == "phase":
        return PHASES.index(value)                   # ValueError for a phase that is none of PHASES
    text = "" if value is None else str(value)      # text, word, note
    return text if len(text) <= TEXT_MAX else text[:TEXT_MAX - len(_CUT)] + _CUT


_ABSENT = object()


def _from_field(kind: str, name: str, value, what: str):
    """The record's value of message field ``name`` (_ABSENT: the key is left out); BadMessage."""
    if kind in _FLOATS:
        value = float(value)
        if math.isfinite(value):
            return value
        if kind == "finite":
            raise BadMessage("non_finite", f"{what} {name}={value} is not finite")
        return None if kind == "figure" else _ABSENT
    if kind in ("int", "flag"):
        return value
    if kind == "index":
        return None if value < 0 else value
    if kind == "phase":
        if value >= len(PHASES):
            raise BadMessage("record", f"{what} phase {value} is none of {len(PHASES)} phases {PHASES}")
        return PHASES[value]
    if len(value) > TEXT_MAX:
        raise BadMessage("record", f"{what} {name} holds {len(value)} characters, more than {TEXT_MAX}")
    if value:
        return value
    return {"word": None, "note": _ABSENT}.get(kind, value)


def _fill(msg, fields, record: dict):
    for key, name, kind in fields:
        setattr(msg, name, _to_field(kind, key, record))
    return msg


def _read(msg, fields, what: str, out: dict) -> dict:
    for key, name, kind in fields:
        value = _from_field(kind, name, getattr(msg, name), what)
        if value is not _ABSENT:
            out[key] = value
    return out


# -- the trial status ----------------------------------------------------------------------------
def status_msg(record: dict) -> TrialStatus:
    """The TrialStatus of a status record (pam_core.trial_lifecycle.status_record)."""
    return _fill(TrialStatus(), STATUS_FIELDS, record)


def status_from(msg: TrialStatus) -> dict:
    """The status record of a TrialStatus (status_record's keys, a fact only where stated); BadMessage."""
    return _read(msg, STATUS_FIELDS, "trial status", {})


# -- the plant's loop figures ---------------------------------------------------------------------
def plant_loop_msg(record: dict) -> PlantLoop:
    """The PlantLoop of the plant's loop figures (TrialLoop.figures, ``warning`` when there is one)."""
    return _fill(PlantLoop(), PLANT_LOOP_FIELDS, record)


def plant_loop_from(msg: PlantLoop) -> dict:
    """The loop figures' record of a PlantLoop (``warning`` only where there is one); BadMessage."""
    return _read(msg, PLANT_LOOP_FIELDS, "plant loop record", {})


def summary_loop(plant: dict, e1_at_missed_run) -> dict:
    """summary.json's "loop" of a trial: SUMMARY_LOOP_KEYS of the plant's loop figures (None where
    absent), then ``e1_at_missed_run`` (rad)."""
    return {**{key: plant.get(key) for key in SUMMARY_LOOP_KEYS}, "e1_at_missed_run": e1_at_missed_run}


# -- the trial summary ----------------------------------------------------------------------------
def summary_msg(entry: dict) -> TrialSummary:
    """The TrialSummary of a summary entry: the controller's (pam/trial/summary: its figures, its
    loop figures, ``weights`` where stored) or summary.json's (with the verdict's sides and, for a
    realtime trial, ``loop``: the plant's figures, None when they were not heard)."""
    msg = _fill(TrialSummary(), TRIAL_FIELDS + WEIGHTS_FIELD, entry)
    if any(key in entry for key, _, _ in CONTROLLER_LOOP_FIELDS):
        msg.controller_loop = [_fill(ControllerLoop(), CONTROLLER_LOOP_FIELDS, entry)]
    if any(key in entry for key, _, _ in VERDICT_FIELDS):
        msg.verdict = [_fill(Verdict(), VERDICT_FIELDS, entry)]
    msg.plant_loop_due = "loop" in entry
    loop = entry.get("loop")
    msg.e1_at_missed_run = NAN
    if loop is not None:
        msg.plant_loop = [plant_loop_msg({**loop, "k": entry["k"]})]
        _fill(msg, (E1_AT_MISSED_RUN,), loop)
    return msg


def summary_from(msg: TrialSummary) -> dict:
    """The summary entry of a TrialSummary, keys in the order the core and summary.json give them
    (the trial's figures, the controller's loop figures, ``weights`` where stored, the verdict's
    sides, ``loop`` where due); BadMessage."""
    what = "trial summary"
    entry = _read(msg, TRIAL_FIELDS, what, {})
    for loop in msg.controller_loop:
        _read(loop, CONTROLLER_LOOP_FIELDS, what, entry)
    _read(msg, WEIGHTS_FIELD, what, entry)
    for verdict in msg.verdict:
        _read(verdict, VERDICT_FIELDS, what, entry)
    if msg.plant_loop_due:
        entry["loop"] = None
        for loop in msg.plant_loop:
            entry["loop"] = _read(msg, (E1_AT_MISSED_RUN,), what, summary_loop(plant_loop_from(loop), None))
    return entry

"""Property-based: thousands of generated inputs to the message codec, the config and
trajectory loaders, the weights loader and the report's input.  Each is accepted or refused with
the module's own error type (BadMessage, ConfigError/TrajectoryError, WeightsError,
ReportError), never another exception, and nothing is written outside its folder."""
from __future__ import annotations

import io
import json
import os
import zipfile

import numpy as np
import yaml
from builtin_interfaces.msg import Duration, Time
from hypothesis import HealthCheck, given, settings, strategies as st
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from pam_contract import contract
from pam_core.ilc.weights_store import WeightsError, WeightStore
from pam_core.reference.trajectories import TrajectoryError, from_spec, load_set
from pam_offline.config import ConfigError, load_config
from pam_report.results import ReportError, load_run

from lanes import examples

# example counts of the whole suite; the fast lane runs a tenth of them (tests/lanes.py)
FAST = settings(max_examples=examples(1500), deadline=None, suppress_health_check=list(HealthCheck))
SLOW = settings(max_examples=examples(300), deadline=None, suppress_health_check=list(HealthCheck))

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
names = st.one_of(st.sampled_from([contract.JOINT_NAME, *contract.VALVE_NAMES, ""]), st.text(max_size=8))
json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), floats, st.text(max_size=10))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                                 st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                           max_leaves=12)


def stamp(draw_ns):
    return Time(sec=draw_ns // 10**9, nanosec=draw_ns % 10**9)


# -- the message codec -------------------------------------------------------------------------
@FAST
@given(st.lists(names, max_size=3), st.lists(floats, max_size=3), st.lists(floats, max_size=3),
       st.lists(floats, max_size=3), st.integers(0, 2**31 * 10**9 - 1))
def test_joint_state_and_valve_command_decoders_accept_or_raise_bad_message(nm, pos, vel, eff, ns):
    msg = JointState(name=nm, position=pos, velocity=vel, effort=eff)
    msg.header.stamp = stamp(ns)
    for decode in (contract.joint_state_from, contract.valve_command_from):
        try:
            out = decode(msg)
        except contract.BadMessage as exc:
            assert exc.kind in contract.BAD_KINDS
        else:
            assert all(np.isfinite(out[1:3]))          # (stamp, two numbers[, the trial id])


def outcome(decode, arg):
    try:
        return decode(arg)
    except contract.BadMessage as exc:
        return exc.kind


@FAST
@given(st.text(max_size=12), st.lists(names, max_size=3), st.lists(floats, max_size=3), st.lists(floats, max_size=3),
       st.lists(floats, max_size=3), st.integers(0, 2**31 * 10**9 - 1))
def test_the_serialized_path_decodes_every_joint_state_as_the_message_path(frame_id, nm, pos, vel, eff, ns):
    # the loop nodes take the bytes (raw subscriptions, pam_contract.cdr): whatever a publisher
    # sends, they accept or refuse it (and by the same kind) exactly as from the message object
    from rclpy.serialization import serialize_message

    msg = JointState(name=nm, position=pos, velocity=vel, effort=eff)
    msg.header.stamp = stamp(ns)
    msg.header.frame_id = frame_id
    data = serialize_message(msg)
    for by_message, by_bytes in ((contract.joint_state_from, contract.joint_state_from_cdr),
                                 (contract.valve_command_from, contract.valve_command_from_cdr)):
        want, got = outcome(by_message, msg), outcome(by_bytes, data)
        assert str(got) == str(want)         # NaN-free tuples compare equal; str() also covers kinds


def general_fields(data):
    """What the general CDR reader makes of bytes, as the fast path reports it (None: it does not read them)."""
    from pam_contract import cdr

    try:
        sec, nanosec, nm, pos, vel, eff = cdr.read_joint_state(data)
    except cdr.NotThisEncoding:
        return None
    return nm, (sec, nanosec, pos, vel, eff)


@FAST
@given(st.sampled_from(["", "base"]), st.lists(st.sampled_from([contract.JOINT_NAME, *contract.VALVE_NAMES]), max_size=3),
       st.tuples(*[st.lists(floats, max_size=3)] * 3), st.integers(0, 2**31 * 10**9 - 1),
       st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255)), max_size=3), st.booleans())
def test_the_fast_layout_reads_only_what_the_general_reader_reads_the_same(frame_id, nm, arrays, ns, flips, by_rclpy):
    # the per-period readers first try the loop nodes' own layouts (one unpack); for any bytes --
    # near-misses of those layouts, flipped bytes, rclpy's own (unzeroed) padding -- the fast path
    # either declines or gives exactly what the general reader gives
    from rclpy.serialization import serialize_message

    from pam_contract import cdr

    msg = JointState(name=nm, position=arrays[0], velocity=arrays[1], effort=arrays[2])
    msg.header.stamp = stamp(ns)
    msg.header.frame_id = frame_id
    if by_rclpy:
        data = bytearray(serialize_message(msg))
    else:
        st_ = msg.header.stamp
        data, _ = cdr.write_joint_state(st_.sec, st_.nanosec, frame_id, nm, *arrays)
    for at, value in flips:
        if at < len(data):
            data[at] = value
    data = bytes(data)
    for layout in (contract._JOINT_STATE_LAYOUT, contract._VALVE_COMMAND_LAYOUT):
        fast = layout.read(data)
        if fast is not None:
            assert str((layout.names, fast)) == str(general_fields(data))


def test_the_loop_nodes_own_messages_take_the_fast_layout():
    from rclpy.serialization import serialize_message

    for period, layout, built in ((contract.PeriodCdr.joint_state(), contract._JOINT_STATE_LAYOUT, contract.joint_state_msg),
                                  (contract.PeriodCdr.valve_command(), contract._VALVE_COMMAND_LAYOUT,
                                   lambda *v: contract.valve_command_msg(*v, "0123456789abcdef"))):
        for data in (period.fill(1_700_000_000_123_456_789, 0.25, -3.5), serialize_message(built(5, 1.0, 2.0))):
            assert layout.read(data) is not None
            assert (layout.names, layout.read(data)) == general_fields(data)
        assert layout.read(data[:-1]) is None and layout.read(b"\x00\x00" + data[2:]) is None


@FAST
@given(st.binary(max_size=120), st.integers(0, 119))
def test_any_bytes_on_a_loop_topic_are_decoded_or_refused_with_a_bad_message_kind(data, cut):
    from rclpy.serialization import serialize_message

    good = serialize_message(contract.joint_state_msg(7, 0.5, -0.5))
    for blob in (data, good[:cut], good[:4] + data):    # garbage, truncated, a valid header on garbage
        for decode in (contract.joint_state_from_cdr, contract.valve_command_from_cdr):
            out = outcome(decode, blob)
            assert out in contract.BAD_KINDS or all(np.isfinite(out[1:3])), out


@FAST
@given(st.one_of(st.text(max_size=40), json_values.map(json.dumps)), st.lists(names, max_size=2),
       st.lists(st.tuples(st.lists(floats, max_size=2), st.lists(floats, max_size=2), st.lists(floats, max_size=2),
                          st.integers(0, 2**31 - 1), st.integers(0, 10**9 - 1)), max_size=5))
def test_reference_decoder_accepts_or_raises_bad_message(frame_id, joints, points):
    msg = JointTrajectory(joint_names=joints)
    msg.header.frame_id = frame_id
    msg.points = [JointTrajectoryPoint(positions=p, velocities=v, accelerations=a,
                                       time_from_start=Duration(sec=s, nanosec=n)) for p, v, a, s, n in points]
    try:
        r = contract.reference_from(msg)
    except contract.BadMessage as exc:
        assert exc.kind in contract.BAD_KINDS
    else:
        assert len(r["t"]) == len(points) and np.isfinite(r["x1d"]).all()


def record_or_kind(decode, arg):
    """A decoded reference as plain lists (comparable, NaN printed alike), or the refusal's kind."""
    out = outcome(decode, arg)
    return out if isinstance(out, str) else {k: v.tolist() if hasattr(v, "tolist") else v for k, v in out.items()}


reference_frames = st.one_of(
    st.builds(lambda k, name, dt: json.dumps({"k": k, "reference": name, "dt": dt}), st.integers(-5, 10**6),
              st.text(max_size=9), st.sampled_from([1e-3, 5e-4, 0.5, 1e6, 2e6, 1e300, 0.0, -1e-3, float("nan")])),
    st.text(max_size=12))
counts = st.integers(0, 2)


@FAST
@given(reference_frames, st.sampled_from([[contract.JOINT_NAME], [], ["other"], [contract.JOINT_NAME, contract.JOINT_NAME]]),
       st.lists(st.tuples(counts, counts, counts, counts, floats, st.booleans(), st.integers(0, 2**31 - 1),
                          st.integers(0, 10**9 - 1)), max_size=6), st.integers(0, 2**31 * 10**9 - 1))
def test_the_serialized_reference_is_decoded_or_refused_exactly_as_the_message(frame_id, joints, points, ns):
    # the ILC takes the reference's bytes (pam_contract.contract.reference_from_cdr: the points read at
    # once when each holds one position, velocity, acceleration and no effort): whatever a publisher
    # sends, the same record or the same refusal as from the message object
    from rclpy.serialization import serialize_message

    msg = JointTrajectory(joint_names=joints)
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp(ns)
    try:
        dt_ns = contract.period_ns(json.loads(frame_id)["dt"])
    except Exception:
        dt_ns = 1_000_000
    pts = []
    for i, (n_p, n_v, n_a, n_e, value, on_grid, sec, nsec) in enumerate(points):
        t = i * dt_ns if on_grid and i * dt_ns < 2**31 * 10**9 else sec * 10**9 + nsec
        pts.append(JointTrajectoryPoint(positions=[value] * n_p, velocities=[value] * n_v,
                                        accelerations=[-value] * n_a, effort=[1.0] * n_e,
                                        time_from_start=Duration(sec=t // 10**9, nanosec=t % 10**9)))
    msg.points = pts
    assert str(record_or_kind(contract.reference_from_cdr, serialize_message(msg))) == str(record_or_kind(contract.reference_from, msg))


@FAST
@given(st.binary(max_size=200), st.integers(0, 400))
def test_any_bytes_on_the_reference_topic_are_decoded_or_refused_with_a_bad_message_kind(data, cut):
    good = bytes(contract.reference_cdr(2, "paper", 0, 1e-3, [0.1, 0.2, 0.3], [0.0, 1.0, 2.0], [1.0, 1.0, 1.0]))
    for blob in (data, good[:cut], good[:cut] + data, good[:4] + data):
        out = outcome(contract.reference_from_cdr, blob)
        assert out in contract.BAD_KINDS or np.isfinite(out["x1d"]).all(), out


@FAST
@given(st.one_of(st.text(max_size=30), json_values.map(json.dumps)))
def test_json_decoder_gives_an_object_or_raises_bad_message(text):
    try:
        assert isinstance(contract.json_from(text), dict)
    except contract.BadMessage:
        pass


@FAST
@given(st.text(max_size=20), st.integers(0, 5), st.text(max_size=12), st.integers(0, 5),
       st.lists(floats, max_size=12))
def test_trace_decoder_accepts_or_raises_bad_message(label0, size0, label1, size1, data):
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=label0, size=size0), MultiArrayDimension(label=label1, size=size1)]
    try:
        k, cols = contract.trace_from(msg)
    except contract.BadMessage:
        return
    assert len(cols) == size0 and all(len(v) == size1 for v in cols.values())


# -- the config and trajectory loaders ---------------------------------------------------------
SECTION_KEYS = {"trial": ["T", "rate_hz", "t_delta", "b_eps"],
                "simulation": ["substeps", "start_pose_rad", "x1_0_spread"],
                "disturbance": ["a_sin", "a_rand", "use_rand", "a_sgn"],
                "valves": ["valve_v_min", "valve_v_max", "valve_rate_limit"], "limits": ["angle_limit", "velocity_limit"], "plant": ["r", "units"], "controller": ["name", "params"]}
values = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), floats,
                   st.sampled_from(["1e-3", "abc", "7", ".inf", "paper", "barrier", "pid", ""]),
                   st.lists(st.integers(0, 3), max_size=3), st.dictionaries(st.sampled_from(["c", "rbf_m", "x"]),
                                                                           st.one_of(floats, st.integers(-5, 2000)),
                                                                           max_size=2))
sections = st.fixed_dictionaries({}, optional={
    name: st.one_of(values, st.dictionaries(st.sampled_from(keys + ["bogus"]), values, max_size=3))
    for name, keys in SECTION_KEYS.items()} | {"trials": values, "seed": values})


@SLOW
@given(sections)
def test_config_loader_accepts_or_raises_config_error(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("cfg")
    path = d / "c.yaml"
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    try:
        cfg = load_config(str(path))
    except (ConfigError, TrajectoryError):
        return
    assert cfg.spec.samples * 8 < 2 << 30 and cfg.trials >= 1


@FAST
@given(st.text(max_size=80))
def test_config_loader_on_arbitrary_text_accepts_or_raises_config_error(tmp_path_factory, text):
    path = tmp_path_factory.getbasetemp() / "arbitrary.yaml"
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    try:
        load_config(str(path))
    except (ConfigError, TrajectoryError):
        pass


term = st.dictionaries(st.sampled_from(["amplitude", "omega", "frequency_hz", "phase", "x"]), values, max_size=3)
item = st.one_of(values, st.fixed_dictionaries({"type": st.sampled_from(["sinusoids", "table", "paper", "x"])}, optional={
    "name": values, "terms": st.one_of(values, st.lists(term, max_size=3)), "offset": values,
    "file": st.sampled_from(["t.csv", "../t.csv", "none.csv", "/dev/null", ""])}))
spec = st.one_of(values, st.fixed_dictionaries({}, optional={"trajectories": st.one_of(values, st.lists(item, max_size=3)),
                                                            "schedule": values, "type": values}))
csv_text = st.lists(st.lists(st.one_of(st.sampled_from(["0", "0.5", "1", "nan", "", "x"]),
                                       st.floats(-10, 10).map(str)), max_size=4), max_size=8).map(
    lambda rows: "\n".join(",".join(r) for r in [["t", "x1d"]] + rows))


@SLOW
@given(spec, csv_text)
def test_trajectory_loader_accepts_or_raises_trajectory_error(tmp_path_factory, s, table):
    d = tmp_path_factory.mktemp("traj")
    (d / "t.csv").write_text(table)
    (d / "spec.yaml").write_text(yaml.safe_dump(s))
    for load in (lambda: from_spec(s, base_dir=str(d)), lambda: load_set(str(d / "spec.yaml"))):
        try:
            ts = load()
        except TrajectoryError:
            continue
        assert ts.trajectories


# -- the weights loader ------------------------------------------------------------------------
def _valid_file(store, k=0):
    return store.save(k, "pid", {"g": 1.0}, {"eta": np.arange(6.0).reshape(2, 3), "n": np.arange(3)})


@SLOW
@given(st.data())
def test_weights_loader_on_mutated_files_accepts_or_raises_weights_error(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("w")
    store = WeightStore(d)
    path = _valid_file(store)
    raw = bytearray(open(path, "rb").read())
    how = data.draw(st.sampled_from(["flip", "truncate", "splice", "entries"]))
    if how == "flip":
        for i in data.draw(st.lists(st.integers(0, 10**6), min_size=1, max_size=8)):   # the file's length
            raw[i % len(raw)] ^= data.draw(st.integers(1, 255))                        # varies (time, run id)
    elif how == "truncate":
        raw = raw[:data.draw(st.integers(0, 10**6)) % len(raw)]
    elif how == "splice":
        at = data.draw(st.integers(0, 10**6)) % (len(raw) + 1)
        raw[at:at] = data.draw(st.binary(max_size=64))
    else:                                                  # a valid zip of generated entries
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for name in data.draw(st.lists(st.sampled_from(["header.npy", "memory.eta.npy", "memory.n.npy",
                                                            "other.npy", "header"]), max_size=4, unique=True)):
                arr = data.draw(st.sampled_from([np.zeros(3), np.arange(6.0).reshape(2, 3), np.array([1], "u1"),
                                                 np.frombuffer(json.dumps(data.draw(json_values)).encode(), "u1")]))
                b = io.BytesIO()
                np.save(b, arr)
                z.writestr(name, b.getvalue())
        raw = bytearray(buf.getvalue())
    with open(path, "wb") as fh:
        fh.write(raw)
    before = sorted(os.listdir(d))
    try:
        rec = WeightStore(d).load_latest("pid", {"g": 1.0}, {"eta": (2, 3), "n": (3,)})
    except WeightsError:
        pass
    else:
        np.testing.assert_array_equal(rec.memory["eta"], np.arange(6.0).reshape(2, 3))
    assert sorted(os.listdir(d)) == before                 # reading never adds, moves or removes a file


@FAST
@given(st.text(max_size=40))
def test_weights_paths_are_confined_to_the_folder(tmp_path_factory, name):
    d = tmp_path_factory.getbasetemp() / "confined"
    store = WeightStore(d)
    try:
        rec = store.load(name)
    except WeightsError:
        return
    assert os.path.dirname(rec.path) == store.directory and rec.path.endswith(".weights.npz")


# -- the report's input ------------------------------------------------------------------------
trial = st.fixed_dictionaries({}, optional={k: values for k in ("k", "status", "J", "max_e1", "rms_e1",
                                                                 "constraint_ok", "reason")})
summaries = st.one_of(json_values, st.fixed_dictionaries({}, optional={
    "controller": st.one_of(values, st.sampled_from(["../../x/pwned", "<b>", "barrier"])),
    "b_eps": values, "t_delta": values, "seed": values,
    "trials": st.one_of(values, st.lists(trial, max_size=4))}))


@FAST
@given(summaries)
def test_report_input_accepts_or_raises_report_error(tmp_path_factory, summary):
    d = tmp_path_factory.getbasetemp() / "report_in"
    d.mkdir(exist_ok=True)
    (d / "summary.json").write_text(json.dumps(summary))
    try:
        run = load_run(str(d))
    except ReportError:
        return
    from pam_report.figures import inside, plan, safe_name
    from pam_report.html_report import render_index

    for job in plan(run, {}, []):
        assert os.path.dirname(inside(str(d / "report"), job.filename)) == os.path.realpath(d / "report")
    assert "/" not in safe_name(run.controller)
    page = render_index(run, {}, [], plan(run, {}, []), str(d))
    assert page.count("<b>") == 1                           # the verdict's own; a controller "<b>" is escaped

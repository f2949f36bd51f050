"""/diagnostics of the three node processes: every node publishes a diagnostic_msgs/DiagnosticArray
with its keys, level OK during normal lockstep trials; a fault injected at the plant
(fault.drop_states in realtime) raises the ILC's level.  Plus the ROS-free loop statistics and
level rules they are built on, checked against numbers worked out by hand."""
from __future__ import annotations

import math
import random
import struct
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray

from pam_bringup.experiment import node_parameters
from pam_contract import contract
from pam_bringup.processes import leftover_nodes
from pam_core.loop_stats import LoopStats
from pam_ros import diagnostics
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config

NODES = ("plant_node", "reference_node", "ilc_node")
LOOP_KEYS = {"loop_rate_hz", "rate_error_pct", "jitter_p99_ms", "overruns", "overruns_total", "period_mean_ms",
             "loop_iterations", "bad_messages_total", "bad_messages_window"}
KEYS = {
    "plant_node": LOOP_KEYS | {"mode", "phase", "k", "command_age_ms", "faults", "resets", "stale_commands_total"},
    # off the per-period path: no loop figures; its sample is read off the clock
    "reference_node": {"phase", "k", "reason", "sample", "N", "plant_reset_pending", "supervised_aborts",
                       "trial_age_s"},
    "ilc_node": LOOP_KEYS | {"phase", "k", "sample", "margin", "margin_min", "saturated_pct", "saturated_window",
                             "state_age_ms", "filled_samples_window", "filled_samples_total", "last_status",
                             "samples_total", "trials_ok"},
}


# -- the ROS-free core ------------------------------------------------------------------------------
def test_loop_stats_rate_jitter_and_overruns_from_hand_made_ticks():
    """999 periods of 1 ms, one of 3 ms: rate = 1000 periods / 1.002 s, one overrun, p99 jitter 0
    (the 3 ms period is the 1000th value: above the 99th percentile)."""
    stats = LoopStats(1e-3, clock=lambda: 0)
    t = 0
    for i in range(1001):
        t += 3_000_000 if i == 500 else 1_000_000
        stats.tick(t)
    w = stats.window(2.0, now_ns=t + 4_000_000)
    assert w.iterations == 1001 and w.iterations_total == 1001
    assert w.rate_hz == pytest.approx(1000 / 1.002)
    assert (w.overruns, w.overruns_total) == (1, 1)
    assert w.jitter_p99_ms == pytest.approx(0.0, abs=1e-9) and w.period_max_ms == pytest.approx(3.0)
    assert w.age_ms == pytest.approx(4.0)
    assert stats.window(2.0, now_ns=t).overruns_total == 1        # a period is counted once in the total
    # the last 0.4995 s: 500 ticks, the 500 periods of 1 ms that end in it, no overrun
    w = stats.window(0.4995, now_ns=t)
    assert (w.iterations, w.overruns) == (500, 0) and w.rate_hz == pytest.approx(1000.0)


def test_loop_stats_pause_between_segments_is_no_period_and_jitter_is_the_p99_of_the_error():
    stats = LoopStats(1e-3, break_after_s=0.05, clock=lambda: 0)
    t, ticks = 0, []
    for seg in range(2):
        for i in range(200):
            t += 1_200_000 if i % 10 == 0 else 1_000_000     # every tenth period 0.2 ms late
            ticks.append(t)
        t += 2_000_000_000                                   # 2 s between trials
    for x in ticks:
        stats.tick(x)
    w = stats.window(10.0, now_ns=ticks[-1])
    assert w.overruns == 0                                   # 1.2 ms < 1.5 dt; the 2 s pause is no overrun
    assert w.jitter_p99_ms == pytest.approx(0.2)
    # 2 x 199 periods, 2 x 19 of them 1.2 ms
    assert w.rate_hz == pytest.approx(398 / (398e-3 + 38 * 0.2e-3))


def test_levels_follow_the_thresholds_above_and_below():
    assert diagnostics.level_of(4.9, 5, 50) == diagnostics.OK and diagnostics.level_of(5, 5, 50) == diagnostics.WARN and diagnostics.level_of(60, 5, 50) == diagnostics.ERROR
    assert diagnostics.level_of(0.05, 0.03, 0.0, below=True) == diagnostics.OK
    assert diagnostics.level_of(0.02, 0.03, 0.0, below=True) == diagnostics.WARN
    assert diagnostics.level_of(-0.01, 0.03, 0.0, below=True) == diagnostics.ERROR
    assert diagnostics.level_of(None, 1, 2) == diagnostics.OK and diagnostics.level_of(math.nan, 1, 2) == diagnostics.OK
    level, why = diagnostics.judge({"a": 7, "b": 0.01, "c": None}, {"a": (5, 50, False), "b": (0.03, 0.0, True),
                                                          "c": (1, 2, False)}, [(diagnostics.WARN, "trial 3 diverged")])
    assert level == diagnostics.WARN
    assert why == "a=7 >= 5 (WARN); b=0.01 <= 0.03 (WARN); trial 3 diverged (WARN)"
    status = diagnostics.status_msg("x: y", "pam_joint", diagnostics.ERROR, "m", {"n": None, "f": 0.25, "b": True})
    assert diagnostics.level_value(status) == diagnostics.ERROR
    assert diagnostics.status_values(status) == {"n": "n/a", "f": "0.25", "b": "true"}


# every kind of value a status carries, and how each is published
EVERY_KIND = {"int": 7, "negative": -3, "zero": 0, "float": 0.25, "small": 1.234567891e-9, "large": 6.02e23,
              "minus_zero": -0.0, "nan": math.nan, "inf": math.inf, "minus_inf": -math.inf, "text": "barrier",
              "empty_text": "", "unicode_text": "Δθ ≤ 0.1°", "θ_max": 1.5, "true": True, "false": False,
              "none": None, "bad_messages.joint_state": 2}


def _fields(array):
    """Everything a reader of a DiagnosticArray sees, field by field."""
    return ((array.header.stamp.sec, array.header.stamp.nanosec, array.header.frame_id),
            [(diagnostics.level_value(s), s.name, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values])
             for s in array.status])


def test_the_status_bytes_are_what_rclpy_reads_as_the_status_message_of_every_kind_of_value():
    """The bytes /diagnostics publishes deserialize to exactly the DiagnosticArray array_msg and
    status_msg build, and are as long as rclpy's own serialization of it (no byte more or less):
    every kind of value, unicode in the message, an empty values list, and statuses one after the
    other so that each begins at every offset past a 4-byte boundary."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message, serialize_message

    cases = [[("plant_node: joint", "pam_joint", diagnostics.WARN, "jitter_p99_ms=0.6 >= 0.5 (WARN); Δ ≥ ∞ 😀",
               EVERY_KIND)],
             [("ilc_node: controller", "pam_joint", diagnostics.OK, "ok", {})],
             [(f"n{'x' * k}: t", "h" * k, k % 4, "m" * (3 * k), {f"k{j}": "v" * (j + k) for j in range(k % 3)})
              for k in range(8)]]
    for stamp_ns in (0, 1_766_300_000_123_456_789):
        for statuses in cases:
            built = diagnostics.array_msg(stamp_ns, [diagnostics.status_msg(*s) for s in statuses])
            data = diagnostics.array_bytes(stamp_ns, [diagnostics.Status.of(*s) for s in statuses])
            read = deserialize_message(data, DiagnosticArray)
            assert _fields(read) == _fields(built)
            assert read == built
            assert len(data) == len(serialize_message(built))
    status = diagnostics.Status.of("x: y", "pam_joint", diagnostics.ERROR, "m", EVERY_KIND)
    assert status.values == diagnostics.status_values(diagnostics.status_msg("x: y", "pam_joint", diagnostics.ERROR,
                                                                             "m", EVERY_KIND))
    assert (status.values["nan"], status.values["inf"], status.values["minus_inf"], status.values["minus_zero"],
            status.values["none"], status.values["true"], status.values["small"]) == \
        ("nan", "inf", "-inf", "-0", "n/a", "true", "1.23457e-09")


def test_status_bytes_refuse_what_rclpy_refuses_and_cut_a_text_at_a_nul_as_rclpy_does():
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message, serialize_message

    nul = ("a\0b: c", "pam_joint", diagnostics.OK, "first\0second", {"k\0ey": "v\0alue", "after": "x"})
    built = diagnostics.array_msg(5, [diagnostics.status_msg(*nul)])
    read = deserialize_message(diagnostics.array_bytes(5, [diagnostics.Status.of(*nul)]), DiagnosticArray)
    assert _fields(read) == _fields(deserialize_message(serialize_message(built), DiagnosticArray))
    assert _fields(read)[1][0][1:3] == ("a", "first") and _fields(read)[1][0][4] == [("k", "v"), ("after", "x")]
    with pytest.raises(UnicodeEncodeError):                 # a lone surrogate: rclpy's serializer refuses it too
        diagnostics.array_bytes(5, [diagnostics.Status.of("x: y", "pam_joint", 0, "\ud800", {})])
    with pytest.raises(UnicodeEncodeError):
        serialize_message(diagnostics.array_msg(5, [diagnostics.status_msg("x: y", "pam_joint", 0, "\ud800", {})]))
    with pytest.raises(struct.error):                       # a level that is no byte
        diagnostics.array_bytes(5, [diagnostics.Status(256, "x: y", "", "pam_joint", {})])
    with pytest.raises(ValueError):
        diagnostics.status_msg("x: y", "pam_joint", 256, "", {})
    with pytest.raises(struct.error):       # a stamp past int32 seconds (which rclpy would wrap round)
        diagnostics.array_bytes(2 ** 31 * 1_000_000_000, [])


def _ticks(rng, n, t):
    """n stamps after t: mostly about 1 ms apart, some late, a few pauses and steps back."""
    out = []
    for _ in range(n):
        r = rng.random()
        t += (rng.randrange(-2_000_000, 0) if r < 0.01 else rng.randrange(60_000_000, 2_000_000_000) if r < 0.03
              else rng.randrange(800_000, 3_500_000))
        out.append(t)
    return out


def test_a_loop_window_read_at_any_cadence_equals_one_read_of_the_same_stamps():
    """window() converts only the stamps since its previous read; what it gives equals what a
    LoopStats holding the same stamps gives at its first read (every stamp converted): reads after
    no tick, a few, more than the capacity holds, with pauses and a clock that steps back."""
    rng = random.Random(11)
    for period_s, break_after_s, capacity in ((1e-3, None, 64), (1e-3, 0.05, 64), (None, 0.05, 2048),
                                              (2e-3, None, 2048)):
        stats = LoopStats(period_s, capacity=capacity, break_after_s=break_after_s, clock=lambda: 0)
        held, t = [], 10 ** 12
        for n in (0, 1, 2, 5, 63, 64, 65, 0, 200, 1000, 3000, 1, 1000, 7):
            new = _ticks(rng, n, t)
            for x in new:
                stats.tick(x)
            held = (held + new)[-capacity:]
            t = held[-1] if held else t
            once = LoopStats(period_s, capacity=capacity, break_after_s=break_after_s, clock=lambda: 0)
            for x in held:
                once.tick(x)
            for window_s, late_ns in ((1.0, 0), (0.3, 2_000_000), (5.0, 700_000_000)):
                a = stats.window(window_s, now_ns=t + late_ns).as_dict()
                b = once.window(window_s, now_ns=t + late_ns).as_dict()
                for key in ("overruns_total", "iterations_total"):    # these count since the start
                    del a[key], b[key]
                same = all(x == y or (x != x and y != y) for x, y in zip(a.values(), b.values()))   # nan: nan
                assert a.keys() == b.keys() and same, (period_s, break_after_s, capacity, n, window_s, a, b)
    # and the total counts every overrun once whatever the cadence (fewer ticks than the capacity between reads)
    stats, t, overruns = LoopStats(1e-3, capacity=2048, break_after_s=0.05, clock=lambda: 0), 0, 0
    for n in (3, 0, 700, 1, 2000, 50):
        for _ in range(n):
            step = rng.choice([1_000_000, 1_000_000, 1_600_000, 2_500_000, 100_000_000])
            overruns += 1_500_000 < step <= 50_000_000 and t > 0
            t += step
            stats.tick(t)
        assert stats.window(1.0, now_ns=t).overruns_total == overruns


@pytest.mark.ros
def test_a_node_publishes_its_status_as_bytes_every_reader_takes_for_the_status_last_holds():
    """NodeDiagnostics.publish in a node of its own: a DiagnosticArray subscriber of the same
    domain gets the status ``last`` gives, judged and counted, stamped by the node's clock."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    ctx = Context()
    rclpy.init(context=ctx)                        # the module's own domain (conftest)
    try:
        node = rclpy.create_node("diagnostics_bytes_test", context=ctx)
        reader = rclpy.create_node("diagnostics_bytes_reader", context=ctx)
        heard = []
        reader.create_subscription(DiagnosticArray, diagnostics.DIAGNOSTICS, heard.append, diagnostics.DIAGNOSTICS_QOS)
        report = diagnostics.Report(dict(EVERY_KIND), {"bad_messages": 3}, [(diagnostics.WARN, "its own check")])
        diag = diagnostics.NodeDiagnostics(node, "probe", lambda: report,
                                           (diagnostics.Threshold("int", 5, 50, "a count"),), period_s=60.0)
        executor = SingleThreadedExecutor(context=ctx)
        for n in (node, reader):
            executor.add_node(n)

        def spin_until(done, timeout=10.0):
            end = time.monotonic() + timeout
            while not done() and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            return done()
        assert diag.last is None
        assert spin_until(lambda: diag.pub.get_subscription_count() >= 1)
        for n in (1, 2):
            before = node.get_clock().now().nanoseconds
            diag.publish()
            assert spin_until(lambda: len(heard) == n)
            msg = heard[-1]
            assert msg.status == [diag.last] and diag.published == n
            assert before <= contract.from_time(msg.header.stamp) <= node.get_clock().now().nanoseconds
        first, second = (diagnostics.status_values(m.status[0]) for m in heard)
        status = heard[-1].status[0]
        assert (status.name, status.hardware_id, diagnostics.level_value(status)) == \
            ("diagnostics_bytes_test: probe", "pam_joint", diagnostics.WARN)
        assert status.message == "int=7 >= 5 (WARN); its own check (WARN)"
        assert {k: second[k] for k in EVERY_KIND} == diagnostics.Status.of("", "", 0, "", EVERY_KIND).values
        assert (first["bad_messages_total"], first["bad_messages_window"], second["bad_messages_window"]) == \
            ("3", "3", "0")
        assert first["diagnostics_ms"] == "nan" and 0.0 < float(second["diagnostics_ms"]) < 1000.0
    finally:
        rclpy.try_shutdown(context=ctx)


# -- the running stack --------------------------------------------------------------------------------
def _stack(ros_stack, tmp_path, mode: str, trials: int, T: float, period: float = 0.2):
    """The three nodes started (not yet matched) with /diagnostics every ``period`` s."""
    cfg = load_config(None, trials=trials, seed=4)
    cfg.spec = TrialSpec(T=T, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, mode, 1000.0, str(tmp_path), first_trial=0, fresh=True)
    for node in NODES:
        params[node]["diagnostics.period_s"] = period
    stack = ros_stack(params, mode)
    stack.launch()
    return cfg, stack


def _set_double(driver, procs, node: str, name: str, value: float):
    """set_parameters on a running node from this process; returns the SetParametersResult."""
    return driver.set_parameters(f"/{node}", {name: float(value)}, procs)[0]


class DiagnosticsLog:
    """Every status on /diagnostics, in arrival order: (node, level, {key: text}, message)."""

    def __init__(self, driver):
        self.items = []
        driver.node.create_subscription(DiagnosticArray, diagnostics.DIAGNOSTICS, self._on, diagnostics.DIAGNOSTICS_QOS)

    def _on(self, msg):
        for s in msg.status:
            self.items.append((s.name.split(":")[0], diagnostics.level_value(s), diagnostics.status_values(s), s.message))

    def of(self, node, phase=None):
        return [i for i in self.items if i[0] == node and (phase is None or i[2].get("phase") == phase)]


@pytest.mark.ros
def test_every_node_publishes_its_diagnostics_at_level_ok_during_normal_lockstep_trials(tmp_path, ros_domain_id,
                                                                                          ros_stack):
    cfg, stack = _stack(ros_stack, tmp_path, "lockstep", trials=2, T=3.0)
    procs = stack.procs
    try:
        driver = stack.connect("diagnostics_test")
        log = DiagnosticsLog(driver)
        stack.wait_for_graph(peers=True)         # as pam_experiment does before trial 0
        assert driver.spin_until(lambda: driver.node.count_publishers(diagnostics.DIAGNOSTICS) >= 3, 20.0, procs)
        # thresholds are parameters, checked at runtime: an ERROR bound on the wrong side of WARN is refused
        refused = _set_double(driver, procs, "ilc_node", "diagnostics.threshold.margin_min.error", 0.05)
        assert not refused.successful and "must be at or below" in refused.reason
        assert _set_double(driver, procs, "ilc_node", "diagnostics.threshold.margin_min.error", 0.001).successful
        driver.request_trial()
        assert driver.spin_until(lambda: 1 in driver.summaries, 120.0, procs)
        assert [driver.summaries[k]["status"] for k in (0, 1)] == ["ok", "ok"]
        n_before = len(log.items)
        assert driver.spin_until(lambda: all(len(log.of(n)) and any(i[2]["phase"] != "running" for i in
                                                                     log.items[n_before:] if i[0] == n)
                                             for n in NODES), 10.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    for node in NODES:
        running = log.of(node, "running")
        assert running, f"{node}: no status while a trial ran ({len(log.of(node))} statuses)"
        for _, level, values, message in log.of(node):
            assert KEYS[node] <= set(values), (node, KEYS[node] - set(values))
            assert level == diagnostics.OK, (node, message, values)
            assert message == "ok"
            if node != "reference_node":
                assert values["jitter_p99_ms"] == "n/a"      # lockstep: no wall-clock rate to hold
            else:
                assert not (LOOP_KEYS - {"bad_messages_total", "bad_messages_window"}) & set(values), values
                if values["phase"] == "running":              # by the (simulated) clock, within the trial
                    assert -1 <= int(values["sample"]) <= cfg.spec.samples - 1, values
        assert {v["k"] for _, _, v, _ in running} <= {"0", "1"}
    ilc = log.of("ilc_node", "running")
    margins = [float(v["margin_min"]) for _, _, v, _ in ilc if v["margin_min"] != "n/a"]
    assert margins and all(0.0 < m <= 0.15 for m in margins)  # b_eps - max|eps1| so far, inside the bound
    assert all(int(v["bad_messages_total"]) == 0 and int(v["filled_samples_total"]) == 0 for _, _, v, _ in ilc)
    assert max(int(v["samples_total"]) for _, _, v, _ in log.of("ilc_node")) == 2 * cfg.spec.samples
    assert all(float(v["loop_rate_hz"]) > 0 for _, _, v, _ in ilc if v["loop_rate_hz"] != "nan")
    assert log.of("plant_node")[-1][2]["mode"] == "lockstep"
    # while trials ran each end of the loop heard exactly one peer, by its own matched count
    assert {v["joint_state_publishers"] for _, _, v, _ in ilc} == {"1"}
    assert {v["valve_command_publishers"] for _, _, v, _ in log.of("plant_node", "running")} == {"1"}


@pytest.mark.ros
def test_dropped_states_in_realtime_raise_the_ilc_level_and_the_plant_reports_the_fault(tmp_path, ros_domain_id,
                                                                                         ros_stack):
    _, stack = _stack(ros_stack, tmp_path, "realtime", trials=1, T=4.0)
    procs = stack.procs
    try:
        driver = stack.connect("diagnostics_fault_test")
        log = DiagnosticsLog(driver)
        stack.wait_for_graph()
        assert _set_double(driver, procs, "plant_node", "fault.drop_states", 0.5).successful
        driver.request_trial()

        def judged(item):      # half the states lost: far more than the WARN bound of 10 per status
            _, level, v, message = item
            return level >= diagnostics.WARN and int(v["filled_samples_window"]) >= 10 and "filled_samples_window=" in message

        def raised():
            return any(judged(i) for i in log.of("ilc_node", "running"))
        assert driver.spin_until(raised, 30.0, procs), log.of("ilc_node")[-3:]
        assert driver.spin_until(lambda: any(lv >= diagnostics.WARN and "fault injection active: fault.drop_states=0.5" in m
                                             for _, lv, _, m in log.of("plant_node")), 10.0, procs), \
            log.of("plant_node")[-3:]
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    hit = next(i for i in log.of("ilc_node", "running") if judged(i))
    assert int(hit[2]["filled_samples_total"]) >= int(hit[2]["filled_samples_window"])
    assert hit[2]["jitter_p99_ms"] != "n/a"                   # realtime: the loop is judged

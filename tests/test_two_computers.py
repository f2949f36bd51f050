"""Two computers, as a lab has them: plant_node on the rig computer, ``pam_experiment --plant
external`` (reference_node and ilc_node) on the control computer, each a network namespace of this
machine joined by a veth pair on a private /24 (tests/two_hosts.py, scripts/netns.sh; skipped with
the reason where namespaces cannot be made).  Each side's ROS environment is the one
pam_ros.isolation gives a lab host (``hosts=LabHosts(own address, (the other's,))``): UDP on the
lab address only, unicast discovery to the two hosts, no shared memory, so every message between
plant and controller crosses the link.

* a realtime trial across them lands within 1 % of the offline trial of the same seed (J), the
  loop figures in summary.json, no Fast DDS shared-memory segment mapped by any node, and the
  loop's traffic counted on the veth;
* with the link degraded (tbf rate limiting: queueing delay; the plant's fault injector dropping
  and delaying valve writes), every trial completes or ends with its reason, the loop figures show
  the degradation, the weights on disk are exactly what the trials marked as teaching taught
  (a replay of the records, pam_core.ilc.replay), and a restart on the repaired link resumes at
  the trial after the newest stored weights;
* the experiment's driver takes a trial's loop figures only once it has seen that trial running:
  a plant that outlives a run keeps the figures of the earlier run's trials latched.

The lab-host environment itself (profile, refusals, the export line) is checked without processes.
"""
from __future__ import annotations

import json
import os
import subprocess
import time

import pytest

from pam_bringup.experiment import node_parameters, write_params_file
from pam_bringup.processes import NodeProcess, executable, leftover_nodes, ros_args
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.weights_store import FILE_RE
from pam_core.trial_lifecycle import SUMMARY_STATUSES
from pam_offline.config import load_config
from pam_offline.runner import run_experiment
from pam_ros.isolation import LOOPBACK_UDP_PROFILE, LabHosts, isolated_env, lab_profile_xml, main as isolation_main
from test_write_properties import check_weights_equal_replay, records_of
from two_hosts import TwoComputers, child_pids, shm_segments_mapped

SEED, T, RATE_HZ, PRIORITY = 11, 2.0, 1000.0, 50
# the degraded link: tbf on both ends (tc-tbf units) and the plant's fault injector
DEGRADED_LINK = ("3mbit", "4kb", "20ms")
DEGRADED_FAULTS = {"fault.drop_commands": 0.02, "fault.delay_commands": 1}
NO_FAULTS = {"fault.drop_commands": 0.0, "fault.delay_commands": 0}
RIG_EXECUTABLES = ("plant_node", "reference_node", "ilc_node", "pam_experiment")


def config(trials: int):
    cfg = load_config(None, controller="barrier", trials=trials, seed=SEED)
    cfg.spec = TrialSpec(T=T, dt=1.0 / RATE_HZ, t_delta=cfg.spec.t_delta, b_eps=cfg.spec.b_eps)
    cfg.validate()
    return cfg


# -- the lab-host environment, without processes ----------------------------------------------------
def test_the_default_environment_keeps_discovery_on_this_machine():
    env = isolated_env(150, {})
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == LOOPBACK_UDP_PROFILE and "ROS_STATIC_PEERS" not in env


def test_a_lab_host_discovers_only_the_lab_hosts_over_udp_on_its_lab_address(tmp_path):
    hosts = LabHosts("10.9.0.2", ("10.9.0.1",))
    env = isolated_env(150, {"ROS_STATIC_PEERS": "192.0.2.9"}, "udp", hosts, str(tmp_path))
    assert env["ROS_DOMAIN_ID"] == "150" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert env["ROS_STATIC_PEERS"] == "10.9.0.1"
    with open(env["FASTRTPS_DEFAULT_PROFILES_FILE"]) as fh:
        profile = fh.read()
    assert profile == lab_profile_xml(LabHosts("10.9.0.2", ("10.9.0.1",)))
    assert "<interfaceWhiteList><address>10.9.0.2</address></interfaceWhiteList>" in profile
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in profile and "SHM" not in profile
    assert profile.count("<udpv4><address>") == 2 and "10.9.0.1</address>" in profile
    assert "multicast" not in profile.lower()
    # the same hosts again: the same file, not rewritten
    again = isolated_env(150, {}, "udp", LabHosts("10.9.0.2", ("10.9.0.1",)), str(tmp_path))
    assert again["FASTRTPS_DEFAULT_PROFILES_FILE"] == env["FASTRTPS_DEFAULT_PROFILES_FILE"]
    assert os.listdir(tmp_path) == [os.path.basename(env["FASTRTPS_DEFAULT_PROFILES_FILE"])]


def test_a_lab_host_is_refused_shared_memory_and_addresses_that_are_not_ipv4(tmp_path):
    with pytest.raises(ValueError, match="across hosts the transport is udp"):
        isolated_env(150, {}, "shm", LabHosts("10.9.0.2", ("10.9.0.1",)), str(tmp_path))
    for address, peers, what in (("rig1", ("10.9.0.1",), "not an IPv4 address"), ("10.9.0.2", (), "at least one other"),
                                 ("10.9.0.2", ("10.9.0.2",), "among its own peers"),
                                 ("10.9.0.2", ("10.9.0.1; rm",), "not an IPv4 address")):
        with pytest.raises(ValueError, match=what):
            LabHosts(address, peers)
    assert os.listdir(tmp_path) == []


def test_the_lab_host_command_prints_the_export_line_of_each_host(tmp_path, capsys):
    assert isolation_main(["--domain", "7", "--address", "10.9.0.1", "--peer", "10.9.0.2",
                           "--profile-dir", str(tmp_path)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("export ROS_DOMAIN_ID='7' ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET' ")
    assert "ROS_STATIC_PEERS='10.9.0.2'" in line and str(tmp_path) in line and "PAM_DDS_TRANSPORT='udp'" in line
    assert isolation_main(["--domain", "7", "--address", "10.9.0.1", "--profile-dir", str(tmp_path)]) == 2
    assert "at least one other host" in capsys.readouterr().err


@pytest.mark.ros
def test_the_shared_memory_check_sees_a_node_that_uses_shared_memory(tmp_path, ros_domain_id):
    # what the two-computer test asserts absent is found where it is there: a node on the shm transport
    node = NodeProcess("pam_plant", "plant_node", [], env=isolated_env(ros_domain_id, dict(os.environ), "shm"),
                       log_path=str(tmp_path / "plant_node.log"))
    try:
        deadline, seen = time.monotonic() + 30.0, []
        while not seen and node.alive() and time.monotonic() < deadline:
            seen = shm_segments_mapped(node.pid)
            time.sleep(0.1)             # (polling what the node maps, not a wait for discovery)
    finally:
        node.stop()
    assert seen and all(s.startswith("/dev/shm/fastrtps_") for s in seen), node.log_text()[-2000:]


@pytest.mark.ros
def test_the_driver_takes_loop_figures_only_of_a_trial_it_has_seen_running(ros_domain_id, capfd):
    # a rig's plant outlives an experiment: its latched figures of an earlier run's trial k are refused
    import rclpy
    from pam_interfaces.msg import PlantLoop, TrialStatus

    from pam_bringup.experiment import Driver
    from pam_contract import contract

    driver = Driver("loop_gate_test")
    try:
        plant = rclpy.create_node("earlier_plant", context=driver.context)
        loop = plant.create_publisher(PlantLoop, contract.PLANT_LOOP, contract.RECORD_QOS)
        status = plant.create_publisher(TrialStatus, contract.TRIAL_STATUS, contract.LATCHED_QOS)
        assert driver.spin_until(lambda: loop.get_subscription_count() >= 1 and status.get_subscription_count() >= 1,
                                 20.0)
        loop.publish(PlantLoop(k=3, on_time=0.5))
        assert driver.spin_until(lambda: driver.refusals.counts["record"] == 1, 20.0)
        assert driver.loops == {}
        status.publish(TrialStatus(k=3, phase=TrialStatus.RUNNING, duration=1.0, dt=1e-3))
        assert driver.spin_until(lambda: driver.statuses, 20.0)
        loop.publish(PlantLoop(k=3, on_time=0.9))
        assert driver.spin_until(lambda: 3 in driver.loops, 20.0)
        assert driver.loops[3]["on_time"] == 0.9 and driver.refusals.counts["record"] == 1
        plant.destroy_node()
    finally:
        driver.close()
    err = capfd.readouterr().err
    assert "plant loop record refused [record] (1 so far): trial 3 has not run in this experiment" in err, err


# -- the two computers -------------------------------------------------------------------------------
class Rig:
    """The two computers, and the plant on the rig one (:meth:`start_plant`)."""

    def __init__(self, lab: TwoComputers, folder: str):
        self.lab, self.folder, self.runs, self.plant = lab, folder, 0, None

    def start_plant(self, faults: dict | None = None) -> NodeProcess:
        """plant_node on the rig computer (its reset draws from 0), the fault injector set to ``faults``."""
        self.stop_plant()
        self.runs += 1
        values = node_parameters(config(1), "realtime", RATE_HZ, self.folder, 0, True, priority=PRIORITY)["plant_node"]
        values.update(faults or {})
        params = write_params_file(os.path.join(self.folder, f"rig_params_{self.runs}.yaml"), {"plant_node": values},
                                   sim_time=False)
        with self.lab.inside(self.lab.rig):
            self.plant = NodeProcess("pam_plant", "plant_node", ros_args(params), env=self.lab.rig.env,
                                     log_path=os.path.join(self.folder, f"plant_node_{self.runs}.log"))
        return self.plant

    def stop_plant(self) -> None:
        if self.plant is not None:
            self.plant.stop()
            self.plant = None

    def set_plant(self, values: dict) -> None:
        """``pam_ros2 param set`` on the plant, from the control computer (across the link)."""
        for name, value in values.items():
            with self.lab.inside(self.lab.ctl):
                done = subprocess.run([executable("pam_tools", "pam_ros2"), "param", "set", "/plant_node", name,
                                       str(value), "--timeout", "30"], env=self.lab.ctl.env, capture_output=True,
                                      text=True, timeout=90, stdin=subprocess.DEVNULL)
            assert done.returncode == 0 and "Set parameter successful" in done.stdout, done.stdout + done.stderr

    def experiment(self, out: str, trials: int, resume: bool = False, timeout: float = 240.0) -> dict:
        """``pam_experiment --plant external`` on the control computer; returns {"rc", "stdout",
        "stderr", "summary", "shm" (segments any node mapped while it ran), "link" (bytes each
        side sent over the veth meanwhile)}."""
        cmd = [executable("pam_bringup", "pam_experiment"), "--plant", "external", "--mode", "realtime",
               "--controller", "barrier", "--trials", str(trials), "--T", str(T), "--seed", str(SEED),
               "--rt-priority", str(PRIORITY), "--cpu-latency-us", "0", "--no-record", "--out", out]
        cmd += ["--resume"] if resume else []
        before = {"rig": self.lab.rig.link_bytes(), "ctl": self.lab.ctl.link_bytes()}
        self.runs += 1
        logs = {name: open(os.path.join(self.folder, f"experiment_{self.runs}_{name}.txt"), "w+")
                for name in ("stdout", "stderr")}
        shm = set()
        try:
            with self.lab.inside(self.lab.ctl):
                proc = subprocess.Popen(cmd, env=self.lab.ctl.env, stdin=subprocess.DEVNULL, stdout=logs["stdout"],
                                        stderr=logs["stderr"], start_new_session=True)
            deadline = time.monotonic() + timeout
            while proc.poll() is None and time.monotonic() < deadline:
                for pid in [self.plant.pid, *child_pids(proc.pid)]:
                    try:
                        shm |= set(shm_segments_mapped(pid))
                    except OSError:
                        pass            # gone meanwhile
                time.sleep(0.5)         # (a sampling interval, not a wait for anything)
            if proc.poll() is None:
                proc.terminate()        # pam_experiment stops its nodes on SIGTERM
                proc.wait(timeout=60)
            result = {}
            for name, fh in logs.items():
                fh.seek(0)
                result[name] = fh.read()
        finally:
            for fh in logs.values():
                fh.close()
        after = {"rig": self.lab.rig.link_bytes(), "ctl": self.lab.ctl.link_bytes()}
        result["rc"], result["shm"] = proc.returncode, sorted(shm)
        result["link"] = {side: after[side]["tx"] - before[side]["tx"] for side in after}
        try:
            with open(os.path.join(out, "summary.json")) as fh:
                result["summary"] = json.load(fh)
        except FileNotFoundError:
            result["summary"] = {"trials": [], "stopped_early": "no summary.json"}
        return result


@pytest.fixture(scope="module")
def rig(tmp_path_factory, ros_domain_id):
    folder = str(tmp_path_factory.mktemp("two_computers"))
    with TwoComputers(ros_domain_id, os.path.join(folder, "profiles")) as lab:
        rig = Rig(lab, folder)
        try:
            yield rig
        finally:
            rig.stop_plant()
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []


def _loop_line(entry: dict) -> str:
    lp = entry["loop"] or {}
    return (f"k={entry['k']} {entry['status']} J={entry['J']} on-time={lp.get('on_time')} "
            f"p50={lp.get('latency_p50_ms')} p99={lp.get('latency_p99_ms')} missed={lp.get('missed')} "
            f"{entry.get('reason', '')}")


@pytest.mark.ros
def test_a_realtime_trial_across_two_computers_lands_within_one_percent_of_offline(rig, tmp_path):
    plant = rig.start_plant()
    try:
        run = rig.experiment(str(tmp_path / "clean"), trials=2)
    finally:
        rig.stop_plant()
    assert run["rc"] == 0, run["stdout"][-2000:] + run["stderr"][-3000:] + plant.log_text()[-2000:]
    summary = run["summary"]
    assert summary["plant"] == "external" and set(summary["processes"]) == {"reference_node", "ilc_node"}
    assert f"ROS_STATIC_PEERS={rig.lab.rig.address}" in summary["ros_env"]
    # no shared memory between the computers: every node's messages crossed the veth
    assert run["shm"] == []
    samples = config(1).spec.samples
    assert min(run["link"].values()) > 2 * samples * 60, run["link"]     # a state / a command per period, each way
    offline, _, _ = run_experiment(config(2))
    print("two computers, clean link:", [_loop_line(t) for t in summary["trials"]], "link bytes", run["link"],
          "load", os.getloadavg())
    for node, off in zip(summary["trials"], offline["trials"]):
        assert node["status"] == "ok", _loop_line(node)
        assert node["x1_0"] == pytest.approx(off["x1_0"], abs=5e-9)          # the rig's reset draws 0 and 1
        assert node["constraint_ok"]
        print(f"trial {node['k']}: J {node['J']:.6g} across two computers, {off['J']:.6g} offline "
              f"({(node['J'] / off['J'] - 1) * 100:+.3f} %)")
        assert node["J"] == pytest.approx(off["J"], rel=0.01), (_loop_line(node), off["J"])
        assert node["loop"]["samples"] >= samples - 10 and 0.0 < node["loop"]["on_time"] <= 1.0


def _stored(out: str) -> dict:
    wdir = os.path.join(out, "weights")
    return {int(m.group(1)): os.path.getmtime(os.path.join(wdir, n)) for n in os.listdir(wdir)
            for m in [FILE_RE.match(n)] if m}


@pytest.mark.ros
def test_with_the_link_degraded_trials_end_with_their_reason_and_a_restart_resumes_what_was_learned(rig, tmp_path):
    out = str(tmp_path / "degraded")
    rig.start_plant(DEGRADED_FAULTS)
    try:
        rig.lab.degrade(*DEGRADED_LINK)
        try:
            bad = rig.experiment(out, trials=2)
        finally:
            rig.lab.clear()
        stored = _stored(out)               # what the degraded run stored
        rig.set_plant(NO_FAULTS)          # the rig keeps running; the link and the plant repaired
        good = rig.experiment(out, trials=1, resume=True)
    finally:
        rig.stop_plant()
    print("two computers, degraded link", DEGRADED_LINK, DEGRADED_FAULTS, ":",
          [_loop_line(t) for t in bad["summary"]["trials"]], "link bytes", bad["link"], "load", os.getloadavg())
    entries = bad["summary"]["trials"]
    if bad["rc"] != 0:      # the run itself stopped: with the reason, the trials before it kept
        assert "pam_experiment:" in bad["stderr"] and bad["summary"].get("stopped_early"), bad["stderr"][-2000:]
    else:
        assert [t["k"] for t in entries] == [0, 1]
    for t in entries:
        assert t["status"] in SUMMARY_STATUSES and (t["status"] == "ok" or t["reason"]), _loop_line(t)
        assert t["loop"] is not None, t
    assert sorted(stored) == [t["k"] for t in entries if t["status"] == "ok"]
    # the restart of the control side, on the repaired link: it resumes at the trial after the newest
    # weights, and keeps them
    assert good["rc"] == 0, good["stderr"][-3000:]
    resumed = good["summary"]["trials"]
    assert [t["k"] for t in resumed] == [max(stored, default=-1) + 1], [_loop_line(t) for t in resumed]
    assert resumed[0]["status"] == "ok", _loop_line(resumed[0])
    # the loop figures are each run's own (the rig's plant still holds the earlier run's, latched) and
    # show the degradation: the answers later, fewer periods on time than on the repaired link
    assert "plant loop record refused [record]" in good["stderr"], good["stderr"][-2000:]
    clean = resumed[0]["loop"]
    print("two computers, repaired link, resumed:", _loop_line(resumed[0]), "load", os.getloadavg())
    for t in entries:
        assert t["loop"]["latency_p99_ms"] > 2 * clean["latency_p99_ms"], (_loop_line(t), _loop_line(resumed[0]))
        assert t["loop"]["on_time"] < clean["on_time"], (_loop_line(t), _loop_line(resumed[0]))
    after = _stored(out)
    assert {k: after[k] for k in stored} == stored            # nothing stored before was rewritten
    # the records of what ran, in order (a trial the restart ran again is the restart's)
    ran = [t for t in entries if t["k"] < resumed[0]["k"]] + resumed
    cfg = config(len(ran))
    check_weights_equal_replay(out, cfg, records_of(out, ran, cfg), set())

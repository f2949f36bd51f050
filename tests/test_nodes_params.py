"""Every node parameter is declared with its range and validated: an out-of-range value is refused
with a reason at start (the node does not come up) and at runtime (set_parameters says why);
params files load (--params-file) and names remap (-r)."""
from __future__ import annotations

import os

import pytest
from rcl_interfaces.srv import DescribeParameters

from pam_bringup.experiment import Driver
from pam_bringup.processes import NodeProcess, leftover_nodes, ros_args

pytestmark = pytest.mark.ros


def refused_at_start(tmp_path, pkg, exe, params, remaps=()):
    node = NodeProcess(pkg, exe, ros_args(params=params, remaps=remaps), log_path=str(tmp_path / f"{exe}.log"))
    try:
        node.proc.wait(timeout=30)
    finally:
        node.stop()
    return node.proc.returncode, node.log_text()


@pytest.mark.parametrize("pkg, exe, params, reason", [
    ("pam_plant", "plant_node", {"rate_hz": 0.0}, "rate_hz"),
    ("pam_plant", "plant_node", {"fault.drop_states": 1.5}, "fault.drop_states"),
    ("pam_plant", "plant_node", {"valve_v_min": 30.0}, "valve_v_min=30.0 must be below valve_v_max=25.0"),
    ("pam_ilc", "ilc_node", {"barrier.c": -1.0}, "barrier.c"),
    ("pam_ilc", "ilc_node", {"barrier.rbf_layout": "spiral"}, "must be one of"),
    ("pam_ilc", "ilc_node", {"controller": "mpc"}, "controller='mpc': must be one of"),
    ("pam_reference", "reference_node", {"T": 7.0005}, "not a whole number of periods"),
])
def test_out_of_range_parameter_at_start_is_refused_with_a_reason(tmp_path, pkg, exe, params, reason):
    code, log = refused_at_start(tmp_path, pkg, exe, params)
    assert code == 2, log
    assert "refused" in log and reason in log, log


@pytest.fixture
def running_plant(tmp_path, ros_domain_id):
    node = NodeProcess("pam_plant", "plant_node",
                       ros_args(params={"mode": "lockstep"}, remaps=["__node:=rig_plant"]),
                       log_path=str(tmp_path / "plant.log"))
    driver = Driver("params_test")
    try:
        yield driver, node
    finally:
        driver.close()
        node.stop()
        assert leftover_nodes(ros_domain_id) == []


def test_runtime_set_out_of_range_is_refused_in_range_accepted_read_only_refused(running_plant):
    driver, node = running_plant
    def set_one(name, value):
        return driver.set_parameters("/rig_plant", {name: value}, [node], timeout=30.0)[0]   # remapped node name

    bad = set_one("fault.drop_states", 2.0)
    assert not bad.successful and "fault.drop_states" in bad.reason and "range" in bad.reason
    wrong_type = set_one("fault.delay_states", 0.5)
    assert not wrong_type.successful
    ok = set_one("fault.drop_states", 0.25)
    assert ok.successful, ok.reason
    read_only = set_one("rate_hz", 500.0)
    assert not read_only.successful and "read-only" in read_only.reason.lower()
    inconsistent = set_one("valve_v_max", -30.0)
    assert not inconsistent.successful and "valve_v_min" in inconsistent.reason
    # descriptors carry the documented range
    desc = driver.node.create_client(DescribeParameters, "/rig_plant/describe_parameters")
    assert driver.spin_until(desc.service_is_ready, 10.0, [node])
    # (sent again while unanswered: the client was made just now, and the node may not have discovered it yet)
    drop, rate = driver.call(desc, DescribeParameters.Request(names=["fault.drop_states", "rate_hz"]), 30.0,
                             [node]).descriptors
    assert (drop.floating_point_range[0].from_value, drop.floating_point_range[0].to_value) == (0.0, 1.0)
    assert drop.description and rate.read_only


def test_params_files_in_the_package_shares_bring_the_nodes_up_with_their_values(tmp_path, ros_domain_id):
    import yaml
    from ament_index_python.packages import get_package_share_directory
    from rcl_interfaces.srv import GetParameters

    from pam_bringup.processes import stop_all

    procs, driver = [], Driver("params_file_test")
    files = {}
    try:
        for pkg, exe, name in (("pam_plant", "plant_node", "plant_paper.yaml"),
                               ("pam_reference", "reference_node", "reference_paper.yaml"),
                               ("pam_ilc", "ilc_node", "ilc_paper.yaml")):
            path = os.path.join(get_package_share_directory(pkg), "config", name)
            with open(path) as fh:
                files[exe] = yaml.safe_load(fh)[exe]["ros__parameters"]
            procs.append(NodeProcess(pkg, exe, ros_args(path), log_path=str(tmp_path / f"{exe}.log")))
        for proc in procs:
            values = files[proc.name]
            names = [n for n, v in values.items() if not isinstance(v, dict)]
            client = driver.node.create_client(GetParameters, f"/{proc.name}/get_parameters")
            assert driver.spin_until(client.service_is_ready, 30.0, procs), proc.log_text()
            got = driver.call(client, GetParameters.Request(names=names), 30.0, procs).values
            for n, v in zip(names, got):
                actual = {1: v.bool_value, 2: v.integer_value, 3: v.double_value, 4: v.string_value}[v.type]
                assert actual == values[n], (proc.name, n)
    finally:
        driver.close()
        stop_all(procs)
    assert leftover_nodes(ros_domain_id) == []

"""One source for every parameter: defaults live once, in the core objects that own them
(TrialSpec, PamParameters, Disturbance, ValveLimits, StateLimits, the controllers' PARAMS tables);
the configuration sections of pam_core.sections declare each as one entry, the node parameter
tables are projections of those sections (the same entry for a fact two nodes declare), the
pam_offline YAML sections use the same names, and the shipped paper YAML files say the same values.

So a hand-run stack (`ros2 run` with the shipped files) runs the law pam_experiment and
pam_offline run: a shipped value that differs from the core's default (varpi_bar 1.0 against the
law's 10 of docs/paper-notes.md, say) fails here."""
from __future__ import annotations

import dataclasses
import glob
import os

import pytest
import yaml

from pam_core import sections
from pam_core.actuation import ValveLimits
from pam_core.ilc.controllers import REGISTRY, TrialSpec
from pam_core.ilc.safety import StateLimits
from pam_core.plant.model import Disturbance, PamParameters
from pam_offline.config import load_config

SRC = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src")


def node_table(node: str, controller: str = "barrier", backend: str = "sim") -> dict:
    """name -> ParamSpec of a node's parameters, as the node declares them."""
    if node == "ilc_node":
        from pam_ilc.ilc_node import NODE_PARAMS, controller_param_table
        specs = NODE_PARAMS + controller_param_table(controller)
    elif node == "plant_node":
        from pam_hardware.backends import backend_class, with_backend
        from pam_plant.plant_node import COMMON_PARAMS
        specs = with_backend(COMMON_PARAMS, backend_class(backend))
    elif node == "reference_node":
        from pam_reference.reference_node import REFERENCE_PARAMS as specs
    else:
        raise KeyError(node)
    return {s.name: s for s in specs}


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def shipped_files():
    files = sorted(glob.glob(os.path.join(SRC, "*", "config", "*.yaml")))
    out = []
    for f in files:
        data = yaml.safe_load(open(f)) or {}
        for node, body in data.items():
            if isinstance(body, dict) and "ros__parameters" in body:
                out.append((os.path.relpath(f, SRC), node, flatten(body["ros__parameters"])))
    return out


SHIPPED = shipped_files()


def test_every_node_has_a_shipped_paper_params_file():
    paper = {node for f, node, _ in SHIPPED if f.endswith("_paper.yaml")}
    assert {"ilc_node", "plant_node", "reference_node"} <= paper


@pytest.mark.parametrize("path, node, values", SHIPPED, ids=[f"{f}:{n}" for f, n, _ in SHIPPED])
def test_every_key_of_a_shipped_params_file_is_a_declared_parameter_of_its_node(path, node, values):
    table = node_table(node, values.get("controller", "barrier"), values.get("backend", "sim"))
    unknown = sorted(set(values) - set(table))
    assert not unknown, f"{path}: {node} declares no {unknown}"


@pytest.mark.parametrize("path, node, values", [s for s in SHIPPED if s[0].endswith("_paper.yaml")],
                         ids=[f"{f}:{n}" for f, n, _ in SHIPPED if f.endswith("_paper.yaml")])
def test_the_shipped_paper_params_files_equal_the_defaults_of_the_core(path, node, values):
    table = node_table(node, values.get("controller", "barrier"))
    differ = {name: (v, table[name].default) for name, v in values.items()
              if name in table and v != table[name].default}
    assert not differ, f"{path}: (file, default) {differ}"


def test_node_defaults_of_shared_facts_come_from_the_core_objects():
    spec, pam, valves, limits = TrialSpec(), PamParameters(), ValveLimits(), StateLimits()
    ilc, ref = node_table("ilc_node"), node_table("reference_node")
    plant = node_table("plant_node")
    for table in (ilc, ref, plant):
        assert table["rate_hz"].default == pytest.approx(1.0 / spec.dt)
    for table in (ilc, ref):
        assert table["T"].default == spec.T
    assert (ilc["t_delta"].default, ilc["b_eps"].default) == (spec.t_delta, spec.b_eps)
    for table in (ilc, plant):
        assert table["u_o"].default == pam.u_o and table["delta_u"].default == pam.delta_u
        assert (table["valve_v_min"].default, table["valve_v_max"].default) == (valves.v_min, valves.v_max)
    assert (ilc["angle_limit"].default, ilc["velocity_limit"].default) == (limits.angle, limits.velocity)
    for name, value in vars(Disturbance()).items():
        assert plant[name].default == value, name
    for name in PamParameters.__dataclass_fields__:
        assert plant[name].default == getattr(pam, name), name


@pytest.mark.parametrize("controller", sorted(REGISTRY))
def test_controller_parameters_of_the_node_are_the_controllers_own_table(controller):
    table = node_table("ilc_node", controller)
    for spec in REGISTRY[controller].PARAMS:
        node_spec = table[f"{controller}.{spec.name}"]
        assert (node_spec.default, node_spec.low, node_spec.high, node_spec.description) == (
            spec.default, spec.low, spec.high, spec.description)


def test_the_offline_defaults_are_the_same_experiment_as_the_nodes_defaults():
    cfg = load_config(None)
    ilc = node_table("ilc_node")
    assert cfg.spec.as_dict() == {"T": ilc["T"].default, "dt": 1.0 / ilc["rate_hz"].default,
                                  "t_delta": ilc["t_delta"].default, "b_eps": ilc["b_eps"].default}
    assert (cfg.plant.u_o, cfg.valves.v_min, cfg.valves.v_max) == (
        ilc["u_o"].default, ilc["valve_v_min"].default, ilc["valve_v_max"].default)
    assert cfg.controller_params in ({}, None) or all(
        ilc[f"{cfg.controller}.{k}"].default == v for k, v in cfg.controller_params.items())


def without_read_only(spec):
    return dataclasses.replace(spec, read_only=False)


@pytest.mark.parametrize("node", ["ilc_node", "plant_node", "reference_node"])
def test_every_node_entry_named_as_a_section_entry_is_that_section_entry(node):
    """The node tables are projections of pam_core.sections: an entry of the same name is the same
    entry (default, range, meaning), read-only aside."""
    entries = {s.name: s for table in sections.SECTIONS.values() for s in table}
    shared = [s for s in node_table(node).values() if s.name in entries]
    assert shared
    for spec in shared:
        assert without_read_only(spec) == without_read_only(entries[spec.name]), spec.name


def test_a_fact_two_nodes_declare_is_one_entry_and_only_read_only_differs_where_it_did():
    ilc, ref, plant = node_table("ilc_node"), node_table("reference_node"), node_table("plant_node")
    for name in ("rate_hz", "T", "u_o", "valve_v_min", "valve_v_max"):
        tables = [t for t in (ilc, ref, plant) if name in t]
        assert len(tables) >= 2, name
        assert len({without_read_only(t[name]) for t in tables}) == 1, name
    # fixed where the learned memory or the clock depends on them, settable on the plant (a rig's range)
    assert ilc["valve_v_min"].read_only and not plant["valve_v_min"].read_only and not plant["u_o"].read_only
    assert ilc["rate_hz"].read_only and ref["rate_hz"].read_only and plant["rate_hz"].read_only
    assert ref["T"].read_only and ilc["T"].read_only


def test_the_shipped_study_base_and_the_offline_defaults_are_the_section_defaults():
    cfg = load_config(None)
    for name, table in sections.SECTIONS.items():
        assert cfg.section_values()[name] == sections.defaults(table), name
    base = load_config(os.path.join(SRC, "pam_study", "config", "section6.yaml"))
    assert {k: base.section_values()[k] for k in ("trial", "simulation")} == {
        "trial": sections.defaults(sections.TRIAL), "simulation": sections.defaults(sections.SIMULATION)}


PAPER = [s for s in SHIPPED if s[0].endswith("_paper.yaml")]


@pytest.mark.parametrize("path, node, values", PAPER, ids=[f"{f}:{n}" for f, n, _ in PAPER])
def test_the_shipped_paper_params_files_give_each_section_entry_its_section_default(path, node, values):
    entries = {s.name: s.default for table in sections.SECTIONS.values() for s in table}
    named = {k: v for k, v in values.items() if k in entries}
    assert named and named == {k: entries[k] for k in named}, path


def config_from(tmp_path, text: str):
    path = tmp_path / "experiment.yaml"
    path.write_text(text)
    return load_config(str(path))


def test_the_offline_yaml_reads_the_section_names_and_the_period_is_one_over_rate_hz(tmp_path):
    cfg = config_from(tmp_path, "trial: {rate_hz: 500.0, T: 2.0}\nsimulation: {start_pose_rad: 0.5}\n"
                                "valves: {valve_v_min: 0.0, valve_v_max: 10.0, valve_rate_limit: 100.0}\n"
                                "limits: {angle_limit: 2.0, velocity_limit: 15.0}\n")
    assert (cfg.spec.dt, cfg.spec.T, cfg.start_pose_rad) == (0.002, 2.0, 0.5)
    assert (cfg.valves, cfg.limits) == (ValveLimits(0.0, 10.0, 100.0), StateLimits(2.0, 15.0))
    assert cfg.section_values()["trial"]["rate_hz"] == 500.0
    assert cfg.section_values()["valves"] == {"valve_v_min": 0.0, "valve_v_max": 10.0, "valve_rate_limit": 100.0}


def test_node_parameters_give_each_node_the_config_values_of_exactly_the_names_it_declares(tmp_path):
    from pam_bringup.experiment import SENSOR_TIMEOUT_S, node_parameters

    cfg = config_from(tmp_path, "trial: {T: 2.0}\nvalves: {valve_v_min: -5.0, valve_rate_limit: 50.0}\n"
                                "simulation: {start_pose_rad: 0.6}\nlimits: {angle_limit: 2.0}\nplant: {b_v: 3.0}\n"
                                "controller: {name: pid, params: {lambda_p: 12.0}}\ntrials: 4\nseed: 3\n")
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=2, fresh=True)
    values = cfg.parameter_values()
    for node, given in params.items():
        table = node_table(node, "pid")
        assert set(given) <= set(table), (node, sorted(set(given) - set(table)))
        from_config = {n for n in table if n in values and n != "trajectories"}
        assert {n: given[n] for n in from_config} == {n: values[n] for n in from_config}, node
    assert (params["plant_node"]["valve_v_min"], params["plant_node"]["start_pose_rad"], params["plant_node"]["b_v"],
            params["plant_node"]["seed"], params["plant_node"]["first_reset"]) == (-5.0, 0.6, 3.0, 3, 2)
    assert (params["ilc_node"]["valve_rate_limit"], params["ilc_node"]["angle_limit"], params["ilc_node"]["T"],
            params["ilc_node"]["pid.lambda_p"], params["ilc_node"]["last_trial"]) == (50.0, 2.0, 2.0, 12.0, 5)
    assert params["ilc_node"]["sensor_timeout_s"] == SENSOR_TIMEOUT_S
    assert params["reference_node"] == {"rate_hz": 1000.0, "T": 2.0, "t_delta": 1.0, "trajectories": "paper",
                                        "first_trial": 2, "angle_limit": 2.0, "velocity_limit": 20.0,
                                        "reach_margin": 0.05, "acceleration_limit": 20.0}
    with pytest.raises(ValueError, match="does not match"):
        node_parameters(cfg, "lockstep", 500.0, str(tmp_path), first_trial=0, fresh=True)

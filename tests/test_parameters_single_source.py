"""One source for every parameter: defaults live once, in the core objects that own them
(TrialSpec, PamParameters, Disturbance, ValveLimits, StateLimits, the controllers' PARAMS tables);
the node parameter tables take them from there, and the shipped paper YAML files say the same.

So a hand-run stack (`ros2 run` with the shipped files) runs the law pam_experiment and
pam_offline run: a shipped value that differs from the core's default (varpi_bar 1.0 against the
law's 10 of docs/paper-notes.md, say) fails here."""
from __future__ import annotations

import glob
import os

import pytest
import yaml

from pam_core.actuation import ValveLimits
from pam_core.ilc.controllers import REGISTRY, TrialSpec
from pam_core.ilc.safety import StateLimits
from pam_core.plant.model import Disturbance, PamParameters
from pam_offline.config import load_config

SRC = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src")


def node_table(node: str, controller: str = "barrier") -> dict:
    """name -> ParamSpec of a node's parameters, as the node declares them."""
    if node == "ilc_node":
        from pam_ilc.ilc_node import NODE_PARAMS, controller_param_table
        specs = NODE_PARAMS + controller_param_table(controller)
    elif node == "plant_node":
        from pam_plant.plant_node import PLANT_PARAMS as specs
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
    table = node_table(node, values.get("controller", "barrier"))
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

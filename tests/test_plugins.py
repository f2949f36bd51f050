"""Backends and learning laws are plugins by entry point (pam_core.plugins): the built-in ones are
found through their packages' entry points like any other; a distribution installed beside them
(a real ``*.dist-info`` with METADATA and entry_points.txt in a folder on sys.path) adds one by
name; a plugin that fails to import, a name that is not installed and a name two distributions
register are refused in one line naming the installed ones (in process and at a node's start)."""
from __future__ import annotations

import os
import sys
import textwrap
import time
from importlib import metadata

import pytest
import yaml

import cli_run
from pam_bringup.processes import NodeProcess, executable, ros_args
from pam_core.ilc.controllers import REGISTRY, TrialSpec, controller_names, make_controller
from pam_core.ilc.controllers.pid import PidController
from pam_core.plugins import BACKENDS_GROUP, CONTROLLERS_GROUP, PluginError
from pam_hardware.backends import BACKENDS, backend_class, backend_values, make_backend, with_backend
from pam_hardware.sim_backend import SimBackend
from pam_plant.plant_node import COMMON_PARAMS

BUILT_IN_LAWS = {"barrier": "pam_core.ilc.controllers.barrier:BarrierController",
                 "barrier_rim": "pam_core.ilc.controllers.barrier_rim:ReferenceIndexedBarrierController",
                 "pd_ilc": "pam_core.ilc.controllers.pd_ilc:PdIlcController",
                 "pd_ilc_fb": "pam_core.ilc.controllers.pd_ilc:PdIlcFeedbackController",
                 "pid": "pam_core.ilc.controllers.pid:PidController"}
BUILT_IN_BACKENDS = {"sim": "pam_hardware.sim_backend:SimBackend",
                     "serial_line": "pam_hardware.serial_line:SerialLineBackend"}

# the modules of the test distributions
BROKEN = "raise RuntimeError('the vendor driver library is not installed')\n"
LAW = textwrap.dedent("""
    from pam_core.ilc.controllers.pid import PidController

    class TwinPid(PidController):
        name = "twin_pid"
    """)
BACKEND = textwrap.dedent("""
    from pam_core import sections
    from pam_core.params import ParamSpec
    from pam_hardware.backend import Capabilities
    from pam_hardware.sim_backend import SimBackend

    class ScaledSim(SimBackend):
        '''The simulator with a calibration gain and a label: a rig's own parameters, fixed once open.'''
        capabilities = Capabilities(lockstep=True)
        parameter_prefix = "backend."
        parameters = (ParamSpec("gain", 1.0, "sensor gain", 0.5, 2.0),
                      ParamSpec("label", "bench", "a name for the log", read_only=True),
                      *sections.pick(sections.PLANT, "u_o"))

        @classmethod
        def from_parameters(cls, values, dt, seed=0, first_reset=0):
            out = cls(dt=dt, seed=seed, first_reset=first_reset)
            out.gain, out.label, out.preload_v = values["gain"], values["label"], values["u_o"]
            return out
    """)


def make_distribution(root, name: str, entry_points: dict, modules: dict | None = None) -> None:
    """A distribution as pip installs one: ``<name>-0.1.dist-info`` (METADATA, entry_points.txt) and
    its modules, in ``root``."""
    info = root / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in entries.items()) + "\n"
        for group, entries in entry_points.items()))
    for module, text in (modules or {}).items():
        (root / f"{module}.py").write_text(text)


def plugin_folder(root) -> None:
    """The test distributions: a law and a backend that work, one of each that fails to import, a
    law and a backend name that two distributions register, a law whose class is no law."""
    make_distribution(root, "twin_law", {CONTROLLERS_GROUP: {"twin_pid": "twin_law_mod:TwinPid",
                                                             "twice": "twin_law_mod:TwinPid"}},
                      {"twin_law_mod": LAW})
    make_distribution(root, "scaled_backend", {BACKENDS_GROUP: {"scaled_sim": "scaled_backend_mod:ScaledSim",
                                                                "sim": "scaled_backend_mod:ScaledSim"}},
                      {"scaled_backend_mod": BACKEND})
    make_distribution(root, "broken_plugins", {CONTROLLERS_GROUP: {"broken_law": "broken_mod:Law",
                                                                   "twice": "pam_core.ilc.controllers.pid:PidController",
                                                                   "not_a_law": "os.path:join"},
                                               BACKENDS_GROUP: {"broken_rig": "broken_mod:Rig"}},
                      {"broken_mod": BROKEN})


@pytest.fixture
def plugins(tmp_path):
    """The test distributions on sys.path for this test (the groups read again before and after)."""
    root = tmp_path / "site"
    plugin_folder(root)
    sys.path.insert(0, str(root))
    REGISTRY.refresh()
    BACKENDS.refresh()
    try:
        yield root
    finally:
        sys.path.remove(str(root))
        for module in ("twin_law_mod", "scaled_backend_mod", "broken_mod"):
            sys.modules.pop(module, None)
        REGISTRY.refresh()
        BACKENDS.refresh()


def test_the_built_in_laws_and_backends_are_entry_points_of_their_packages():
    for group, built_in, dist in ((CONTROLLERS_GROUP, BUILT_IN_LAWS, "pam_core"),
                                  (BACKENDS_GROUP, BUILT_IN_BACKENDS, "pam_hardware")):
        found = {e.name: e for e in metadata.entry_points(group=group)}
        for name, value in built_in.items():
            assert found[name].value == value and found[name].dist.name.replace("-", "_") == dist, found[name]
    assert set(BUILT_IN_LAWS) <= set(controller_names()) and set(BUILT_IN_BACKENDS) <= set(BACKENDS)
    assert REGISTRY["pid"] is PidController and backend_class("sim") is SimBackend


def test_the_names_are_read_once_and_a_loaded_class_is_kept():
    REGISTRY.refresh()
    started = time.perf_counter()
    REGISTRY.names()
    scan_s = time.perf_counter() - started
    REGISTRY["barrier"]
    started = time.perf_counter()
    for _ in range(10000):
        REGISTRY["barrier"]
        "pid" in REGISTRY
    repeat_s = time.perf_counter() - started
    assert scan_s < 1.0 and repeat_s < 0.1, (scan_s, repeat_s)     # tens of ms once; then ~1 us a lookup


def test_a_law_in_another_distribution_runs_by_its_name(plugins):
    assert "twin_pid" in controller_names()
    ctrl = make_controller("twin_pid", {"lambda_p": 7.0}, TrialSpec(T=0.5, t_delta=0.25))
    assert type(ctrl).__name__ == "TwinPid" and ctrl.params["lambda_p"] == 7.0


def test_a_backend_in_another_distribution_declares_its_parameters_as_backend_keys(plugins):
    cls = backend_class("scaled_sim")
    table = {s.name: s for s in with_backend(COMMON_PARAMS, cls)}
    assert {"backend.gain", "backend.label"} <= set(table) and "gain" not in table
    assert (table["backend.gain"].low, table["backend.gain"].high) == (0.5, 2.0)
    assert "backend.u_o" not in table and table["u_o"] is next(s for s in COMMON_PARAMS if s.name == "u_o")
    values = {s.name: s.default for s in table.values()} | {"backend.gain": 1.5}
    own = backend_values(COMMON_PARAMS, cls, values)
    assert own == {"gain": 1.5, "label": "bench", "u_o": values["u_o"]}
    device = cls.from_parameters(own, 1e-3)
    assert (device.gain, device.label) == (1.5, "bench")
    # the built-in backends keep their plain names
    sim_table = {s.name for s in with_backend(COMMON_PARAMS, SimBackend)}
    assert {"J", "substeps", "x1_0_spread"} <= sim_table and not any(n.startswith("backend.") for n in sim_table)


def refusal(call) -> str:
    with pytest.raises(PluginError) as caught:
        call()
    text = str(caught.value)
    assert "\n" not in text
    return text


def test_a_plugin_that_fails_to_import_is_refused_with_the_import_error_and_the_installed_names(plugins):
    text = refusal(lambda: make_controller("broken_law"))
    assert text.startswith("controller 'broken_law': broken_mod:Law (from broken_plugins 0.1) cannot be imported: "
                           "RuntimeError: the vendor driver library is not installed; installed (pam_ws.controllers): ")
    assert "barrier, barrier_rim, broken_law," in text
    text = refusal(lambda: make_backend("broken_rig"))
    assert "cannot be imported: RuntimeError: the vendor driver library" in text
    assert "installed (pam_ws.backends): broken_rig, modbus_tcp, scaled_sim, serial_line, sim" in text
    # the others still load: only the broken one is refused
    assert make_controller("barrier", None, TrialSpec(T=0.5, t_delta=0.25)).name == "barrier"


def test_a_name_that_is_not_installed_is_refused_with_the_installed_names(plugins):
    text = refusal(lambda: make_controller("mpc"))
    assert text.startswith("unknown controller 'mpc': must be one of the installed (pam_ws.controllers): barrier")
    assert REGISTRY.get("mpc") is None and "mpc" not in REGISTRY
    assert "unknown device backend 'canbus'" in refusal(lambda: backend_class("canbus"))
    assert "unknown device backend 42" in refusal(lambda: backend_class(42))


def test_a_name_two_distributions_register_is_refused_naming_both(plugins):
    text = refusal(lambda: make_controller("twice"))
    assert ("controller 'twice': registered twice, by twin_law_mod:TwinPid (from twin_law 0.1) and by "
            "pam_core.ilc.controllers.pid:PidController (from broken_plugins 0.1)") in text or (
            "controller 'twice': registered twice, by pam_core.ilc.controllers.pid:PidController (from broken_plugins "
            "0.1) and by twin_law_mod:TwinPid (from twin_law 0.1)") in text, text
    text = refusal(lambda: backend_class("sim"))        # a built-in name taken again
    assert "device backend 'sim': registered twice" in text and "pam_hardware.sim_backend:SimBackend (from " \
        "pam-hardware 0.1.0)" in text and "scaled_backend_mod:ScaledSim (from scaled_backend 0.1)" in text


def test_a_class_that_is_not_a_law_is_refused(plugins):
    text = refusal(lambda: REGISTRY["not_a_law"])
    assert "os.path:join (from broken_plugins 0.1) is not a subclass of pam_core.ilc.controllers.base.Controller" in text
    (plugins / "twin_law-0.1.dist-info" / "entry_points.txt").write_text(
        f"[{CONTROLLERS_GROUP}]\nother_name = twin_law_mod:TwinPid\n")
    REGISTRY.refresh()
    assert "is named 'twin_pid' (its name attribute must be the entry point's name)" in refusal(
        lambda: REGISTRY["other_name"])


@pytest.mark.ros
@pytest.mark.parametrize("pkg, exe, params, reason", [
    ("pam_plant", "plant_node", {"backend": "broken_rig"},
     "refused: device backend 'broken_rig': broken_mod:Rig (from broken_plugins 0.1) cannot be imported: "
     "RuntimeError: the vendor driver library is not installed; installed (pam_ws.backends): broken_rig, "),
    ("pam_ilc", "ilc_node", {"controller": "twice"}, "refused: controller='twice': registered twice, by "),
    ("pam_plant", "plant_node", {"backend": "scaled_sim", "backend.gain": 3.0},
     "refused: backend.gain=3.0: above the allowed range [0.5, 2.0]"),
])
def test_a_node_refuses_a_bad_plugin_at_start_in_one_line(tmp_path, ros_domain_id, pkg, exe, params, reason):
    node = node_with_plugins(tmp_path, pkg, exe, ros_args(params=params))
    try:
        node.proc.wait(timeout=60)
    finally:
        node.stop()
    log = node.log_text()
    assert node.proc.returncode == 2, log
    assert any(reason in line for line in log.splitlines()), log


def node_with_plugins(tmp_path, pkg, exe, args, tag="") -> NodeProcess:
    """A node process that sees the test distributions (a folder on its PYTHONPATH)."""
    root = tmp_path / "site"
    if not root.exists():
        plugin_folder(root)
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return NodeProcess(pkg, exe, args, env=env, log_path=str(tmp_path / f"{exe}{tag}.log"))


@pytest.mark.ros
def test_a_plugin_backends_parameters_are_listed_validated_dumped_and_taken_back(tmp_path, ros_domain_id):
    pam_ros2 = executable("pam_tools", "pam_ros2")
    params = {"backend": "scaled_sim", "mode": "lockstep", "backend.gain": 1.5}
    node = node_with_plugins(tmp_path, "pam_plant", "plant_node", ros_args(params=params))
    try:
        listed = cli_run.run_until(pam_ros2, ["param", "list", "/plant_node", "--timeout", "60"],
                                   lambda text: "  backend.gain\n" in text)
        assert "  backend.label\n" in listed.stdout and "  u_o\n" in listed.stdout, listed.stdout + node.log_text()
        assert "  backend.u_o\n" not in listed.stdout and "  J\n" not in listed.stdout
        described = cli_run.run(pam_ros2, "param", "describe", "/plant_node", "backend.gain")
        assert "Description: sensor gain" in described.stdout and "Min value: 0.5" in described.stdout
        fixed = cli_run.run(pam_ros2, "param", "set", "/plant_node", "backend.gain", "1.2")
        assert fixed.returncode == 1 and "backend.gain: fixed while the ScaledSim device is open" in fixed.stderr
        first = cli_run.run(pam_ros2, "param", "dump", "/plant_node")
        assert first.returncode == 0, first.stderr
        dumped = yaml.safe_load(first.stdout)["/plant_node"]["ros__parameters"]
        assert (dumped["backend"], dumped["backend.gain"], dumped["backend.label"]) == ("scaled_sim", 1.5, "bench")
        path = tmp_path / "plant_dump.yaml"
        path.write_text(first.stdout)
        node.stop()
        node = node_with_plugins(tmp_path, "pam_plant", "plant_node", ["--ros-args", "--params-file", str(path)], "2")
        again = cli_run.run_until(pam_ros2, ["param", "dump", "/plant_node", "--timeout", "60"],
                                  lambda text: "backend.gain" in text)
        assert yaml.safe_load(again.stdout) == yaml.safe_load(first.stdout), again.stderr + node.log_text()
    finally:
        node.stop()

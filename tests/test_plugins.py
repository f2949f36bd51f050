"""Backends and learning laws are plugins by entry point (pam_core.plugins): the built-in ones are
found through their packages' entry points like any other; a distribution installed beside them
(a real ``*.dist-info`` with METADATA and entry_points.txt in a folder on sys.path) adds one by
name; a plugin that fails to import, a name that is not installed and a name two distributions
register are refused in one line naming the installed ones (in process and at a node's start)."""
from __future__ import annotations

import contextlib
import os
import sys
import textwrap
import time
from importlib import metadata

import numpy as np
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


@contextlib.contextmanager
def on_sys_path(root, modules):
    """The distributions in ``root`` installed for a while: on sys.path, the groups read again
    before and after, their ``modules`` forgotten after."""
    sys.path.insert(0, str(root))
    REGISTRY.refresh()
    BACKENDS.refresh()
    try:
        yield root
    finally:
        sys.path.remove(str(root))
        for module in modules:
            sys.modules.pop(module, None)
        REGISTRY.refresh()
        BACKENDS.refresh()


@pytest.fixture
def plugins(tmp_path):
    """The test distributions, installed for this test."""
    plugin_folder(tmp_path / "site")
    with on_sys_path(tmp_path / "site", ("twin_law_mod", "scaled_backend_mod", "broken_mod")) as root:
        yield root


def test_the_built_in_laws_and_backends_are_entry_points_of_their_packages():
    for group, built_in, dist in ((CONTROLLERS_GROUP, BUILT_IN_LAWS, "pam_core"),
                                  (BACKENDS_GROUP, BUILT_IN_BACKENDS, "pam_hardware")):
        found = {e.name: e for e in metadata.entry_points(group=group)}
        for name, value in built_in.items():
            assert found[name].value == value and found[name].dist.name.replace("-", "_") == dist, found[name]
    assert set(BUILT_IN_LAWS) <= set(controller_names()) and set(BUILT_IN_BACKENDS) <= set(BACKENDS)
    assert REGISTRY["pid"] is PidController and backend_class("sim") is SimBackend


def test_the_names_are_read_once_and_a_loaded_class_is_kept(monkeypatch):
    from pam_core import plugins

    calls = {"scan": 0, "read": 0, "check": 0}  # distributions scanned; the group's names read; a class checked

    def counted(what, real):
        def call(*args, **kw):
            calls[what] += 1
            return real(*args, **kw)
        return call
    monkeypatch.setattr(plugins.metadata, "entry_points", counted("scan", metadata.entry_points))
    monkeypatch.setattr(plugins, "installed_entry_points", counted("read", plugins.installed_entry_points))
    monkeypatch.setattr(REGISTRY, "_check", counted("check", REGISTRY._check))
    REGISTRY.refresh()
    started = time.perf_counter()
    REGISTRY.names()
    scan_s = time.perf_counter() - started
    first = REGISTRY["barrier"]
    started = time.perf_counter()
    for _ in range(10000):
        assert REGISTRY["barrier"] is first and "pid" in REGISTRY
    repeat_s = time.perf_counter() - started
    assert calls == {"scan": 1, "read": 1, "check": 1}, calls
    print(f"entry points read in {scan_s * 1e3:.1f} ms, then 10000 lookups in {repeat_s * 1e3:.1f} ms (this host)")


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


def installed(text: str, group: str) -> set:
    """The names a refusal lists as installed in ``group`` (it ends with them)."""
    return set(text.split(f"installed ({group}): ", 1)[1].split(", "))


def test_a_plugin_that_fails_to_import_is_refused_with_the_import_error_and_the_installed_names(plugins):
    text = refusal(lambda: make_controller("broken_law"))
    assert text.startswith("controller 'broken_law': broken_mod:Law (from broken_plugins 0.1) cannot be imported: "
                           "RuntimeError: the vendor driver library is not installed; installed (pam_ws.controllers): ")
    assert set(BUILT_IN_LAWS) | {"broken_law", "twin_pid", "twice", "not_a_law"} <= installed(text, CONTROLLERS_GROUP)
    text = refusal(lambda: make_backend("broken_rig"))
    assert "cannot be imported: RuntimeError: the vendor driver library" in text
    assert set(BUILT_IN_BACKENDS) | {"broken_rig", "scaled_sim"} <= installed(text, BACKENDS_GROUP)
    # the others still load: only the broken one is refused
    assert make_controller("barrier", None, TrialSpec(T=0.5, t_delta=0.25)).name == "barrier"


def test_a_name_that_is_not_installed_is_refused_with_the_installed_names(plugins):
    text = refusal(lambda: make_controller("mpc"))
    assert text.startswith("unknown controller 'mpc': must be one of the installed (pam_ws.controllers): ")
    assert set(BUILT_IN_LAWS) | {"twin_pid", "arimoto"} <= installed(text, CONTROLLERS_GROUP)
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
     "RuntimeError: the vendor driver library is not installed; installed (pam_ws.backends): "),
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


# -- the Arimoto law: a plugin in its own package of the workspace (pam_law_arimoto) -----------------
ARIMOTO_YAML = """
controller: {name: arimoto}
trial: {T: 2.0, rate_hz: 1000.0, t_delta: 1.0, b_eps: 0.15}
trajectories:
  trajectories:
    - {type: sinusoids, name: slow, terms: [{amplitude: 0.5, frequency_hz: 0.2, phase: 0.0}]}
"""


def test_the_arimoto_law_is_an_entry_point_of_its_own_package_and_pam_core_does_not_name_it():
    entry = next(e for e in metadata.entry_points(group=CONTROLLERS_GROUP) if e.name == "arimoto")
    assert (entry.value, entry.dist.name.replace("-", "_")) == ("pam_law_arimoto.law:ArimotoController",
                                                              "pam_law_arimoto")
    core = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src", "pam_core")
    for folder, _, files in os.walk(core):
        for name in files:
            if name.endswith((".py", ".txt", ".cfg", ".xml")):
                with open(os.path.join(folder, name)) as fh:
                    assert "arimoto" not in fh.read().lower(), os.path.join(folder, name)


def test_arimoto_through_pam_offline_learns_what_its_law_says(tmp_path):
    from pam_offline.cli import main
    from pam_offline.runner import load_trace

    (tmp_path / "arimoto.yaml").write_text(ARIMOTO_YAML)
    out = tmp_path / "out"
    assert main(["--config", str(tmp_path / "arimoto.yaml"), "--trials", "4", "--out", str(out), "--quiet"]) == 0
    summary = yaml.safe_load((out / "summary.json").read_text())
    assert summary["controller"] == "arimoto" and [t["status"] for t in summary["trials"]] == ["ok"] * 4
    J = [t["J"] for t in summary["trials"]]
    assert J[3] < 0.5 * J[0] and J[1] < J[0], J                # it learns (0.139 -> 0.023 rad here)
    # the law as written: v_{k+1}(t) = (1 - gamma) v_k(t) + phi e_k(t + dt), over the traces
    phi, gamma = 5.0, 0.2
    t0, t1 = (load_trace(str(out / "traces" / f"trial_{k:03d}.npz")) for k in (0, 1))
    u_fb = lambda t: 18.2 * (t["x1d"] - t["x1"]) + 10.0 * (t["x2d"] - t["x2"])     # noqa: E731
    v0, v1 = t0["u"] - u_fb(t0), t1["u"] - u_fb(t1)
    assert np.abs(v0).max() < 1e-12
    np.testing.assert_allclose(v1[:-1], (1 - gamma) * v0[:-1] + phi * (t0["x1d"] - t0["x1"])[1:], atol=1e-9)


def short_arimoto(trials=3, seed=3):
    from pam_offline.config import load_config

    cfg = load_config(None, controller="arimoto", trials=trials, seed=seed)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    cfg.validate()
    return cfg


@pytest.mark.ros
def test_arimoto_in_lockstep_over_the_nodes_equals_pam_offline_bit_for_bit(tmp_path):
    from pam_bringup.experiment import run
    from pam_core.ilc.weights_store import WeightStore
    from pam_offline.runner import load_trace, run_experiment

    summary = run(short_arimoto(), "lockstep", str(tmp_path), quiet=True)
    offline, _, ctrl = run_experiment(short_arimoto(), out_dir=str(tmp_path / "offline"))
    assert [t["k"] for t in summary["trials"]] == [0, 1, 2]
    for node_trial, off_trial in zip(summary["trials"], offline["trials"]):
        assert node_trial["status"] == off_trial["status"] == "ok" and node_trial["filled_samples"] == 0
        for m in ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u", "saturated", "reference"):
            assert node_trial[m] == off_trial[m], (node_trial["k"], m)
    for k in range(3):
        node = load_trace(str(tmp_path / "traces" / f"trial_{k:03d}.npz"))
        off = load_trace(str(tmp_path / "offline" / "traces" / f"trial_{k:03d}.npz"))
        assert set(node) == set(off) and all(np.array_equal(node[f], off[f]) for f in off), k
    rec = WeightStore(str(tmp_path / "weights")).load_latest(
        controller="arimoto", params=ctrl.learning_params(), shapes={n: a.shape for n, a in ctrl.memory().items()})
    assert rec.k == 2 and np.array_equal(rec.memory["v"], ctrl.memory()["v"])
    assert len({t["J"] for t in summary["trials"]}) == 3         # it learned: three different trials


# two controllers x two points x three seeds x three trials; pid has no phi and runs each point alike
ARIMOTO_STUDY = yaml.safe_dump({"name": "arimoto_tiny", "controllers": ["arimoto", "pid"], "trials": 3, "chunk": 3,
                                "base": {"trial": {"T": 1.0, "rate_hz": 1000.0, "t_delta": 0.5, "b_eps": 0.15}},
                                "seeds": {"start": 4, "count": 3}, "grid": {"controller.phi": [2.0, 5.0]}})


def test_arimoto_in_a_study_gives_pam_offlines_rows(tmp_path):
    import csv

    from pam_offline.runner import run_experiment
    from pam_study.cli import main
    from pam_study.spec import configure, load_study

    path = tmp_path / "study.yaml"
    path.write_text(ARIMOTO_STUDY)
    assert main([str(path), "--out", str(tmp_path / "out"), "--workers", "1", "--quiet"]) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "results.csv").read_text().splitlines()))
    assert len(rows) == 2 * 2 * 3 * 3
    study = load_study(str(path))
    for point in (0, 1):
        mine = [r for r in rows if r["controller"] == "arimoto" and r["point"] == str(point) and r["seed"] == "5"]
        cfg = configure(study.base, "arimoto", study.points[point])
        cfg.seed, cfg.trials = 5, 3
        exact, _, _ = run_experiment(cfg)
        assert cfg.controller_params == {"phi": [2.0, 5.0][point]}
        for r, t in zip(mine, exact["trials"]):
            for m in ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u"):    # as tests/test_study.py compares
                assert float(r[m]) == pytest.approx(t[m], rel=1e-9), (point, m)
            assert r["status"] == t["status"]


# -- docs/extending.md: its two classes are the real ones ----------------------------------------------
DOCS = os.path.join(os.path.dirname(__file__), "..", "docs", "extending.md")


def docs_python_blocks() -> list[str]:
    """The ```python blocks of docs/extending.md, in order."""
    with open(DOCS) as fh:
        text = fh.read()
    return [part.split("\n```", 1)[0] + "\n" for part in text.split("```python\n")[1:]]


def encoder_rig_folder(root) -> None:
    """docs/extending.md's backend, installed as the distribution ``my_rig``."""
    code = next(b for b in docs_python_blocks() if "class EncoderRig(DeviceBackend)" in b)
    make_distribution(root, "my_rig", {BACKENDS_GROUP: {"encoder_rig": "my_rig_encoder:EncoderRig"}},
                      {"my_rig_encoder": code})


def test_the_docs_law_is_the_arimoto_package_whole_and_under_100_lines():
    import pam_law_arimoto.law

    block = next(b for b in docs_python_blocks() if "class ArimotoController(Controller)" in b)
    with open(pam_law_arimoto.law.__file__) as fh:
        assert block == fh.read()
    assert len(block.splitlines()) < 100


@pytest.fixture
def encoder_rig(tmp_path):
    """docs/extending.md's backend, installed for this test."""
    encoder_rig_folder(tmp_path / "site")
    with on_sys_path(tmp_path / "site", ("my_rig_encoder",)) as root:
        yield root


def test_the_docs_backend_is_a_backend_under_100_lines_that_keeps_the_contract(encoder_rig):
    from pam_hardware.backend import DeviceError
    from pam_hardware.plant_side import PlantConfig, PlantSide

    block = next(b for b in docs_python_blocks() if "class EncoderRig(DeviceBackend)" in b)
    assert len(block.splitlines()) < 100
    cls = backend_class("encoder_rig")
    names = {s.name for s in with_backend(COMMON_PARAMS, cls)}
    assert {"backend.counts_per_rev", "backend.home_tolerance_rad", "u_o"} <= names and "backend.u_o" not in names
    rig = make_backend("encoder_rig", {"counts_per_rev": 4096, "u_o": 2.5})
    with pytest.raises(DeviceError, match="not open"):
        rig.read_state()
    with pytest.raises(ValueError, match="lockstep capability"):
        PlantSide(rig, PlantConfig(dt=1e-3, u_o=2.5, valve_v_min=0.0, valve_v_max=10.0, lockstep=True))
    rig.open()
    x1, x2 = rig.home(0.0, 1.0)
    assert (x1, x2) == (0.0, 0.0)
    rig.write_valves(4.5, 0.5)
    for _ in range(50):
        x1, x2 = rig.read_state()
    step = 2 * np.pi / 4096
    assert x1 != 0.0 and abs(x1 / step - round(x1 / step)) < 1e-9      # whole counts
    rig.close()
    with pytest.raises(DeviceError, match="device preload 2.5 V, plant side configured for 3.0 V"):
        make_backend("encoder_rig", {"u_o": 3.0}).open()


@pytest.mark.ros
def test_the_docs_backend_passes_pam_conformance_through_plant_node(tmp_path, ros_domain_id):
    import json

    from pam_bringup.processes import stop_all
    from test_conformance import SHARED_MACHINE, assert_passes_the_contract

    encoder_rig_folder(tmp_path / "site")

    def conformance(tag):
        plant = node_with_plugins(tmp_path, "pam_plant", "plant_node", ros_args(params={
            "backend": "encoder_rig", "backend.counts_per_rev": 65536, "realtime_priority": 50}), tag)
        report = tmp_path / f"conformance{tag}.json"
        check = NodeProcess("pam_conformance", "pam_conformance", ["--json", str(report), *SHARED_MACHINE],
                            env=dict(os.environ), log_path=str(tmp_path / f"conformance{tag}.log"))
        try:
            check.proc.wait(timeout=120)
            assert plant.alive(), plant.log_text()
        finally:
            stop_all([check, plant])
        assert report.exists(), check.log_text() + plant.log_text()
        assert "plant up: backend=encoder_rig" in plant.log_text()
        rows = {r["name"]: (r["ok"], r["detail"]) for r in json.loads(report.read_text())["rows"]}
        return check.proc.returncode, rows, check.log_text()

    code, rows, text = conformance("1")
    assert_passes_the_contract(code, rows, text)

"""The packages of pam_ws/src stand in layers, bottom up (LAYERS, the one table of them), and every
import of a pam_* package, at the top of a module or inside a function, goes to the importer's own
layer or a lower one, never upward; no node shell imports another; the ROS-free packages (ROS_FREE)
import no rclpy, no ROS message package and no package that is not ROS-free.  The imports are read
from the source with ast, so an import that runs only on some path (inside a function, under a
condition) counts too.

pam_offline imports only pam_core (besides numpy and numba), and only tools import it (pam_bringup,
pam_report, pam_study).  It is a tool over the core, the same core with no ROS (its setup.py says
so; it is in ROS_FREE), and it stands with the tools so that no node shell, ROS helper or contract
can come to depend on it: lockstep equals pam_offline because both drive pam_core's trial runner,
not because one imports the other.  A package the table does not name is a tool.

The observers (OBSERVERS: pam_live, pam_conformance) read a running stack over its topics: they import
the contract and no node shell, so that what they read is the contract's and a node's code can change
without them.
"""
from __future__ import annotations

import ast
import os

import pytest

SRC = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src")

LAYERS = (                                         # bottom up
    ("core", ("pam_core",)),
    ("hardware", ("pam_hardware",)),
    ("interfaces", ("pam_interfaces",)),
    ("contract", ("pam_contract",)),
    ("ROS helpers", ("pam_ros",)),
    ("node shells", ("pam_plant", "pam_reference", "pam_ilc")),
    ("tools", ("pam_offline", "pam_bringup", "pam_report", "pam_study", "pam_tools", "pam_live", "pam_conformance")),
)
NODE_SHELLS = "node shells"
DEFAULT_LAYER = "tools"
ROS_FREE = ("pam_core", "pam_hardware", "pam_offline")
OBSERVERS = ("pam_live", "pam_conformance")       # tools that read a running stack over the contract only

# the compiled engine (engine=compiled of the ILC node and of the simulated plant: the compiled kernel's
# arithmetic, one call per period) is the one module of a tool a lower layer may import, inside the
# function that builds that engine; engine=exact (the default) imports nothing of pam_offline
COMPILED_ENGINE = "pam_offline.compiled_step"

LEVEL = {layer: i for i, (layer, _) in enumerate(LAYERS)}
LAYER_OF = {pkg: layer for layer, pkgs in LAYERS for pkg in pkgs}
PACKAGES = sorted(d for d in os.listdir(SRC) if os.path.isfile(os.path.join(SRC, d, "package.xml")))
ROS_NAMES = {"rclpy", "launch", "launch_ros", "ament_index_python", "rosbag2_py", "message_filters"}


def layer_of(pkg: str) -> str:
    return LAYER_OF.get(pkg, DEFAULT_LAYER)


def is_ros_module(top: str) -> bool:
    """rclpy, the rcl/rmw/rosidl layers, launch, and every ROS interface package (*_msgs, *_srvs,
    *_interfaces: std_msgs, builtin_interfaces, rcl_interfaces, ...)."""
    return (top in ROS_NAMES or top.startswith(("rcl", "rmw", "rosidl"))
            or top.endswith(("_msgs", "_srvs", "_interfaces")))


def imports_in(source: str) -> list[tuple[int, str]]:
    """(line, module) of every absolute import in ``source``, wherever it stands: ``import a.b``,
    ``from a.b import c``, and importlib.import_module / __import__ of a literal name.  Relative
    imports stay in their own package and are left out."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__")))):
            found.append((node.lineno, node.args[0].value))
    return found


def package_imports(pkg: str) -> list[tuple[str, int, str]]:
    """(file, line, module) of every import in the package's Python files (setup.py, launch files)."""
    out = []
    root = os.path.join(SRC, pkg)
    for dirpath, dirs, files in os.walk(root):
        dirs[:] = [d for d in dirs if d not in ("__pycache__", "build")]
        for f in sorted(files):
            if f.endswith(".py"):
                path = os.path.join(dirpath, f)
                with open(path) as fh:
                    for line, module in imports_in(fh.read()):
                        out.append((os.path.relpath(path, SRC), line, module))
    return out


def pam_imports(pkg: str) -> list[tuple[str, int, str, str]]:
    """(file, line, module, imported package) of every import of another pam_* package."""
    return [(f, line, module, module.split(".")[0]) for f, line, module in package_imports(pkg)
            if module.split(".")[0].startswith("pam_") and module.split(".")[0] != pkg]


def test_the_layer_table_names_each_package_once_and_only_packages_of_the_workspace():
    named = [pkg for _, pkgs in LAYERS for pkg in pkgs]
    assert len(named) == len(set(named))
    assert set(named) <= set(PACKAGES), f"not in pam_ws/src: {sorted(set(named) - set(PACKAGES))}"
    assert {"pam_core", "pam_hardware", "pam_contract", "pam_ros", "pam_plant", "pam_reference",
            "pam_ilc"} <= set(named)
    assert DEFAULT_LAYER == LAYERS[-1][0] and NODE_SHELLS in LEVEL and set(ROS_FREE) <= set(named)
    assert LEVEL[layer_of("pam_core")] == 0 and LEVEL[layer_of("pam_hardware")] == 1


def test_the_import_finder_sees_imports_in_functions_and_by_name_and_skips_relative_ones():
    source = ("import pam_core.plant\n"
              "from pam_ros import params\n"
              "def f():\n"
              "    from pam_ilc.ilc_node import IlcNode\n"
              "    import importlib\n"
              "    importlib.import_module('pam_plant.plant_node')\n"
              "    return __import__('rclpy')\n"
              "from . import sibling\n"
              "from .sub import other\n")
    assert imports_in(source) == [(1, "pam_core.plant"), (2, "pam_ros"), (4, "pam_ilc.ilc_node"), (5, "importlib"),
                                  (6, "pam_plant.plant_node"), (7, "rclpy")]
    assert all(is_ros_module(m) for m in ("rclpy", "std_msgs", "sensor_msgs", "builtin_interfaces",
                                          "rcl_interfaces", "rosidl_runtime_py", "launch_ros"))
    assert not any(is_ros_module(m) for m in ("numpy", "pam_contract", "pam_ros", "serial", "json"))


@pytest.mark.parametrize("pkg", PACKAGES)
def test_no_package_imports_from_a_layer_above_its_own(pkg):
    mine = LEVEL[layer_of(pkg)]
    upward = [f"{f}:{line}: import {module} ({layer_of(dep)} above {layer_of(pkg)})"
              for f, line, module, dep in pam_imports(pkg) if LEVEL[layer_of(dep)] > mine and module != COMPILED_ENGINE]
    assert not upward, "\n".join(upward)


@pytest.mark.parametrize("pkg", dict(LAYERS)[NODE_SHELLS])
def test_no_node_shell_imports_another_node_shell(pkg):
    shells = set(dict(LAYERS)[NODE_SHELLS])
    across = [f"{f}:{line}: import {module}" for f, line, module, dep in pam_imports(pkg) if dep in shells]
    assert not across, "\n".join(across)


@pytest.mark.parametrize("pkg", OBSERVERS)
def test_no_observer_of_the_stack_imports_a_node_shell(pkg):
    shells = set(dict(LAYERS)[NODE_SHELLS])
    assert set(OBSERVERS) <= set(PACKAGES) and not shells & set(OBSERVERS)
    inward = [f"{f}:{line}: import {module}" for f, line, module, dep in pam_imports(pkg) if dep in shells]
    assert not inward, "\n".join(inward)


@pytest.mark.parametrize("pkg", ROS_FREE)
def test_the_ros_free_packages_import_no_rclpy_no_ros_message_package_and_no_package_that_does(pkg):
    ros = [f"{f}:{line}: import {module}" for f, line, module in package_imports(pkg)
           if is_ros_module(module.split(".")[0])]
    ros += [f"{f}:{line}: import {module} (not ROS-free)" for f, line, module, dep in pam_imports(pkg)
            if dep not in ROS_FREE]
    assert not ros, "\n".join(ros)

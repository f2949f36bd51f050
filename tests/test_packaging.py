"""Every ament_python package is real: it declares what it imports, installs its scripts where
`ros2 run` looks for them, and carries its ament index marker; the interface package builds with
rosidl as a member of rosidl_interface_packages."""
import ast
import configparser
import os
import xml.etree.ElementTree as ET

import pytest

SRC = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src")
INSTALL = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "install")
WORKSPACE = sorted(d for d in os.listdir(SRC) if os.path.isfile(os.path.join(SRC, d, "package.xml")))
PACKAGES = [d for d in WORKSPACE if os.path.isfile(os.path.join(SRC, d, "setup.py"))]      # ament_python
INTERFACES = "pam_interfaces"
ROS_MODULES = {"rclpy", "rcl_interfaces", "builtin_interfaces", "ament_index_python"}
PYTHON_KEYS = {"numpy": "python3-numpy", "scipy": "python3-scipy", "yaml": "python3-yaml",
               "matplotlib": "python3-matplotlib"}


def imported_top_levels(pkg: str) -> set:
    names = set()
    for root, _, files in os.walk(os.path.join(SRC, pkg, pkg)):
        for f in files:
            if f.endswith(".py"):
                tree = ast.parse(open(os.path.join(root, f)).read())
                for node in ast.walk(tree):
                    if isinstance(node, ast.Import):
                        names.update(a.name.split(".")[0] for a in node.names)
                    elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                        names.add(node.module.split(".")[0])
    return names


def rosdep_key(module: str):
    """The package.xml key a module needs, or None for the standard library and the package itself."""
    if module in WORKSPACE or module in ROS_MODULES or module.endswith(("_msgs", "_srvs", "_interfaces")):
        return module
    return PYTHON_KEYS.get(module)


def test_the_workspace_has_the_three_required_packages_and_the_interface_package():
    assert {"pam_plant", "pam_reference", "pam_ilc"} <= set(PACKAGES)
    assert set(WORKSPACE) - set(PACKAGES) == {INTERFACES}


def test_the_interface_package_is_an_ament_cmake_rosidl_package_whose_types_are_installed():
    xml = ET.parse(os.path.join(SRC, INTERFACES, "package.xml")).getroot()
    assert xml.get("format") == "3" and xml.findtext("name") == INTERFACES
    assert xml.find("export/build_type").text == "ament_cmake"
    assert xml.findtext("member_of_group") == "rosidl_interface_packages"
    assert {"ament_cmake", "rosidl_default_generators"} <= {e.text for e in xml.findall("buildtool_depend")}
    cmake = open(os.path.join(SRC, INTERFACES, "CMakeLists.txt")).read()
    listed = sorted(line.strip().strip('"') for line in cmake.splitlines() if line.strip().startswith('"'))
    files = sorted(f"{kind}/{f}" for kind in ("msg", "srv", "action")
                   if os.path.isdir(os.path.join(SRC, INTERFACES, kind))
                   for f in os.listdir(os.path.join(SRC, INTERFACES, kind)))
    assert listed == files                       # every definition is generated, and only those
    for f in files:                              # and the colcon build the tests run against installed it
        assert os.path.isfile(os.path.join(INSTALL, INTERFACES, "share", INTERFACES, f))


@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_xml_declares_every_ros_and_python_package_its_code_imports(pkg):
    xml = ET.parse(os.path.join(SRC, pkg, "package.xml")).getroot()
    assert xml.get("format") == "3" and xml.findtext("name") == pkg
    assert xml.find("export/build_type").text == "ament_python"
    declared = {e.text for e in xml if e.tag in ("depend", "exec_depend")}
    needed = {rosdep_key(m) for m in imported_top_levels(pkg)} - {None, pkg}
    assert needed <= declared, f"{pkg}/package.xml lacks {sorted(needed - declared)}"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_setup_cfg_installs_scripts_under_lib_pkg_and_the_ament_marker_is_there(pkg):
    cfg = configparser.ConfigParser()
    cfg.read(os.path.join(SRC, pkg, "setup.cfg"))
    assert cfg["install"]["install_scripts"] == f"$base/lib/{pkg}"
    assert cfg["develop"]["script_dir"] == f"$base/lib/{pkg}"
    assert os.path.isfile(os.path.join(SRC, pkg, "resource", pkg))
    # and the colcon build the tests run against put it in the ament index
    assert os.path.isfile(os.path.join(INSTALL, pkg, "share", "ament_index", "resource_index", "packages", pkg))


@pytest.mark.ros
def test_importing_every_module_of_the_ros_free_core_loads_no_rclpy():
    """pam_core and pam_hardware are the ROS-free floors: importing all of their modules, in a
    fresh interpreter, leaves rclpy (and every rcl* module) unloaded."""
    import subprocess
    import sys
    code = ("import importlib, pkgutil, sys\n"
            "for top in ('pam_core', 'pam_hardware'):\n"
            "    pkg = importlib.import_module(top)\n"
            "    for m in pkgutil.walk_packages(pkg.__path__, top + '.'):\n"
            "        importlib.import_module(m.name)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0].startswith(('rcl', 'rosidl'))))\n"
            "print(len([m for m in sys.modules if m.startswith(('pam_core.', 'pam_hardware.'))]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]", f"the ROS-free core loaded {out[0]}"
    assert int(out[1]) >= 20      # it did import the whole core

"""A fresh clone's set-up builds the whole workspace, the interface package included, with no step
by hand: scripts/setup.sh in a copy of the repository that has no pam_ws/build nor pam_ws/install
(its .venv the one this suite runs in, whose requirements setup.sh already installed) builds every
package, and the typed records import from that install, not from this checkout's, and round-trip."""
from __future__ import annotations

import os
import shutil
import subprocess

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
# what a shell of this suite carries from this checkout's install (and the ROS wheels' library path, set
# once per process tree): a fresh shell has none of it
INHERITED = ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "CMAKE_PREFIX_PATH", "PYTHONPATH", "LD_LIBRARY_PATH",
             "PAM_ROOT", "PAM_REBUILD", "_ROS_WHEELS_BOOTSTRAP_COMPLETE")
CHECK = """
import os, sys
import pam_interfaces
from rclpy.serialization import deserialize_message, serialize_message
from pam_contract import records
from pam_interfaces.msg import TrialSummary
assert pam_interfaces.__file__.startswith(sys.argv[1]), pam_interfaces.__file__
msg = records.summary_msg({"k": 2, "x1_0": 0.7, "J": 0.01, "status": "ok", "reason": "", "saturated": 0,
                           "reference": "paper", "filled_samples": 0})
print(records.summary_from(deserialize_message(serialize_message(msg), TrialSummary))["J"])
"""


@pytest.mark.ros
def test_setup_sh_in_a_fresh_copy_builds_every_package_and_the_typed_records_import_from_it(tmp_path):
    clone = tmp_path / "clone"
    os.makedirs(clone / "pam_ws")
    shutil.copytree(os.path.join(ROOT, "pam_ws", "src"), clone / "pam_ws" / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copytree(os.path.join(ROOT, "scripts"), clone / "scripts")
    shutil.copy(os.path.join(ROOT, "requirements.txt"), clone / "requirements.txt")
    os.symlink(os.path.realpath(os.path.join(ROOT, ".venv")), clone / ".venv")
    env = {k: v for k, v in os.environ.items() if k not in INHERITED}
    env["PATH"] = "/usr/local/bin:/usr/bin:/bin"
    out = subprocess.run(["bash", "-c", 'source scripts/setup.sh && python -c "$0" "$PAM_ROOT/pam_ws/install"', CHECK],
                         cwd=clone, env=env, capture_output=True, text=True, timeout=1200, stdin=subprocess.DEVNULL)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "0.01", out.stdout
    assert "[setup] colcon build of pam_ws" in out.stdout
    packages = sorted(os.listdir(clone / "pam_ws" / "src"))
    assert "pam_interfaces" in packages
    assert sorted(p for p in os.listdir(clone / "pam_ws" / "install") if p in packages) == packages

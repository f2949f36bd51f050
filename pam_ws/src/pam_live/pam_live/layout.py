"""pam_live's Foxglove layout, no node: the shipped one-joint layout, and the layout of an arm made
from it, one set of loop plots per joint.

The shipped file (share/pam_live/layouts/pam_live_layout.json) plots one joint's loop,
``/pam/live/loop``, in three panels (x1 against x1d, eps1 inside ±b_eps, u and the valve
voltages) beside the panels of the whole stack (loop health, the trial's J and feedback, the raw
status and summary).  :func:`layout_for` gives it unchanged for one joint; for an arm it gives
those three panels once per joint, on ``/pam/live/loop/<joint>`` and titled with the joint (the
band panel with the joint's J per trial from ``/pam/trial/arm_summary``), side by side in a
column per joint, and the stack's panels in a column on the right.

The layout names the channels as the bridge serves them: pam_live's own (``/pam/live/...``: the
loop and the health) where they are, and the stack's topics (the typed records, the action's
feedback, the arm's summary) resolved in the stack's namespace (``/rig1/pam/trial/summary`` for
``-r __ns:=/rig1``), so that a layout of a stack moved to a namespace plots that stack.
"""
from __future__ import annotations

import copy
import json
import os
import re

from pam_contract.contract import ARM_SUMMARY
from pam_live.records import LOOP_CHANNEL, loop_channel

LAYOUT_FILE = "pam_live_layout.json"
LOOP_PANELS = ("Plot!pamx1", "Plot!pameps1", "Plot!pamu")      # the template's panels of one joint's loop
STACK_PANELS = ("Plot!pamhealth", "Plot!pamtrial", "RawMessages!pamstatus", "RawMessages!pamsummary")
BAND_PANEL = "Plot!pameps1"
ARM_SUMMARY_CHANNEL = "/" + ARM_SUMMARY          # an arm's trial summary, every joint's entry (JSON), in the root
OWN_CHANNELS = "/pam/live/"                      # pam_live's own channels: not ROS topics, in no namespace
ROOT = "/"
_NAMESPACE = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")       # an absolute ROS namespace other than the root


def layout_path() -> str | None:
    """The installed layout file (share/pam_live/layouts/pam_live_layout.json), if found."""
    try:
        from ament_index_python.packages import get_package_share_directory

        path = os.path.join(get_package_share_directory("pam_live"), "layouts", LAYOUT_FILE)
    except Exception:
        return None
    return path if os.path.isfile(path) else None


def load_template(path: str | None = None) -> dict:
    """The one-joint layout (the installed file unless ``path``); ValueError, one line, if unreadable."""
    path = path or layout_path()
    if path is None:
        raise ValueError(f"the layout {LAYOUT_FILE} is not installed (share/pam_live/layouts/)")
    try:
        with open(path, encoding="utf-8") as fh:
            layout = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read the layout {path}: {exc}") from None
    missing = [p for p in LOOP_PANELS + STACK_PANELS if p not in layout.get("configById", {})]
    if missing:
        raise ValueError(f"the layout {path} has no panel {', '.join(missing)}")
    return layout


def layout_for(template: dict, joints=(), namespace: str = ROOT) -> dict:
    """The layout of a stack of ``joints`` (``()``: one joint) in ``namespace`` (an absolute ROS
    namespace; ValueError, one line, otherwise); one joint in the root: the template itself, unchanged."""
    return _in_namespace(_for_joints(copy.deepcopy(template), joints), checked_namespace(namespace))


def checked_namespace(namespace: str) -> str:
    """``namespace`` if it is an absolute ROS namespace, else ValueError (one line)."""
    if namespace != ROOT and not _NAMESPACE.fullmatch(namespace):
        raise ValueError(f"namespace {namespace!r}: not an absolute ROS namespace (/ or /name[/name...], "
                         "a name a letter or _ then letters, digits or _)")
    return namespace


def _in_namespace(layout: dict, namespace: str) -> dict:
    """``layout`` with every channel of the stack's topics (not pam_live's own) in ``namespace``."""
    if namespace == ROOT:
        return layout

    def moved(path: str) -> str:
        return path if path.startswith(OWN_CHANNELS) or not path.startswith("/") else namespace + path
    for cfg in layout["configById"].values():
        if "topicPath" in cfg:
            cfg["topicPath"] = moved(cfg["topicPath"])
        for path in cfg.get("paths", []):
            path["value"] = moved(path["value"])
    return layout


def _for_joints(out: dict, joints) -> dict:
    """The one-joint layout ``out`` made an arm's of ``joints`` (none: ``out`` as it is)."""
    if not joints:
        return out
    panels = out["configById"]
    loop = {p: panels.pop(p) for p in LOOP_PANELS}
    columns = []
    for j, joint in enumerate(joints):
        ids = []
        for p, cfg in loop.items():
            mine = copy.deepcopy(cfg)
            mine["title"] = f"{joint}: {cfg['title']}"
            for path in mine["paths"]:
                if path["value"].startswith(LOOP_CHANNEL + "."):
                    path["value"] = loop_channel(joint) + path["value"][len(LOOP_CHANNEL):]
            if p == BAND_PANEL:        # the joint's J per trial against its band
                mine["paths"].append({**mine["paths"][0], "value": f"{ARM_SUMMARY_CHANNEL}.joints[{j}].J",
                                      "label": "J (per trial)", "color": "#1f77b4"})
            ids.append(f"{p}_{joint}")
            panels[ids[-1]] = mine
        columns.append(_split("column", ids))
    stack = _split("column", ["Plot!pamhealth", "Plot!pamtrial",
                              {"direction": "row", "first": "RawMessages!pamstatus",
                               "second": "RawMessages!pamsummary"}])
    n = len(joints)
    out["layout"] = {"direction": "row", "first": _split("row", columns), "second": stack,
                     "splitPercentage": round(100.0 * n / (n + 1), 1)}
    return out


def _split(direction: str, items: list):
    """A mosaic of ``items`` along ``direction``, each given the same share."""
    if len(items) == 1:
        return items[0]
    half = len(items) // 2
    return {"direction": direction, "first": _split(direction, items[:half]),
            "second": _split(direction, items[half:]), "splitPercentage": round(100.0 * half / len(items), 2)}


def layout_text(layout: dict) -> str:
    """The layout as the file holds it (indented JSON, a final newline)."""
    return json.dumps(layout, indent=2) + "\n"

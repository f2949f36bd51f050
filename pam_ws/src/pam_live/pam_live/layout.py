"""pam_live's Foxglove layout, ROS-free: the shipped one-joint layout, and the layout of an arm
made from it, one set of loop plots per joint.

The shipped file (share/pam_live/layouts/pam_live_layout.json) plots one joint's loop,
``/pam/live/loop``, in three panels (x1 against x1d, eps1 inside ±b_eps, u and the valve
voltages) beside the panels of the whole stack (loop health, the trial's J and feedback, the raw
status and summary).  :func:`layout_for` gives it unchanged for one joint; for an arm it gives
those three panels once per joint, on ``/pam/live/loop/<joint>`` and titled with the joint (the
band panel with the joint's J per trial from ``/pam/trial/arm_summary``), side by side in a
column per joint, and the stack's panels in a column on the right.
"""
from __future__ import annotations

import copy
import json
import os

from pam_live.records import LOOP_CHANNEL, loop_channel

LAYOUT_FILE = "pam_live_layout.json"
LOOP_PANELS = ("Plot!pamx1", "Plot!pameps1", "Plot!pamu")      # the template's panels of one joint's loop
STACK_PANELS = ("Plot!pamhealth", "Plot!pamtrial", "RawMessages!pamstatus", "RawMessages!pamsummary")
BAND_PANEL = "Plot!pameps1"
ARM_SUMMARY_CHANNEL = "/pam/trial/arm_summary"          # an arm's trial summary, every joint's entry (JSON)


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


def layout_for(template: dict, joints=()) -> dict:
    """The layout of a stack of ``joints`` (``()``: one joint, the template itself, unchanged)."""
    out = copy.deepcopy(template)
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

"""The interface definitions installed, without ROS: the ``.msg``, ``.srv`` and ``.action`` files
every package of the ament index's ``rosidl_interfaces`` resource ships in ``share/<pkg>/``.

* :func:`interfaces` lists them (``pam_ros2 interface list/packages/package``), filtered as
  rosidl_runtime_py filters them (names with ``_`` are hidden);
* :func:`show_lines` is ``ros2 interface show``: the file's lines, and under each field of a
  message type that type's lines, one tab deeper (their comments and blank lines left out unless
  asked for);
* :func:`message_definition` is the ``ros2msg`` text of a message type with every type it uses
  (the top file, then ``=`` * 80 / ``MSG: pkg/Name`` / that file, for each), the schema a
  Foxglove channel or an MCAP file carries for a ROS 2 message (pam_live, pam_record).

``rosidl_runtime_py`` and ``rosidl_adapter`` (what ros2cli uses) are not installable here; the
lines are read by :class:`DefinitionLine`, which knows what ros2cli's rosidl parser is asked.
"""
from __future__ import annotations

import os
import re

from ament_index_python import get_resource, get_resources, has_resource

KINDS = ("msg", "srv", "action")
SEPARATOR = "---"
PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
              "uint32", "int64", "uint64", "string", "wstring"}
SCHEMA_DELIMITER = "=" * 80
_TYPE_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_CONSTANT = re.compile(r"^\S+\s+[A-Za-z][A-Za-z0-9_]*\s*=")        # TYPE NAME=VALUE


class InterfaceLookupError(LookupError):
    """An interface or package that is not installed, or a malformed name."""


def interfaces(kinds=KINDS, packages=None) -> dict:
    """{package: sorted ["msg/Name", ...]} of the installed interfaces of ``kinds``; a package
    with none of them is left out.  ``packages`` narrows the search (an unknown one is refused)."""
    names = sorted(get_resources("rosidl_interfaces")) if packages is None else list(packages)
    out = {}
    for pkg in names:
        if not has_resource("packages", pkg):
            raise InterfaceLookupError(f"Unknown package '{pkg}'")
        try:
            content, _ = get_resource("rosidl_interfaces", pkg)
        except LookupError:
            continue
        found = set()
        for entry in content.splitlines():
            stem, _, ext = entry.rpartition(".")
            kind = stem.split("/", 1)[0]
            if "_" not in entry and kind in kinds and ext in ("idl", kind):
                found.add(stem)
        if found:
            out[pkg] = sorted(found)
    return out


def interface_path(name: str) -> str:
    """The definition file of ``pkg/kind/Name`` (rosidl_runtime_py.get_interface_path: the
    ``.<kind>`` file, else the ``.idl``)."""
    parts = name.split("/")
    if len(parts) < 2:
        raise InterfaceLookupError(f"Invalid name '{name}'. Expected at least two parts separated by '/'")
    if not all(parts):
        raise InterfaceLookupError(f"Invalid name '{name}'. Must not contain empty parts")
    if ".." in parts:
        raise InterfaceLookupError(f"Invalid name '{name}'. Must not contain '..'")
    prefix = has_resource("packages", parts[0])
    if not prefix:
        raise InterfaceLookupError(f"Unknown package '{parts[0]}'")
    path = os.path.join(prefix, "share", name)
    if "." not in parts[-1]:
        if os.path.exists(f"{path}.{parts[-2]}"):
            return f"{path}.{parts[-2]}"
        path += ".idl"
    if not os.path.exists(path):
        raise InterfaceLookupError(f"Could not find the interface '{path}'")
    return path


class DefinitionLine:
    """One line of an interface file, and what ros2cli's show asks of it: is it a comment, does
    it end in one, which message type does its field use (``pkg/msg/Name``, None for a primitive,
    a constant or no field)."""

    def __init__(self, package: str, text: str):
        self.text = text
        stripped = text.strip()
        self.is_comment = stripped.startswith("#")
        code, self.trailing_comment = self.text, None
        if not self.is_comment and text != SEPARATOR:
            cut = _comment_start(text)
            if cut is not None:
                code, self.trailing_comment = text[:cut], text[cut + 1:]
        self.code = code.strip()
        self.nested_type = None if self.is_comment or text == SEPARATOR else _field_type(package, self.code)

    def shown(self, comments: bool) -> str | None:
        """The line as show prints it (None: left out)."""
        if comments:
            return self.text
        if not self.text or self.is_comment:
            return None
        return self.code if self.trailing_comment is not None else self.text


def _comment_start(text: str) -> int | None:
    """Where the comment of a field or constant line starts (a ``#`` outside quotes)."""
    quote = None
    for i, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#":
            return i
    return None


def _field_type(package: str, code: str) -> str | None:
    """``pkg/msg/Name`` of the message type a field line uses; None for a constant, a primitive
    or a line without a field."""
    tokens = code.split()
    if len(tokens) < 2 or _CONSTANT.match(code):
        return None
    base = re.sub(r"\[.*$", "", tokens[0])
    base = re.sub(r"<=\d+$", "", base)
    if base in PRIMITIVES:
        return None
    if "/" in base:
        pkg, _, name = base.partition("/")
        name = name.split("/")[-1]
    elif base == "Header":
        pkg, name = "std_msgs", "Header"
    else:
        pkg, name = package, base
    return f"{pkg}/msg/{name}" if _TYPE_NAME.match(pkg) and _TYPE_NAME.match(name) else None


def definition_lines(name: str) -> list[DefinitionLine]:
    """The lines of ``pkg/kind/Name``'s definition file."""
    parts = name.split("/")
    if len(parts) != 3:
        raise InterfaceLookupError(f"Invalid name '{name}'. Expected three parts separated by '/'")
    path = interface_path(name)
    try:
        with open(path, encoding="utf-8") as fh:
            return [DefinitionLine(parts[0], line.rstrip()) for line in fh]
    except (OSError, UnicodeDecodeError) as exc:
        raise InterfaceLookupError(f"cannot read '{path}': {exc}") from None


def show_lines(name: str, comments: bool = True, nested_comments: bool = False, indent: int = 0,
               _depth: int = 0) -> list[str]:
    """What ``ros2 interface show NAME`` prints, line by line: each nested message type's
    definition under its field, one tab deeper, with ``nested_comments`` deciding its comments."""
    if _depth > 32:
        raise InterfaceLookupError(f"'{name}': nesting deeper than 32 levels")
    out = []
    for line in definition_lines(name):
        text = line.shown(comments)
        if text is not None:
            out.append("\t" * indent + text if text else "")
        if line.nested_type:
            out += show_lines(line.nested_type, nested_comments, nested_comments, indent + 1, _depth + 1)
    return out


ACTION_PARTS = ("Goal", "Result", "Feedback")         # the sections of an .action file, in order


def _action_part(name: str) -> tuple[str, list]:
    """(text, nested types) of ``pkg/action/Name_Goal|Result|Feedback|FeedbackMessage``, the
    message types rosidl makes of an action (only the .action file is installed for them): a
    section of the file, or, for the feedback topic's FeedbackMessage, its two fields."""
    pkg, _, short = name.split("/")
    base, _, part = short.rpartition("_")
    if part == "FeedbackMessage":
        feedback = f"{pkg}/action/{base}_Feedback"
        return (f"unique_identifier_msgs/UUID goal_id\n{schema_name(feedback).replace('/action/', '/')} feedback",
                ["unique_identifier_msgs/msg/UUID", feedback])
    if part not in ACTION_PARTS:
        raise InterfaceLookupError(f"'{name}' is not a message type of an action")
    sections = [[]]
    for line in definition_lines(f"{pkg}/action/{base}"):
        if line.text == SEPARATOR:
            sections.append([])
        else:
            sections[-1].append(line)
    if len(sections) != 3:
        raise InterfaceLookupError(f"'{pkg}/action/{base}' has {len(sections)} sections, not 3")
    section = sections[ACTION_PARTS.index(part)]
    return "\n".join(line.text for line in section), [line.nested_type for line in section if line.nested_type]


def _message_part(name: str) -> tuple[str, list]:
    """(text, nested types) of the message type ``name`` (pkg/msg/Name, or one of an action's)."""
    if name.split("/")[1:2] == ["action"]:
        return _action_part(name)
    lines = definition_lines(name)
    if not interface_path(name).endswith(".msg"):
        raise InterfaceLookupError(f"'{name}' has no .msg file")
    return "\n".join(line.text for line in lines), [line.nested_type for line in lines if line.nested_type]


def schema_name(type_name: str) -> str:
    """The name a schema gives ``type_name``: itself, but an action's message types without the
    ``_`` rosidl puts before Goal/Result/Feedback/FeedbackMessage (``RunTrials_Feedback`` ->
    ``RunTrialsFeedback``): the parsers of ros2msg text (rosidl_adapter's, in mcap-ros2-support)
    refuse a message name with ``_``."""
    pkg, kind, short = type_name.split("/")
    base, _, part = short.rpartition("_")
    if kind == "action" and part in ACTION_PARTS + ("FeedbackMessage",):
        short = base + part
    return f"{pkg}/{kind}/{short}"


def message_definition(type_name: str) -> str:
    """The ros2msg text of the message type ``type_name`` (``pkg/msg/Name``, or an action's
    ``pkg/action/Name_Feedback``, ``_FeedbackMessage``, ``_Goal``, ``_Result``, named as
    :func:`schema_name` names them): its definition, then for each message type it uses (directly
    or through another, each once, in order of first use) a line of 80 ``=``, a line ``MSG:
    pkg/Name`` and that type's definition (the layout rosbag2 stores and Foxglove reads)."""
    order, texts = [], {}

    def visit(name: str, depth: int) -> None:
        if name in texts:
            return
        if depth > 32:
            raise InterfaceLookupError(f"'{type_name}': nesting deeper than 32 levels")
        texts[name], nested = _message_part(name)
        order.append(name)
        for inner in nested:
            visit(inner, depth + 1)

    visit(type_name, 0)
    parts = [texts[type_name]]
    for name in order[1:]:
        pkg, _, short = schema_name(name).split("/")
        parts.append(f"{SCHEMA_DELIMITER}\nMSG: {pkg}/{short}\n{texts[name]}")
    return "\n".join(parts) + "\n"

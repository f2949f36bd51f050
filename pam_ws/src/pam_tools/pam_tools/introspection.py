"""Messages as data, without ROS: the pieces `pam_topic` is made of.

* :func:`import_message_type` turns ``pkg/msg/Type`` (what the graph reports) into the class,
  :func:`import_service_type` ``pkg/srv/Type``, :func:`import_action_type` ``pkg/action/Type``;
* :func:`message_to_dict` walks any generated message through ``get_fields_and_field_types()``
  (fields in .msg order) into plain Python values, which :func:`to_yaml` prints the way
  ``ros2 topic echo`` does; :func:`select_field` is ``--field a.b``;
* :func:`fill_message` does the reverse for ``pam_topic pub`` (values from YAML);
* :func:`period_statistics` is what ``pam_topic hz`` reports from arrival times.

``rosidl_runtime_py`` (what ros2cli uses) is not installable here; this is the same idea, small.
"""
from __future__ import annotations

import array
import importlib
import re

import numpy as np
import yaml

from pam_core.params import quote

TYPE_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(?:(msg|srv|action)/)?([A-Z][A-Za-z0-9_]*)$")
FLOAT_TYPES = {"float", "double", "long double", "float32", "float64"}
INT_TYPES = {"char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
             "short", "unsigned short", "long", "unsigned long", "long long", "unsigned long long"}
DEFAULT_TRUNCATE_LENGTH = 128


def import_message_type(type_name: str):
    """The message class of ``pkg/msg/Type`` (or ``pkg/Type``)."""
    return _import_interface(type_name, "msg")


def import_service_type(type_name: str):
    """The service class of ``pkg/srv/Type`` (or ``pkg/Type``): ``.Request``, ``.Response``."""
    return _import_interface(type_name, "srv")


def import_action_type(type_name: str):
    """The action class of ``pkg/action/Type`` (or ``pkg/Type``): ``.Goal``, ``.Result``, ``.Feedback``."""
    return _import_interface(type_name, "action")


def _import_interface(type_name: str, kind: str):
    what = {"msg": "message", "srv": "service", "action": "action"}[kind]
    m = TYPE_RE.match(type_name.strip())
    if not m or m.group(2) not in (None, kind):
        raise ValueError(f"{type_name!r} is not a {what} type (expected pkg/{kind}/Type)")
    pkg, _, name = m.groups()
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
    except ImportError as exc:
        raise ValueError(f"{what} package {pkg!r} is not installed ({exc})") from exc
    cls = getattr(module, name, None)
    part = {"msg": None, "srv": "Request", "action": "Goal"}[kind]
    ok = is_message_class(cls if part is None else getattr(cls, part, None))
    if cls is None or not ok:
        raise ValueError(f"{pkg}/{kind} has no {what} {name!r}")
    return cls


def is_message_class(cls) -> bool:
    return isinstance(cls, type) and hasattr(cls, "get_fields_and_field_types")


def is_message(value) -> bool:
    return is_message_class(type(value))


def type_name_of(msg_or_cls) -> str:
    """``pkg/msg/Type`` of a message or message class (``pkg/srv/Type_Request`` of a request)."""
    cls = msg_or_cls if isinstance(msg_or_cls, type) else type(msg_or_cls)
    pkg, kind = (cls.__module__.split(".") + ["msg"])[:2]          # pkg.msg._x or pkg.srv._x
    return f"{pkg}/{kind}/{cls.__name__}"


def message_to_dict(msg, truncate_length: int | None = DEFAULT_TRUNCATE_LENGTH, no_arr: bool = False,
                    no_str: bool = False) -> dict:
    """Field name -> plain value (dict for a nested message, list for arrays), in .msg order."""
    return {name: to_plain(getattr(msg, name), truncate_length, no_arr, no_str)
            for name in type(msg).get_fields_and_field_types()}


def to_plain(value, truncate_length: int | None = DEFAULT_TRUNCATE_LENGTH, no_arr: bool = False,
             no_str: bool = False):
    """A field value as plain Python: messages -> dict, arrays -> list, numpy scalars -> numbers.

    ``truncate_length`` cuts longer strings and arrays (with a trailing ``'...'``, as ros2 topic
    echo does); ``no_arr`` / ``no_str`` replace arrays / strings by a placeholder."""
    if is_message(value):
        return message_to_dict(value, truncate_length, no_arr, no_str)
    if isinstance(value, str):
        if no_str:
            return "<string length: <%d>>" % len(value)
        if truncate_length is not None and len(value) > truncate_length:
            return value[:truncate_length] + "..."
        return value
    if isinstance(value, (bytes, bytearray, array.array, np.ndarray, list, tuple)):
        seq = list(value) if not isinstance(value, np.ndarray) else value.tolist()
        if no_arr:
            return "<sequence type: %s, length: %d>" % (_element_kind(value), len(seq))
        cut = truncate_length is not None and len(seq) > truncate_length
        out = [to_plain(v, truncate_length, no_arr, no_str) for v in (seq[:truncate_length] if cut else seq)]
        return out + ["..."] if cut else out
    if isinstance(value, np.generic):
        return value.item()
    return value


def _element_kind(value) -> str:
    if isinstance(value, array.array):
        return {"d": "double", "f": "float", "b": "int8", "B": "uint8", "h": "int16", "H": "uint16",
                "i": "int32", "I": "uint32", "l": "int64", "L": "uint64", "q": "int64",
                "Q": "uint64"}.get(value.typecode, value.typecode)
    if isinstance(value, np.ndarray):
        return str(value.dtype)
    if isinstance(value, (bytes, bytearray)):
        return "octet"
    if not len(value):
        return "unknown"
    return {"str": "string", "float": "double", "int": "int64", "bool": "boolean"}.get(
        type(value[0]).__name__, type(value[0]).__name__)


def select_field(msg, path: str | None):
    """``msg.a.b`` for ``path = "a.b"`` (None or "" = the message itself); list indices allowed."""
    if not path:
        return msg
    value = msg
    for part in path.split("."):
        if is_message(value):
            fields = type(value).get_fields_and_field_types()
            if part not in fields:
                raise KeyError(f"field {part!r} of {path!r} is not in {type_name_of(value)} "
                               f"(fields: {', '.join(fields)})")
            value = getattr(value, part)
        elif part.isdigit() and hasattr(value, "__getitem__"):
            try:
                value = value[int(part)]
            except IndexError as exc:
                raise KeyError(f"index {part} of {path!r} out of range (length {len(value)})") from exc
        else:
            raise KeyError(f"{path!r}: {part!r} selects into a {type(value).__name__}, not a message")
    return value


def to_yaml(value, flow_style: bool = False) -> str:
    """One message (or field value) as YAML text, without a document end marker."""
    text = yaml.safe_dump(value, default_flow_style=flow_style, sort_keys=False, allow_unicode=True,
                          width=2 ** 31 - 1)
    if text.endswith("\n...\n"):
        text = text[:-4]
    return text


# -- YAML -> message (pam_topic pub) ------------------------------------------------------------

def _split_type(type_str: str):
    """('sequence'|'array'|None, base type) of a field type string such as 'sequence<double>',
    'double[9]', 'sequence<geometry_msgs/Point, 5>', 'string<=10'."""
    m = re.match(r"^sequence<(.+?)(?:,\s*\d+)?>$", type_str)
    if m:
        return "sequence", m.group(1)
    m = re.match(r"^(.+)\[\d+\]$", type_str)
    if m:
        return "array", m.group(1)
    return None, type_str


def _convert(base: str, value, where: str):
    base = re.sub(r"<=\d+$", "", base)
    if "/" in base:
        pkg, name = base.split("/")[0], base.split("/")[-1]
        return fill_message(import_message_type(f"{pkg}/msg/{name}"), value, where)
    if base in INT_TYPES and isinstance(value, float) and not value.is_integer():
        raise ValueError(f"{where}: {quote(value)} is not an integer (field type {base})")
    if base == "boolean" and not isinstance(value, bool):
        raise ValueError(f"{where}: {quote(value)} is not true/false (field type {base})")
    try:
        if base in FLOAT_TYPES:
            return float(value)
        if base in INT_TYPES:
            return int(value)
        if base == "boolean":
            return value
        if base in ("string", "wstring"):
            return str(value)
        if base == "octet":
            return bytes([int(value)])
    except (TypeError, ValueError, OverflowError) as exc:       # its text may hold the whole value
        raise ValueError(f"{where}: {quote(value)} is not a {base} ({type(exc).__name__})") from None
    raise ValueError(f"{where}: unsupported field type {base!r}")


def fill_message(cls, values, where: str | None = None):
    """A ``cls`` message with the fields given in the mapping ``values`` (others at default)."""
    where = where or type_name_of(cls)
    msg = cls()
    if values is None:
        return msg
    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected a mapping of fields, got {quote(values)}")
    fields = cls.get_fields_and_field_types()
    for name, value in values.items():
        if name not in fields:
            raise ValueError(f"{where}: no field {quote(name)} (fields: {', '.join(fields) or 'none'})")
        kind, base = _split_type(fields[name])
        at = f"{where}.{name}"
        try:
            if kind is None:
                setattr(msg, name, _convert(base, value, at))
            else:
                if not isinstance(value, (list, tuple)):
                    raise ValueError(f"{at}: expected a list, got {quote(value)}")
                setattr(msg, name, [_convert(base, v, f"{at}[{i}]") for i, v in enumerate(value)])
        except (AssertionError, TypeError) as exc:
            raise ValueError(f"{at}: {quote(value)} refused ({quote(str(exc))})") from None
    return msg


# -- rate ----------------------------------------------------------------------------------

def period_statistics(arrivals_ns) -> dict | None:
    """Rate and timing of a stream from its arrival times (ns, increasing).

    rate = 1 / mean period; min, max, std of the periods (s); jitter p99 = 99th percentile of
    |period - mean period| (s). None with fewer than two arrivals."""
    t = np.asarray(arrivals_ns, dtype=np.int64)
    if t.size < 2:
        return None
    periods = np.diff(t) * 1e-9
    mean = float(periods.mean())
    return {"rate": 1.0 / mean if mean > 0 else float("inf"), "mean": mean, "min": float(periods.min()),
            "max": float(periods.max()), "std": float(periods.std()),
            "jitter_p99": float(np.percentile(np.abs(periods - mean), 99)), "window": int(t.size)}

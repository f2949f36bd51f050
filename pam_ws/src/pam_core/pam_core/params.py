"""One tunable value and its check: what the controllers list in their tables, the configuration
sections declare (pam_core.sections) and the nodes declare as ROS parameters (with the same
range).  No rclpy here (pam_ros.params turns a table into declared, validated ROS parameters)."""
from __future__ import annotations

import itertools
import math
import reprlib
from dataclasses import dataclass

QUOTE_LIMIT = 60    # characters of a value shown in an error message


class _BoundedRepr(reprlib.Repr):
    """repr, bounded in the work it does: big containers and deep nesting are cut before they are
    formatted, a long string in them is shown by its first characters and its length, an int too
    long for str() by its size."""

    def __init__(self, limit: int):
        super().__init__()
        self.maxlevel = 3
        self.maxtuple = self.maxlist = self.maxarray = self.maxdict = self.maxset = self.maxfrozenset = \
            self.maxdeque = max(1, limit // 4)
        self.maxstring = max(8, limit // 3)
        self.maxlong = self.maxother = limit + 10

    def repr_str(self, x, level):
        if len(x) <= self.maxstring:
            return repr(x)
        return f"{x[:self.maxstring]!r}... ({len(x)} characters)"

    def repr_dict(self, x, level):          # in the dict's own order, as repr
        if not x:
            return "{}"
        if level <= 0:
            return "{...}"
        shown = [f"{self.repr1(k, level - 1)}: {self.repr1(v, level - 1)}"
                 for k, v in itertools.islice(x.items(), self.maxdict)]
        return "{" + ", ".join(shown + ["..."] * (len(x) > self.maxdict)) + "}"

    def repr_int(self, x, level):
        try:
            return repr(x)          # whole: quote() keeps its first digits
        except ValueError:          # over sys.get_int_max_str_digits()
            return f"<an int of {x.bit_length()} bits>"


def quote(value, limit: int = QUOTE_LIMIT) -> str:
    """``repr(value)`` for an error message, cut to a prefix: a string or bytes of more than
    ``limit`` characters as the repr of its first ``limit``, '...' and its length; any other value
    whose repr is longer than ``limit`` as that repr's first ``limit`` characters, '...' and its
    number of items (digits of an int).  The work is bounded too: a 10 MB string is not copied whole."""
    if isinstance(value, (str, bytes)):
        if len(value) <= limit:
            return repr(value)
        unit = "characters" if isinstance(value, str) else "bytes"
        return f"{value[:limit]!r}... ({len(value)} {unit})"
    text = _BoundedRepr(limit).repr(value)
    if len(text) <= limit:
        return text
    if isinstance(value, int):
        size = f" ({len(text)} digits)"
    else:
        try:
            size = f" ({len(value)} item{'' if len(value) == 1 else 's'})"
        except TypeError:
            size = ""
    return f"{text[:limit]}...{size}"


@dataclass(frozen=True)
class ParamSpec:
    """One tunable value: what the nodes declare as a ROS parameter (with its range)."""

    name: str
    default: object
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple = ()
    learning: bool = True   # part of what the learned memory depends on
    read_only: bool = False  # as a ROS parameter: fixed once the node is up

    def check(self, value):
        """The value (an int for an integer parameter), or ValueError saying why it is refused."""
        if self.choices:
            if value not in self.choices:
                raise ValueError(f"{self.name}={quote(value)}: must be one of {list(self.choices)}")
            return value
        if isinstance(self.default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{self.name}={quote(value)}: must be true or false")
            return value
        if isinstance(self.default, str):
            if not isinstance(value, str):
                raise ValueError(f"{self.name}={quote(value)}: must be a string")
            return value
        if isinstance(value, bool):
            raise ValueError(f"{self.name}={quote(value)}: must be a number")
        try:
            number = float(value)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{self.name}={quote(value)}: must be a number") from None
        if isinstance(self.default, int):
            if not number.is_integer():
                raise ValueError(f"{self.name}={quote(value)}: must be an integer")
            value = int(number)
        else:
            value = number
        if not math.isfinite(value):
            raise ValueError(f"{self.name}={quote(value)}: must be finite")
        if self.low is not None and value < self.low:
            raise ValueError(f"{self.name}={value}: below the allowed range [{self.low}, {self.high}]")
        if self.high is not None and value > self.high:
            raise ValueError(f"{self.name}={value}: above the allowed range [{self.low}, {self.high}]")
        return value

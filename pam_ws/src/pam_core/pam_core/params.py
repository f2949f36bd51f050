"""One tunable value and its check: what the controllers list in their tables, the configuration
sections declare (pam_core.sections) and the nodes declare as ROS parameters (with the same
range).  No rclpy here (pam_ros.params turns a table into declared, validated ROS parameters)."""
from __future__ import annotations

import math
from dataclasses import dataclass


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
                raise ValueError(f"{self.name}={value!r}: must be one of {list(self.choices)}")
            return value
        if isinstance(self.default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{self.name}={value!r}: must be true or false")
            return value
        if isinstance(self.default, str):
            if not isinstance(value, str):
                raise ValueError(f"{self.name}={value!r}: must be a string")
            return value
        if isinstance(value, bool):
            raise ValueError(f"{self.name}={value!r}: must be a number")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{self.name}={value!r}: must be a number") from None
        if isinstance(self.default, int):
            if not number.is_integer():
                raise ValueError(f"{self.name}={value!r}: must be an integer")
            value = int(number)
        else:
            value = number
        if not math.isfinite(value):
            raise ValueError(f"{self.name}={value!r}: must be finite")
        if self.low is not None and value < self.low:
            raise ValueError(f"{self.name}={value}: below the allowed range [{self.low}, {self.high}]")
        if self.high is not None and value > self.high:
            raise ValueError(f"{self.name}={value}: above the allowed range [{self.low}, {self.high}]")
        return value

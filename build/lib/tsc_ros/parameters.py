"""What a node's parameters are, as plain data: one `Param` per parameter (its type from the
default, description, range or choices, live or read at start-up) and the one check of a value.

The ROS nodes declare their tables with typed descriptors (`tsc_ros.ros_params`); command lines
that hand values to a node check their options against the same entries, so every range is
written once. Imports neither ROS nor SUMO.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

RESTART = "read at start-up; change it by restarting the node"


class ParameterError(ValueError):
    """A parameter value a node cannot take (the message names the parameter)."""


@dataclass(frozen=True)
class Param:
    """One parameter: its default fixes the type (bool, int, float, str or a list of str)."""

    name: str
    default: Any
    description: str
    lo: float | None = None          # inclusive lower bound, exclusive with lo_open
    hi: float | None = None          # inclusive upper bound
    lo_open: bool = False
    choices: tuple[str, ...] = ()
    live: bool = False               # applied while running; else read-only

    @property
    def kind(self) -> type:
        return list if isinstance(self.default, list) else type(self.default)

    def range_text(self) -> str:
        if self.choices:
            return " | ".join(self.choices)
        if self.lo is None and self.hi is None:
            return ""
        low = "" if self.lo is None else f"{'>' if self.lo_open else '>='} {self.lo:g}"
        high = "" if self.hi is None else f"<= {self.hi:g}"
        return ", ".join(t for t in (low, high) if t)

    def check(self, value: Any, label: str | None = None) -> Any:
        """The value converted to this parameter's type; ParameterError when it is wrong, naming
        `label` (a command-line option giving this parameter) or else the parameter."""
        def fail(why: str):
            raise ParameterError(f"{label or 'parameter ' + self.name}={value!r}: {why}")

        kind = self.kind
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                fail("expected a number")
            value = float(value)
            if not math.isfinite(value):
                fail("must be finite")
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                fail("expected an integer")
        elif kind is list:
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                fail("expected a list of strings")
            value = list(value)
        elif not isinstance(value, kind):
            fail(f"expected a {kind.__name__}")
        if self.choices and value not in self.choices:
            fail(f"expected one of {', '.join(self.choices)}")
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            fail(f"must be {self.range_text()}")
        if self.hi is not None and value > self.hi:
            fail(f"must be {self.range_text()}")
        return value


def param(table: tuple[Param, ...], name: str) -> Param:
    """The entry `name` of `table`."""
    return next(p for p in table if p.name == name)

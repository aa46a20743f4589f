"""ROS parameters of the nodes, declared from one table each: typed descriptors with a
description and a range, read-only where a change needs a restart, checked the same way at
start-up and on `ros2 param set`.

A number parameter takes an integer where it expects a float (`-p sim_timeout_s:=3`,
`ros2 param set ... stale_after_s 3`) and keeps it as the double it is declared as (what
`ros2 param get` and `dump` show): an integer given at start-up is converted before the
parameter is declared, one given later by the node's pre-set callback. Any other wrong type or
value is a `ParameterError` naming the parameter (a node exits 2 on one at start-up). Live
parameters are applied by the node's callback (`add_live_callback`); a read-only one is refused
by rclpy ("Trying to set a read-only parameter"; its description says why), a restart-only
string array (declared writable so that its empty default can be set) by the callback.

Imports rclpy only: the controller node uses it where SUMO is not installed.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter

from .parameters import RESTART, Param, ParameterError

_INT_LIMIT = 2 ** 62


def descriptor(p: Param) -> ParameterDescriptor:
    """The typed ROS descriptor of `p`: description, range, read-only unless live."""
    text = p.description + ("" if p.live else f" ({RESTART})")
    d = ParameterDescriptor(description=text, read_only=not p.live and p.kind is not list,
                            additional_constraints=p.range_text())
    if p.kind is float:
        d.type = ParameterType.PARAMETER_DOUBLE
        d.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if p.lo is None else float(p.lo),
            to_value=math.inf if p.hi is None else float(p.hi))]
    elif p.kind is int:
        d.type = ParameterType.PARAMETER_INTEGER
        d.integer_range = [IntegerRange(from_value=-_INT_LIMIT if p.lo is None else int(p.lo),
                                        to_value=_INT_LIMIT if p.hi is None else int(p.hi), step=1)]
    elif p.kind is list:
        d.type = ParameterType.PARAMETER_STRING_ARRAY
    return d


def declare(node, params: Sequence[Param]) -> dict[str, Any]:
    """Declare every parameter of `params` on `node`; returns the checked values by name."""
    values = {}
    for p in params:
        try:
            if p.kind is list:
                # an empty default would be typed a byte array: declare the type, then set []
                parameter = node.declare_parameter(p.name, Parameter.Type.STRING_ARRAY, descriptor(p))
                if parameter.type_ == Parameter.Type.NOT_SET:
                    node.set_parameters([Parameter(p.name, Parameter.Type.STRING_ARRAY, list(p.default))])
                    parameter = node.get_parameter(p.name)
            elif p.kind is float:
                # whatever was given (an integer too) is read first, checked and converted, then
                # the parameter is declared with its type and range and that value
                probe = node.declare_parameter(p.name, p.default, ParameterDescriptor(dynamic_typing=True))
                value = p.check(probe.value)
                node.undeclare_parameter(p.name)
                parameter = node.declare_parameter(p.name, value, descriptor(p), ignore_override=True)
            else:
                parameter = node.declare_parameter(p.name, p.default, descriptor(p))
        except ParameterException as error:
            raise ParameterError(f"parameter {p.name}: {error}") from None
        values[p.name] = p.check(parameter.value)
    return values


def add_live_callback(node, params: Sequence[Param], apply: Callable[[Mapping[str, Any]], None]) -> None:
    """Check every set of a parameter of `params` and hand the live ones to `apply` (which may
    refuse with a ParameterError); refuse a restart-only one with the reason."""
    table = {p.name: p for p in params}
    floats = {p.name for p in params if p.kind is float}

    def as_declared(parameters: list[Parameter]) -> list[Parameter]:
        """An integer set on a float parameter becomes the double it is declared as."""
        return [Parameter(q.name, Parameter.Type.DOUBLE, float(q.value))
                if q.name in floats and q.type_ == Parameter.Type.INTEGER else q for q in parameters]

    def on_set(parameters: list[Parameter]) -> SetParametersResult:
        changes = {}
        for parameter in parameters:
            p = table.get(parameter.name)
            if p is None:
                continue                 # rclpy's own (use_sim_time)
            if not p.live:
                return SetParametersResult(successful=False, reason=f"{p.name} is {RESTART}")
            try:
                changes[p.name] = p.check(parameter.value)
            except ParameterError as error:
                return SetParametersResult(successful=False, reason=str(error))
        if changes:
            try:
                apply(changes)
            except ParameterError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    node.add_pre_set_parameters_callback(as_declared)
    node.add_on_set_parameters_callback(on_set)

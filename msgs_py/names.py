"""ROS names of intersections: what `/<name>/detectors` and `/<name>/green_plan` are called.

SUMO traffic-light ids are free text (OSM imports give all-digit ids such as `25663423`, clusters
give `cluster_1_2`, hand-made nets anything), ROS namespace tokens are not. The mapping is a pure
function of the id, so every process derives the same topics without being told.
"""
from __future__ import annotations

import re

ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def ros_name(ident: str) -> str:
    """The ROS namespace token of intersection `ident`: the id itself when ROS accepts it
    (letters, digits, underscores, not starting with a digit), else `tl_` followed by the id with
    every other character replaced by `_` (OSM's numeric id `25663423` -> `tl_25663423`,
    `cluster_1#2` -> `tl_cluster_1_2`). Two ids that map to one name are a config error."""
    if ROS_TOKEN.match(ident):
        return ident
    return "tl_" + re.sub(r"[^A-Za-z0-9_]", "_", ident)


def _namespace(intersection: str) -> str:
    """`/<ros name>` of an intersection id (`msgs_py.names.ros_name`)."""
    if not isinstance(intersection, str) or not intersection:
        raise ValueError(f"intersection id {intersection!r}: must be a non-empty string")
    return f"/{ros_name(intersection)}"


def detectors_topic(intersection: str) -> str:
    """``/<intersection>/detectors``: the sim node's DetectorFrame of that intersection."""
    return f"{_namespace(intersection)}/detectors"


def green_plan_topic(intersection: str) -> str:
    """``/<intersection>/green_plan``: the controller's GreenPlan for that intersection."""
    return f"{_namespace(intersection)}/green_plan"


def plan_taken_topic(intersection: str) -> str:
    """``/<intersection>/plan_taken``: the plans the sim node's signal executor took (the sim
    node republishes each one's bytes), so a recording says what ran."""
    return f"{_namespace(intersection)}/plan_taken"

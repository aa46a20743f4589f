"""ROS names of intersections: what `/<name>/detectors` and `/<name>/green_plan` are called.

A run may live in a namespace of its own (`bringup --namespace /corridor_a`): its intersections'
topics are then `/corridor_a/<name>/detectors` and so on, so two runs share a domain side by side
(REP 135). The global topics `/clock` and `/diagnostics` stay absolute in the code and are remapped
into the run's namespace by whoever starts its processes (`-r /clock:=/corridor_a/clock`), as ROS
does for simulated time.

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


def check_namespace(namespace: str, where: str = "namespace") -> str:
    """`namespace` when it is a ROS namespace (`/` or `/a/b`, tokens as `ros_name` makes them),
    without a trailing slash (but `/`); ValueError naming `where` and the value otherwise."""
    if not isinstance(namespace, str) or not namespace.startswith("/"):
        raise ValueError(f"{where} {namespace!r}: expected an absolute ROS namespace such as /corridor_a")
    tokens = namespace.strip("/").split("/") if namespace.strip("/") else []
    if any(not ROS_TOKEN.match(t) for t in tokens) or "//" in namespace:
        raise ValueError(f"{where} {namespace!r}: each part must be letters, digits and underscores, "
                         "not starting with a digit")
    return "/" + "/".join(tokens)


def under(namespace: str, name: str) -> str:
    """The relative `name` (`int3/detectors`) resolved in `namespace` (`/` or `/corridor_a`)."""
    return f"{namespace.rstrip('/')}/{name}"


def parent_namespace(node_namespace: str) -> str:
    """The namespace of a run, from the namespace of one of its intersection's nodes (a
    controller or a bridge, `<run namespace>/<intersection>`): `/int3` -> `/`, `/a/int3` -> `/a`."""
    head = node_namespace.rstrip("/").rpartition("/")[0]
    return head or "/"


def _namespace(intersection: str, namespace: str) -> str:
    """`<namespace>/<ros name>` of an intersection id (`msgs_py.names.ros_name`)."""
    if not isinstance(intersection, str) or not intersection:
        raise ValueError(f"intersection id {intersection!r}: must be a non-empty string")
    return under(namespace, ros_name(intersection))


def detectors_topic(intersection: str, namespace: str = "/") -> str:
    """``<namespace>/<intersection>/detectors``: the sim node's DetectorFrame of that intersection
    (``/int3/detectors`` in the root namespace)."""
    return f"{_namespace(intersection, namespace)}/detectors"


def green_plan_topic(intersection: str, namespace: str = "/") -> str:
    """``<namespace>/<intersection>/green_plan``: the controller's GreenPlan for that intersection."""
    return f"{_namespace(intersection, namespace)}/green_plan"


def plan_taken_topic(intersection: str, namespace: str = "/") -> str:
    """``<namespace>/<intersection>/plan_taken``: the plans the sim node's signal executor took
    (the sim node republishes each one's bytes), so a recording says what ran."""
    return f"{_namespace(intersection, namespace)}/plan_taken"


def plan_rejected_topic(intersection: str, namespace: str = "/") -> str:
    """``<namespace>/<intersection>/plan_rejected``: each plan the executor of that intersection
    (the sim node, or its field bridge) refused, with the kind and the reason, so a recording
    says what was refused and why."""
    return f"{_namespace(intersection, namespace)}/plan_rejected"


def metrics_topic(namespace: str = "/") -> str:
    """``<namespace>/network/metrics``: the sim node's running network metrics."""
    return under(namespace, "network/metrics")

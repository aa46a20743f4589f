"""Driving managed nodes through their lifecycle: what bringup does to its controllers.

The controllers are managed nodes (tsc_ros.controller); this module talks to them over the
standard lifecycle_msgs services (`<node>/get_state`, `<node>/change_state`), the same ones
`ros2 lifecycle get|set` uses. `ManagedNode` brings one node to active and, at the end, to
finalized, without blocking: its `step()` is called from a loop that also spins the manager's
node, so bringup can watch its processes while the transitions run.

Bringing up is a reconciliation, not a fixed sequence: the node's state is asked for, then the
one transition that leads from it towards active is requested (configure from unconfigured,
activate from inactive), and the state is asked again. A request that gets no answer within
REQUEST_TIMEOUT_S, a get_state within GET_STATE_TIMEOUT_S (a node restarted under the same
name, whose predecessor's service is still in the graph), is dropped and the state asked again. A configure or activate the node refuses
is final: the node logged why, and asking again would only repeat it.
"""
from __future__ import annotations

import time

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

REQUEST_TIMEOUT_S = 10.0     # wall s without an answer before a request is dropped and the state asked again
# get_state is answered in milliseconds by a live node and asking again is harmless; a node
# restarted under the same name waited the whole REQUEST_TIMEOUT_S on a question sent to its dead
# predecessor (10.2 s from a SIGKILL to active again at 1x), so get_state is asked again sooner
GET_STATE_TIMEOUT_S = 0.5

TOWARDS_ACTIVE = {"unconfigured": "configure", "inactive": "activate"}


class ManagedNode:
    """One managed node as seen by a lifecycle manager `node` (an rclpy node)."""

    def __init__(self, node, name: str):
        self.name = name                    # fully qualified: /int3/controller
        self._get = node.create_client(GetState, f"{name}/get_state")
        self._change = node.create_client(ChangeState, f"{name}/change_state")
        self.goal: str | None = None        # "active" or "finalized"
        self.state: str | None = None       # its last reported state
        self.error: str | None = None       # why it will not reach the goal
        self._pending = None                # (what, future, sent at)

    def restart(self) -> None:
        """The process was started again: whatever was asked of the previous one is void."""
        self.state, self.error, self._pending = None, None, None

    def bring_up(self) -> None:
        self.goal, self.error, self._pending = "active", None, None

    def shut_down(self) -> None:
        """Request the shutdown transition (valid from every primary state)."""
        self.goal, self._pending = "finalized", None
        if self._change.service_is_ready():
            self._send("shutdown")

    @property
    def reached(self) -> bool:
        return self.goal is not None and self.state == self.goal

    def step(self) -> None:
        """Advance towards the goal without blocking; call it between spins of the manager node."""
        if self.goal is None or self.reached or self.error is not None:
            return
        if self._pending is not None:
            what, future, sent_at = self._pending
            if not future.done():
                if time.monotonic() - sent_at > (GET_STATE_TIMEOUT_S if what == "get_state" else REQUEST_TIMEOUT_S):
                    self._pending = None          # unanswered: ask the state again
                return
            self._pending = None
            self._answered(what, future.result())
            return
        if self.goal == "active" and self._get.service_is_ready():
            self._pending = ("get_state", self._get.call_async(GetState.Request()), time.monotonic())
        elif self.goal == "finalized" and self._change.service_is_ready():
            self._send("shutdown")

    def _send(self, label: str) -> None:
        request = ChangeState.Request(transition=Transition(label=label))
        self._pending = (label, self._change.call_async(request), time.monotonic())

    def _answered(self, what: str, response) -> None:
        if what == "get_state":
            self.state = response.current_state.label
            if self.state == "finalized" and self.goal == "active":
                self.error = "is finalized"
            elif self.state in TOWARDS_ACTIVE:
                self._send(TOWARDS_ACTIVE[self.state])
            return                                # a transition state: asked again next step
        if not response.success:
            self.error = f"refused the {what} transition (its log says why)"
        elif what == "shutdown":
            self.state = "finalized"
        # else the state is asked again

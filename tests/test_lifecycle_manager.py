"""The lifecycle manager's stepping (tsc_ros.lifecycle.ManagedNode), with fake service clients:
a get_state nobody answers (a node restarted under the same name, its dead predecessor's service
still in the graph) is asked again after GET_STATE_TIMEOUT_S, not after REQUEST_TIMEOUT_S, and a
change_state keeps the long timeout."""
import pytest

from tsc_ros import lifecycle
from tsc_ros.lifecycle import GET_STATE_TIMEOUT_S, REQUEST_TIMEOUT_S, ManagedNode

pytestmark = pytest.mark.unit


class Future:
    def __init__(self):
        self.value = None

    def done(self):
        return self.value is not None

    def result(self):
        return self.value


class Client:
    def __init__(self):
        self.sent: list[Future] = []

    def service_is_ready(self):
        return True

    def call_async(self, request):
        self.sent.append(Future())
        return self.sent[-1]


class Manager:
    def create_client(self, kind, name):
        return Client()


class Clock:
    def __init__(self):
        self.now = 100.0

    def monotonic(self):
        return self.now


@pytest.fixture
def clock(monkeypatch):
    fake = Clock()
    monkeypatch.setattr(lifecycle.time, "monotonic", fake.monotonic)
    return fake


def test_an_unanswered_get_state_is_asked_again_soon_and_a_transition_keeps_its_long_timeout(clock):
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import GetState
    node = ManagedNode(Manager(), "/int3/controller")
    node.bring_up()
    node.step()
    assert len(node._get.sent) == 1                       # asked for the state
    clock.now += GET_STATE_TIMEOUT_S / 2
    node.step()
    assert len(node._get.sent) == 1                       # still waiting
    clock.now += GET_STATE_TIMEOUT_S
    node.step()                                           # dropped ...
    node.step()                                           # ... and asked again
    assert len(node._get.sent) == 2
    answer = GetState.Response()
    answer.current_state = State(label="unconfigured")
    node._get.sent[-1].value = answer
    node.step()
    assert len(node._change.sent) == 1                    # configure requested
    clock.now += GET_STATE_TIMEOUT_S * 4
    node.step()
    assert len(node._change.sent) == 1 and len(node._get.sent) == 2     # a transition is not hurried
    clock.now += REQUEST_TIMEOUT_S
    node.step()
    node.step()
    assert len(node._get.sent) == 3                       # then the state is asked again

"""Session-wide pytest setup shared by every test module.

Each section owns one concern; add new fixtures in their own section.
"""
import pytest

from tsc_ros.ros_environment import apply_ros_environment


# ---------------------------------------------------------------------------------------------
# ROS environment: loopback-only DDS on an isolated domain
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="session", autouse=True)
def ros_domain_id() -> int:
    """The domain of this test session, applied to os.environ before any test runs.

    In-process rclpy use then runs on the loopback Fast DDS profile, and subprocesses started
    with tsc_ros.ros_environment.ros_environment() inherit the same domain (via TSC_ROS_DOMAIN_ID).
    """
    return apply_ros_environment()


# ---------------------------------------------------------------------------------------------
# Controller bundles: what the controller nodes start from
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def corridor_bundles(tmp_path_factory):
    """`bundle(policy=None, actuation=None)`: the shipped corridor's controller bundle (its first
    scenario, peak) with that policy and local actuation (None: none, or the policy's), made
    once per session."""
    from rosproc import write_bundle
    made = {}

    def bundle(policy=None, actuation=None):
        key = (str(policy), actuation)
        if key not in made:
            made[key] = write_bundle(tmp_path_factory.mktemp("corridor_bundle"), policy=policy, actuation=actuation)
        return made[key]
    return bundle


@pytest.fixture(scope="session")
def corridor_bundle(corridor_bundles):
    """The corridor's bundle with the shipped policy (and the local actuation it was trained with)."""
    from sim_node.config import DEFAULT_POLICY_DIR
    return corridor_bundles(DEFAULT_POLICY_DIR)

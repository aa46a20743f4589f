"""Session-wide pytest setup shared by every test module.

Each section owns one concern; add new fixtures in their own section.
"""
import pytest

from tsc_ros.rosenv import apply_ros_environment


# ---------------------------------------------------------------------------------------------
# ROS environment: loopback-only DDS on an isolated domain
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="session", autouse=True)
def ros_domain_id() -> int:
    """The domain of this test session, applied to os.environ before any test runs.

    In-process rclpy use then runs on the loopback Fast DDS profile, and subprocesses started
    with tsc_ros.rosenv.ros_environment() inherit the same domain (via TSC_ROS_DOMAIN_ID).
    """
    return apply_ros_environment()

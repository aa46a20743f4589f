"""Session-wide pytest setup shared by every test module.

Each section owns one concern; add new fixtures in their own section.
"""
import os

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
    Isolated: a ROS_DOMAIN_ID exported in the shell (other ROS work) is not joined. The workers of
    a parallel session (pytest -n) derive theirs from their common parent, each in a lane of its
    own, so two workers never share a domain.
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if worker.startswith("gw"):
        lane = (int(worker[2:]), int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
        return apply_ros_environment(isolated=True, lane=lane, pid=os.getppid())
    return apply_ros_environment(isolated=True)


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


# ---------------------------------------------------------------------------------------------
# Tiers: unit (no SUMO, no ROS), sim (SUMO, no ROS), ros (ROS nodes or processes); slow on top
# ---------------------------------------------------------------------------------------------

# Modules of the unit tier say so (pytestmark); a test is of the ros tier when it or one of its
# fixtures takes the session's domain (every test starting ROS processes does) or its module uses
# rclpy itself.
SLOW_MODULES = {"test_wheel_controller", "test_field_loop", "test_benchmark", "test_lockstep_equivalence", "test_fault_grid_load", "test_ray_backend",
                "test_day", "test_experiments_smoke", "test_ppo_learns", "test_learning", "test_train_smoke"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module
        info = getattr(item, "_fixtureinfo", None)
        takes_domain = info is not None and ("ros_domain_id" in info.argnames or any(
            "ros_domain_id" in definition.argnames
            for name, definitions in info.name2fixturedefs.items() if name != "ros_domain_id"
            for definition in definitions))
        if takes_domain or "rclpy" in vars(module):
            item.add_marker(pytest.mark.ros)
        elif item.get_closest_marker("unit") is None:
            item.add_marker(pytest.mark.sim)
        if module.__name__.rsplit(".", 1)[-1] in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)

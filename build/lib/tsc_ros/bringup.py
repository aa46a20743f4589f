"""`python -m tsc_ros.bringup CONFIG`: the whole network on ROS 2 (sim_node.bringup).

The command's name is the project's entry point; the harness it runs belongs to the simulator's
layer. No module imports this one (the import contract in pyproject.toml allows this import alone).
"""
import sys

from sim_node.bringup import main

if __name__ == "__main__":
    sys.exit(main())

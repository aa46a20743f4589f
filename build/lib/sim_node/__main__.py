"""`python -m sim_node --ros-args -p config:=corridor.yaml ...`: the ROS sim node (sim_node.node)."""
import sys

from sim_node.node import main

sys.exit(main())

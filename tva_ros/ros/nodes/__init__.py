"""ROS 2 nodes of tva_ros (source, solver, monitor)."""

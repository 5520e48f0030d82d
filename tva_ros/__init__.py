"""Online crankshaft torsional vibration monitoring on ROS 2 (tva_ros)."""

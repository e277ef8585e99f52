"""par4_ros: software for the Par4 parallel Schoenflies robot (Nabat et al., ICIT 2005).

The modules directly under this package are the pure core (no ROS imports); ROS nodes live in
par4_ros.nodes and are thin rclpy shells over the core.
"""

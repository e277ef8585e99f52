"""CANopen CiA 402 drives of the Par4: protocol, units, simulated drives, bus master, playback.

No ROS imports here; par4_ros.nodes.can_bridge_node is the rclpy shell around DriveMaster.
"""

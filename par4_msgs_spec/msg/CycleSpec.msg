# A pick-and-place cycle: the Adept cycle (default) or an arbitrary pick/place pair.
# Lengths in metres, angles in radians, all in frame par4_base. Zero values mean "configured default"
# for lift_height, clearance_height and length.

uint8 TYPE_ADEPT = 0        # up lift_height, across length, down; then the same way back
uint8 TYPE_PICK_PLACE = 1   # from pick to place and back, leaving and reaching each point vertically

uint8 type
geometry_msgs/Point center  # TYPE_ADEPT: midpoint between the two end points (z of the end points)
float64 length              # TYPE_ADEPT: horizontal distance between the end points (0.305 standard)
float64 direction           # TYPE_ADEPT: direction of the horizontal move in the xy plane, rad from x
geometry_msgs/Pose pick     # TYPE_PICK_PLACE: pick pose (position and yaw)
geometry_msgs/Pose place    # TYPE_PICK_PLACE: place pose
float64 lift_height         # height of the arch above the higher end point (0.025 standard)
float64 clearance_height    # corners rounded above this height over the end points; 0 < c <= lift
float64 rotation            # TYPE_ADEPT: tool yaw change from pick to place (ABB: pi/2)
float64 dwell_time          # s at each end point for the gripper (ABB: 0.035)

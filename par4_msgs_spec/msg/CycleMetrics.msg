# Figures of one executed cycle, published by the trajectory node on cycle_metrics.

std_msgs/Header header
uint32 cycle_index          # 0-based within the goal
float64 cycle_time          # s, measured (start of motion to return at the start point, settled)
float64 planned_cycle_time  # s
float64 peak_speed          # m/s of the tool point (plan)
float64 peak_acceleration   # m/s^2 of the tool point (plan)
float64 peak_jerk           # m/s^3 of the tool point (plan)
float64 max_tracking_error  # rad, max over joints and time of |commanded - measured|
float64 max_tool_tracking_error  # m, tool point from FK of the measured joints against the plan
float64 overshoot           # m, largest excursion past an end point
float64[4] peak_torques     # N.m per motor (dynamic model along the plan)
float64[4] torque_limits    # N.m per motor

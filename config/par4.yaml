# The Par4's geometry, joint limits and dynamics: the one source of truth, loaded both as ROS
# parameters (ros2 run par4_ros <node> --ros-args --params-file par4.yaml) and by the pure core.
# Conventions and the meaning of every symbol: shared/docs/par4-model.md. SI units, radians.
# Defaults are an illustrative Quattro-sized robot; replace them from a real robot's data.
/**:
  ros__parameters:
    joint_names: [joint_0, joint_1, joint_2, joint_3]
    base_frame: par4_base
    tool_frame: par4_tcp
    geometry:
      base_radius: 0.275        # R: centre of the base to each motor pivot
      arm_length: 0.375         # L: pivot to elbow
      forearm_length: 0.825     # l: parallelogram rod length
      forearm_spacing: 0.110    # f: distance between the two rods of a forearm
      plate_rod_length: 0.140   # h: rods joining the two plate halves
      plate_half_width: 0.070   # a: half of B0B1 (and B2B3)
      amplification: 4.0        # rho: tool yaw phi = rho * theta
      max_plate_angle: 0.7853981633974483  # |theta| limit, pi/4 rad: |phi| <= pi
      tool_offset: [0.0, 0.070, 0.0]       # t: TCP = D + t, on half 1 (default the plate centre)
    limits:
      joint_position_min: -0.70   # rad: arm raised above horizontal
      joint_position_max: 1.50    # rad: arm lowered
      joint_velocity_max: 30.0    # rad/s at the arm
      joint_acceleration_max: 2500.0  # rad/s^2 at the arm
      internal_singularity_threshold: 0.10  # minimum normalised D_ijk margin for a usable pose
      jacobian_condition_max: 1000.0        # J_x, J_q condition numbers above this are singular

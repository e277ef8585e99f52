# The trajectory node's planning limits, cycle geometry and tolerances (node `trajectory`; the robot's
# geometry, joint limits and dynamics come from par4.yaml). SI units, radians, frame par4_base.
# Same layout as par4.yaml: a ROS params file and the core's input at once.
/**:
  ros__parameters:
    motion:
      # Tool-point limits for cycles and moves. per_axis false: they bound the magnitudes |v|, |a|, |j|
      # of the tool point (the comparison the paper makes); true: each of x, y, z separately.
      # Defaults: the paper's first experiment (2.5 m/s, 100 m/s^2). The jerk is not given by the
      # paper; 20000 m/s^3 reaches 100 m/s^2 in 5 ms, within what a stiff servo axis follows.
      max_speed: 2.5              # m/s
      max_acceleration: 100.0     # m/s^2
      max_jerk: 20000.0           # m/s^3
      max_yaw_rate: 40.0          # rad/s of the tool yaw phi (plate 10 rad/s with rho = 4)
      max_yaw_acceleration: 2000.0   # rad/s^2
      max_yaw_jerk: 200000.0      # rad/s^3
      per_axis: false
      torque_scaling: true        # slow a plan down to the torque limits instead of refusing it
      max_time_scaling: 4.0       # refuse plans that would need to be slowed down more than this
    cycle:
      # The Adept cycle: from the pick point up lift_height, across length, down to the place point and
      # back. Corners are rounded above clearance_height (0 < clearance <= lift).
      center: [0.0, 0.0, -0.875]  # m, midpoint of the end points (their height)
      length: 0.305               # m
      direction: 0.0              # rad from x in the xy plane
      lift_height: 0.025          # m above the higher end point
      clearance_height: 0.010     # m above the higher end point
      rotation: 0.0               # rad of tool yaw from pick to place (ABB's cycle: 1.5708)
      dwell_time: 0.0             # s at each end for the gripper (ABB's cycle: 0.035)
      touch_and_go: false         # zero velocity but upward acceleration at the end points (no dwell):
                                  # the tool touches and leaves at once, jerk-limited (plan_cycle only)
      max_cycles: 100000          # largest cycle count one run_cycles goal may ask for
    approach:
      # Limits of the straight-line move from wherever the robot rests to a cycle's start point.
      max_speed: 0.5              # m/s
      max_acceleration: 5.0       # m/s^2
      max_jerk: 500.0             # m/s^3
    timing:
      sample_period: 0.002        # s between JointTrajectory points sent to the bridge
      check_period: 0.001         # s between samples checked against the limits (kinematics, torques)
      start_delay: 0.15           # s from sending a trajectory to its start time (transport margin)
      message_duration: 1.0       # s of cycles per JointTrajectory message (at least one cycle)
      max_playback_delay: 0.5     # s: the bridge pauses its trajectory clock when it misses SYNC periods;
                                  # the node follows that delay (estimated from drive_states) up to this
      reference_rate: 100.0       # Hz of reference_pose while executing
      state_timeout: 0.5          # s without joint_states while executing (of the node's own running time): abort with TIMED_OUT
    tolerances:
      path: 0.05                  # rad, max |commanded - measured| per joint while moving
      goal: 0.005                 # rad, max joint error at the end of a goal
      goal_time: 0.5              # s after the planned end allowed to reach the goal tolerance
      stopped_velocity: 0.01      # rad/s: every joint's measured speed at most this for a goal to end (at rest;
                                  # as ros2_control's stopped_velocity_tolerance); judged where joint_states carry velocity
      at_start: 0.001             # rad: closer than this to a cycle's start point needs no approach move
    callers:                      # who may send goals that move the robot ("*" = anyone; relative names are
      run_cycles: ["*"]           # in this node's namespace); read-only while the node runs. Cancel stays
      move_to: ["*"]              # open to everyone; every goal's sender is logged
      pick_place: ["*"]

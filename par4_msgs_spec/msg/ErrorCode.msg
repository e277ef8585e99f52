# Outcome of a par4 request, in the spirit of moveit_msgs/MoveItErrorCodes.
# Every service answer and action result carries one; val is one of the constants below.

int32 SUCCESS = 1
int32 INVALID_INPUT = -1          # NaN, infinity, wrong array length, non-unit quaternion, bad limits
int32 UNREACHABLE = -2            # outside the workspace: some chain cannot close (IK) or FK has no solution
int32 OUT_OF_ROTATION_RANGE = -3  # tool yaw beyond the amplified plate range (|phi| > rho * theta_max)
int32 TILTED_ORIENTATION = -4     # orientation is not a pure rotation about z (a Par4 only yaws)
int32 SINGULAR = -5               # J_q or J_x singular, or internal-singularity margin below threshold
int32 JOINT_LIMITS = -6           # a joint position, velocity or acceleration beyond its limit
int32 TORQUE_LIMITS = -7          # the dynamic model needs more torque than the motors give
int32 FRAME = -8                  # unknown frame_id (only par4_base, or empty meaning par4_base)
int32 TIMED_OUT = -9              # a drive, service or deadline did not answer in time
int32 PLANNING_FAILED = -10       # the trajectory generator (ruckig) failed
int32 PATH_TOLERANCE_VIOLATED = -11   # tracking error above the path tolerance during motion
int32 GOAL_TOLERANCE_VIOLATED = -12   # final error above the goal tolerance after the goal time tolerance
int32 CANCELED = -13              # the goal was canceled; the robot was brought to a jerk-limited stop
int32 DRIVE_FAULT = -14           # a drive is in fault, not enabled, or the bus reported an error
int32 BUSY = -15                  # another goal is active (goals are rejected, not preempted)
int32 NOT_HOMED = -16             # a joint is not homed or calibrated and the bridge requires it (require_homing)
int32 FOREIGN_STREAM = -17        # the drives play a trajectory another node sent (a second command source)
int32 NOT_A_SOURCE = -18          # the sender is not one of the bridge's command sources (command_sources), or
                                  # cannot be told from another node of its name: nothing of it was read

int32 val
string message                    # human-readable reason; empty on SUCCESS

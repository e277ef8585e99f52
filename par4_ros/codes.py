"""Result codes of the core, equal to par4_msgs/ErrorCode's constants (kept in step by a test)."""
from enum import IntEnum


class Code(IntEnum):
    SUCCESS = 1
    INVALID_INPUT = -1
    UNREACHABLE = -2
    OUT_OF_ROTATION_RANGE = -3
    TILTED_ORIENTATION = -4
    SINGULAR = -5
    JOINT_LIMITS = -6
    TORQUE_LIMITS = -7
    FRAME = -8
    TIMED_OUT = -9
    PLANNING_FAILED = -10
    PATH_TOLERANCE_VIOLATED = -11
    GOAL_TOLERANCE_VIOLATED = -12
    CANCELED = -13
    DRIVE_FAULT = -14
    BUSY = -15
    NOT_HOMED = -16
    FOREIGN_STREAM = -17
    NOT_A_SOURCE = -18

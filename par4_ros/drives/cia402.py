"""The CiA 402 drive state machine: states, statusword decoding, controlword commands and transitions.

State numbers equal par4_msgs/DriveState's constants. The slave side (`next_state`) is what the
simulated drives run; the master side (`controlword_towards`) picks the controlword that moves a
drive one transition closer to the wanted state.
"""
from __future__ import annotations

import enum

# Object indices used by the bridge.
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
VELOCITY_ACTUAL = 0x606C
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
TARGET_POSITION = 0x607A
QUICK_STOP_DECELERATION = 0x6085
TORQUE_OFFSET = 0x60B2
INTERPOLATION_SUB_MODE = 0x60C0      # interpolated position mode (7): 0 = linear
INTERPOLATION_DATA_RECORD = 0x60C1   # :01 the position record x1, appended to the input buffer
INTERPOLATION_PERIOD = 0x60C2
INTERPOLATION_DATA_CONFIGURATION = 0x60C4  # the input buffer (see ip_buffer.py)
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
HEARTBEAT_PRODUCER_TIME = 0x1017
ABORT_CONNECTION_OPTION = 0x6007
FOLLOWING_ERROR_TIMEOUT = 0x6066
MAX_TORQUE = 0x6072
HOME_OFFSET = 0x607C
SOFTWARE_POSITION_LIMIT = 0x607D
MAX_MOTOR_SPEED = 0x6080
POSITION_ENCODER_RESOLUTION = 0x608F
HOMING_METHOD = 0x6098
HOMING_SPEEDS = 0x6099
HOMING_ACCELERATION = 0x609A
SUPPORTED_DRIVE_MODES = 0x6502

MODE_HOMING = 6
MODE_IP = 7   # interpolated position (with an input buffer: ip_buffer.py)
MODE_CSP = 8  # cyclic synchronous position
MODE_NAMES = {1: "profile position", 3: "profile velocity", 4: "profile torque", 6: "homing",
              7: "interpolated position", 8: "cyclic synchronous position", 9: "cyclic synchronous velocity",
              10: "cyclic synchronous torque"}
SUPPORTED_HOMING = 1 << 5  # 0x6502 bits
SUPPORTED_IP = 1 << 6
SUPPORTED_CSP = 1 << 7
DEVICE_TYPE_SERVO = 0x00020192  # CiA 402 profile, servo drive


class State(enum.IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7
    UNKNOWN = 255


class Command(enum.Enum):
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"  # also "disable operation" from OPERATION_ENABLED
    ENABLE_OPERATION = "enable operation"


# Controlwords of the commands (bits 0..3: switch on, enable voltage, quick stop (active low), enable operation).
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080  # bit 7, acts on its rising edge

# Statusword bits.
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # active low: 0 while a quick stop is active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12  # CSP: the drive follows the target position
SW_FOLLOWING_ERROR = 1 << 13
SW_HOMING_ATTAINED = 1 << 12  # homing mode
SW_HOMING_ERROR = 1 << 13     # homing mode
CW_HOMING_START = 1 << 4      # homing mode: operation start on its rising edge
CW_ENABLE_IP = 1 << 4         # interpolated position mode: enable ip mode (records are consumed)
SW_IP_ACTIVE = 1 << 12        # interpolated position mode: ip mode active

# (mask, value, state) in the order of CiA 402's statusword table.
_STATE_PATTERNS = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

# The state bits (0-3, 5, 6) each state shows in its statusword.
_STATE_BITS = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21,
    State.SWITCHED_ON: 0x23,
    State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07,
    State.FAULT_REACTION_ACTIVE: 0x0F,
    State.FAULT: 0x08,
}


def decode_statusword(statusword: int) -> State:
    for mask, value, state in _STATE_PATTERNS:
        if statusword & mask == value:
            return state
    return State.UNKNOWN


def encode_statusword(state: State, voltage: bool = True, extra: int = 0) -> int:
    """Statusword a drive in `state` reports (plus extra bits such as target reached)."""
    word = _STATE_BITS[state] | SW_REMOTE | extra
    if voltage and state not in (State.NOT_READY_TO_SWITCH_ON,):
        word |= SW_VOLTAGE_ENABLED
    return word & 0xFFFF


def decode_command(controlword: int) -> Command:
    """The device control command of a controlword (fault reset, bit 7, is handled as an edge)."""
    if not controlword & 0x02:
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:
        return Command.QUICK_STOP
    if not controlword & 0x01:
        return Command.SHUTDOWN
    if not controlword & 0x08:
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION


def next_state(state: State, controlword: int, previous_controlword: int = 0) -> State:
    """The slave's state after receiving `controlword` (CiA 402 transitions 2-12, 15).

    Quick stop completion (QUICK_STOP_ACTIVE -> SWITCH_ON_DISABLED) and faults (13, 14) are driven by
    the drive itself, not by the controlword."""
    if state == State.FAULT:
        rising_reset = controlword & CW_FAULT_RESET and not previous_controlword & CW_FAULT_RESET
        return State.SWITCH_ON_DISABLED if rising_reset else State.FAULT
    if state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON, State.UNKNOWN):
        return state
    if controlword & CW_FAULT_RESET:
        return state  # bit 7 set outside FAULT: no device control command is executed
    command = decode_command(controlword)
    if state == State.SWITCH_ON_DISABLED:
        return State.READY_TO_SWITCH_ON if command == Command.SHUTDOWN else state
    if state == State.READY_TO_SWITCH_ON:
        if command in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
            return State.SWITCH_ON_DISABLED
        if command in (Command.SWITCH_ON, Command.ENABLE_OPERATION):
            # Enable operation from READY goes through SWITCHED_ON (3) first; the next word enables (4).
            return State.SWITCHED_ON
        return state
    if state == State.SWITCHED_ON:
        if command in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
            return State.SWITCH_ON_DISABLED
        if command == Command.SHUTDOWN:
            return State.READY_TO_SWITCH_ON
        if command == Command.ENABLE_OPERATION:
            return State.OPERATION_ENABLED
        return state
    if state == State.OPERATION_ENABLED:
        return {Command.DISABLE_VOLTAGE: State.SWITCH_ON_DISABLED, Command.QUICK_STOP: State.QUICK_STOP_ACTIVE,
                Command.SHUTDOWN: State.READY_TO_SWITCH_ON, Command.SWITCH_ON: State.SWITCHED_ON,
                Command.ENABLE_OPERATION: State.OPERATION_ENABLED}[command]
    if state == State.QUICK_STOP_ACTIVE:
        # Quick stop option 2 (stop on the quick stop ramp, then switch on disabled): only disable
        # voltage leaves early; re-enabling needs the full sequence from SWITCH_ON_DISABLED.
        return State.SWITCH_ON_DISABLED if command == Command.DISABLE_VOLTAGE else state
    return state


def controlword_towards(state: State, want_enabled: bool) -> int:
    """Master side: the controlword that moves a drive in `state` one step towards OPERATION_ENABLED
    (want_enabled) or to SWITCH_ON_DISABLED, power stage off (not want_enabled).
    A drive in FAULT stays there (it needs an explicit fault reset)."""
    if state == State.QUICK_STOP_ACTIVE:
        return CW_QUICK_STOP  # let the drive finish its stop ramp first
    if want_enabled:
        return {State.SWITCH_ON_DISABLED: CW_SHUTDOWN, State.READY_TO_SWITCH_ON: CW_SWITCH_ON,
                State.SWITCHED_ON: CW_ENABLE_OPERATION, State.OPERATION_ENABLED: CW_ENABLE_OPERATION,
                }.get(state, CW_DISABLE_VOLTAGE)
    return CW_DISABLE_VOLTAGE


def quick_stop_controlword(state: State) -> int:
    """Quick stop a moving drive; anything else gets its power stage disabled."""
    if state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
        return CW_QUICK_STOP
    return CW_DISABLE_VOLTAGE

"""can_bridge: the only node on the CAN bus. Four CANopen CiA 402 drives in cyclic synchronous position
mode (simulated on python-can's virtual bus by default), driven by par4_ros.drives.DriveMaster, which
runs in a process of its own without ROS (par4_ros.drives.bus_process, issue 14): this node only
talks to it (par4_ros.drives.bus_client), so nothing the node does can delay SYNC.

Subscribes joint_trajectory (trajectory_msgs/JointTrajectory) and plays it on its own clock, answering
each one it receives on joint_trajectory_results (par4_msgs/TrajectoryResult: its stamp, its sender, SUCCESS
or why nothing of it is played; NOT_A_SOURCE, from its header alone, for one refused for its sender); publishes joint_states, playback_time (sensor_msgs/TimeReference: each joint_states' plan-clock time), drive_states
(par4_msgs/DriveState, one per drive), /diagnostics (one status per drive and
one for the bus); joint_states (each a complete set of the drives' answers to one SYNC, published when
there is a newer one) and drive_states are stamped with the measurement time, that SYNC's, on the
node's ROS clock; services enable, disable, halt (quick stop), reset_fault (std_srvs/Trigger). The
drives are never enabled without `enable`. Subscribes gripper_command (par4_msgs/GripperCommand): with
`gripper_output.joint` set, the bus process switches that drive's digital output 0x60FE:01 at the SYNC of
each command's stamp (par4_ros.drives.gripper).

Who may move the robot (par4_ros.command_source): trajectories (and gripper commands) are executed only from the nodes in
`command_sources` (default: the trajectory node of this namespace), recognised per message by the
publisher's GID (a publisher the graph lists before naming its node is waited for, 0.5 s at most,
while no stream plays); others are refused unread (trajectories answered NOT_A_SOURCE), counted, logged
once per publisher and reported in /diagnostics.
`enable` and `reset_fault` may be called by the nodes in `callers.<service>`; the caller of every
service is logged. halt and disable are open to everyone.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import JointState, TimeReference
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from par4_msgs.msg import DriveState, GripperCommand, TrajectoryResult

from ..bag.fastcdr import FastPathError, joint_trajectory_header
from ..codes import Code
from ..command_source import CallerRules, Endpoint, SenderLookup, SourceArbiter, node_fqn, normalize_gid
from ..config import ConfigError, flatten, load_parameters, unflatten
from ..drives import factory
from ..drives.bridge_config import BridgeConfig
from ..drives.bus_client import SILENCE_REPORTED, BusClient, BusProcessGone
from ..drives.bus_process import trajectory_intake_priority
from ..drives.gripper import GripperOutputConfig, command_error
from ..drives.status import BootError
from ..drives.units import JointScaling
from ..model import Par4Model
from .common import (EXIT_HARDWARE_ERROR, StartupError, declare_config_parameters, declare_parameter, error_code,
                     one_line, run_node)
from .bridge_diagnostics import StatusNames, bus_gone_status, bus_status, command_source_status, drive_statuses
from .direct_loop import DirectLoop, DirectLoopGroup, direct_loop_available
from .identity import IdentifiedService, IdentifiedSubscription, identify

# Changing these needs a new bus/boot: read-only while the node runs.
STATIC = ("simulate", "interface", "channel", "bitrate", "node_ids", "sync_period", "busy_wait", "realtime_priority",
          "realtime_cpu", "boot_timeout", "sdo_timeout", "heartbeat_period", "publish_rate", "drive_state_rate",
          "diagnostics_rate", "joint_names", "base_frame", "tool_frame", "nmt_broadcast", "master_node_id",
          "master_heartbeat_period", "master_heartbeat_timeout", "rpdo_timeout", "abort_connection_option",
          "quick_stop_option", "quick_stop_deceleration", "drive_limits", "drive_limit_margin", "mode_switch_timeout",
          "trace_file", "calibration_file", "command_sources", "node_timeout", "extrapolation_time", "drive_mode",
          "ip_buffer_lead", "sync_source")
# callers.*: who may call enable / reset_fault is no parameter any caller could change at run time.
STATIC_PREFIXES = ("drives.", "sim.", "geometry.", "dynamics.", "callers.", "gripper_output.")
# Services that power or move the robot or clear its faults: callers.<name> says who may call them.
GUARDED_SERVICES = ("enable", "reset_fault", "home", "calibrate")
SOURCE_REFRESH_PERIOD = 1.0  # s between looks at the graph's publishers of joint_trajectory
STATE_HISTORY_DEPTH = 100  # samples kept per state topic for subscribers that fall behind (0.5 s of joint_states)
FOREIGN_WARN_WINDOW = 10.0   # s: /diagnostics warns this long after a refused trajectory
ANSWERS_PER_SECOND = 20       # refused trajectories answered per publisher and second at most (a flood is not echoed)
NODE_RANGES = {"publish_rate": (1.0, 1000.0), "node_timeout": (0.0, 60.0), "drive_state_rate": (0.5, 100.0), "diagnostics_rate": (0.1, 10.0),
               # the simulated drives' model (negative gravity_torque: from the dynamics)
               "sim.gravity_torque": (-1.0, 1000.0), "sim.bandwidth": (1e-3, 1000.0), "sim.damping": (1e-3, 10.0),
               "sim.viscous_friction": (0.0, 100.0),
               **{f"gripper_output.{k}": v for k, v in GripperOutputConfig.RANGES.items()}}
NODE_DEFAULTS = {"publish_rate": 200.0, "drive_state_rate": 10.0, "diagnostics_rate": 2.0, "node_timeout": 3.0}
DESCRIPTIONS = {
    "simulate": "run simulated CiA 402 drives on the virtual bus (no hardware)",
    "interface": "python-can interface: virtual, socketcan, ...", "channel": "bus channel, e.g. can0",
    "bitrate": "bit/s", "node_ids": "CANopen node ids of joint_0..joint_3",
    "sync_period": "s, SYNC/RPDO period (0.002 = 500 Hz)", "boot_timeout": "s to wait for each boot-up",
    "sdo_timeout": "s per SDO request", "heartbeat_period": "s, drives' heartbeat producer time",
    "heartbeat_timeout": "s without heartbeat -> quick stop", "tpdo_stale_periods": "SYNC periods without TPDO -> quick stop",
    "following_error_limit": "rad, following error -> quick stop", "max_step_per_period": "rad per SYNC period, setpoint step limit",
    "start_tolerance": "rad, a trajectory must start this close to the commanded position",
    "feedforward": "torque feed-forward: none, actuator (decoupled arm model) or full (Par4Dynamics)", "publish_rate": "Hz, joint_states",
    "drive_state_rate": "Hz, drive_states", "diagnostics_rate": "Hz, /diagnostics",
    "node_timeout": "s: the bus process quick-stops when this node has been silent this long and no trajectory "
                    "is left to play (0 = never)",
    "busy_wait": "s spent spinning before each SYNC deadline (the rest sleeps), below sync_period",
    "realtime_priority": "SCHED_FIFO priority of the SYNC thread (needs CAP_SYS_NICE; the bus process's other threads "
                         "run at max(1, one below), this node's joint_trajectory thread at 1 when that is below "
                         "them all: from 3 up); 0 = normal scheduling",
    "realtime_cpu": "CPU every thread of the bus process runs on (e.g. a core kept free with isolcpus); -1 = any",
    "following_error_periods": "TPDO samples in a row above following_error_limit before a quick stop",
    "enable_timeout": "s for the drives to reach OPERATION_ENABLED after `enable`",
    "quick_stop_deceleration": "rad/s^2 at the arm, written to the drives (0x6085)",
    "extrapolation_time": "s the drives bridge missed SYNC periods by continuing the last targets' motion; the "
                          "stream then follows the bus clock (0 = the drives hold, the stream pauses)",
    "drive_mode": "csp (cyclic synchronous position) or ip_buffered (interpolated position mode with its input "
                  "buffer 0x60C4: setpoints sent ip_buffer_lead ahead)",
    "ip_buffer_lead": "s the setpoints go ahead of the drives in ip_buffered mode (a stall up to this costs nothing)",
    "sync_source": "who sends SYNC: master (the bus process's SYNC thread) or kernel (a periodic task: SocketCAN's "
                   "broadcast manager; needs drive_mode ip_buffered)",
    "drives.encoder_resolution": "counts per motor revolution, 4 integers > 0 (joint_0..joint_3)",
    "drives.gear_ratio": "motor revolutions per arm revolution, 4 values > 0",
    "drives.direction": "+1 or -1 per joint: sign of motor counts for positive joint angles",
    "drives.zero_offset": "counts at q = 0 (arm horizontal), 4 integers",
    "drives.rated_torque": "N m at the motor (0x6076), 4 values > 0; torque objects are per mille of it",
    "sim.torque_limit": "N m at the arm per simulated drive, 4 values; 0 = dynamics.torque_limits",
    "sim.inertia": "kg m^2 at the arm per simulated drive, 4 values; 0 = from the dynamics",
    "sim.gravity_torque": "N m: arm gravity amplitude (m4 L_G + m5 L) g; negative = from the dynamics",
    "sim.bandwidth": "Hz: position loop bandwidth of the simulated drives",
    "sim.damping": "damping ratio of the simulated position loop",
    "sim.viscous_friction": "N m s/rad at the arm",
    "sim.initial_position": "rad: where the simulated arms rest at start, 4 angles within the joint limits",
    "sim.lockstep": "physics clocked by SYNC (a stall pauses the simulated robot too); false: wall clock",
    "nmt_broadcast": "NMT commands to node 0 (every device) instead of each drive",
    "master_node_id": "the bridge's CANopen node id (its heartbeat 0x700 + id)",
    "master_heartbeat_period": "s, the bridge's heartbeat (0 = none)",
    "master_heartbeat_timeout": "s, the drives' consumer time of the bridge's heartbeat (0x1016)",
    "rpdo_timeout": "s, RPDO deadline monitoring on the drives (0x1400:05, 0 = off)",
    "abort_connection_option": "0x6007: drive reaction to a lost master (1 fault, 2 disable voltage, 3 quick stop)",
    "require_homing": "refuse trajectories until the joints are homed or calibrated",
    "trace_file": "CAN trace of the whole bus (.log candump, .asc, .blf); empty = none",
    "calibration_file": "params file of zero offsets written by calibrate, read at start",
    "command_sources": "nodes whose joint_trajectory the drives execute (relative names: this namespace)",
    "callers.enable": "nodes that may call enable ('*' = anyone)",
    "callers.reset_fault": "nodes that may call reset_fault ('*' = anyone)",
    "callers.home": "nodes that may call home ('*' = anyone)",
    "callers.calibrate": "nodes that may call calibrate ('*' = anyone)",
    "drive_limits": "write the drive-side limits from our config (software position limits 0x607D, ...)",
    "drive_limit_margin": "rad beyond the joint limits for 0x607D (the bridge clips at the limits)",
    "mode_switch_timeout": "s for 0x6061 to show a mode written to 0x6060 (CSP 8, homing 6)",
    "homing_timeout": "s per homing run",
    "quick_stop_option": "0x605A quick stop option code (2 = quick stop ramp, then switch on disabled)",
    "drives.eds": "EDS/DCF file per drive (relative: to the config directory); '' = none",
    "drives.identity_vendor": "0x1018:01 each drive must show (0 = not checked)",
    "drives.identity_product": "0x1018:02 each drive must show (0 = not checked)",
    "drives.identity_revision": "0x1018:03 each drive must show (0 = not checked)",
    "drives.sdo_writes": "extra SDO writes per drive, in order after the bridge's own, before NMT start",
    "drives.homing_method": "0x6098 per drive (0 = no homing)",
    "drives.homing_speed_switch": "rad/s at the arm, 0x6099:01 (search for switch), 4 values",
    "drives.homing_speed_zero": "rad/s at the arm, 0x6099:02 (search for zero), 4 values",
    "drives.homing_acceleration": "rad/s^2 at the arm, 0x609A, 4 values",
    "drives.home_offset": "rad at the arm, 0x607C: the joint angle at the home position, 4 values",
    "drives.calibration_pose": "rad: the reference pose the arms are held at for `calibrate`, 4 values",
    "gripper_output.joint": "drive (joint 0..3) whose digital output 0x60FE:01 switches the gripper's valve "
                            "(RPDO2, at the SYNC of each gripper_command's stamp); -1 = none",
    "gripper_output.bit": "bit of 0x60FE:01 that drives the valve (16..31: the drive's manufacturer outputs)",
    "gripper_output.write_mask": "enable that bit in the bit mask 0x60FE:02 at configuration",
    "gripper_output.late_tolerance": "s a gripper_command may arrive after its time and still switch (at once)",
    "gripper_output.max_lead": "s ahead of now a gripper_command may be due at most",
}


def bus_open_error(interface: str, channel: str, error: BaseException) -> str:
    """One line: which bus could not be opened, why, and what to check."""
    errno_hints = {
        97: "this kernel has no SocketCAN (PF_CAN): check that the can and can_raw modules exist and are loaded "
            "(`modprobe can_raw`), or run on a CAN-capable machine",
        19: f"no network interface '{channel}': check `ip link show {channel}` (adapter plugged in, driver loaded)",
        100: f"'{channel}' is down: `sudo ip link set {channel} up type can bitrate <bitrate>`",
    }
    hint = errno_hints.get(getattr(error, "errno", None),
                           f"check that '{channel}' exists and is up (`ip link show {channel}`) and that "
                           f"python-can supports interface '{interface}'")
    reason = " ".join(str(error).split()) or type(error).__name__
    return f"cannot open CAN bus: interface '{interface}', channel '{channel}': {reason}; {hint}"


class CanBridgeNode(Node):
    def __init__(self, **kwargs):
        super().__init__("can_bridge", **kwargs)
        self._faults_logged: list[str] = []
        defaults: dict[str, Any] = {}
        # The robot model of par4.yaml (its pose_input rules are for the nodes that take poses)
        defaults.update({k: v for k, v in load_parameters(name="par4.yaml").items() if k != "pose_input"})
        defaults.update(factory.default_parameters())
        for key, value in NODE_DEFAULTS.items():
            defaults.setdefault(key, value)
        ranges = dict(BridgeConfig.RANGES)
        ranges.update(NODE_RANGES)
        flat_defaults = flatten(defaults)
        read_only = [name for name in flat_defaults if name in STATIC or name.startswith(STATIC_PREFIXES)]
        # Integer lists (node ids, encoder counts, directions, offsets) stay INTEGER_ARRAY, as a params
        # file gives them; declare_config_parameters would make them DOUBLE_ARRAY.
        integer_lists = {name: value for name, value in flat_defaults.items() if isinstance(value, list) and value
                         and all(isinstance(v, int) and not isinstance(v, bool) for v in value)}
        declare_config_parameters(self, unflatten({k: v for k, v in flat_defaults.items() if k not in integer_lists}),
                                  ranges=ranges, descriptions=DESCRIPTIONS, read_only=read_only)
        for name, value in integer_lists.items():
            declare_parameter(self, name, value, ParameterDescriptor(
                name=name, description=DESCRIPTIONS.get(name, ""), read_only=name in read_only))
        self._names = list(flatten(defaults))
        params = self._current_parameters()
        try:
            self.arbiter = SourceArbiter(list(params.get("command_sources", ["trajectory"])), self.get_namespace())
            # The same sources for the gripper: their gripper_command publishers are pinned like their
            # joint_trajectory ones (a publisher's GID is per topic).
            self.gripper_arbiter = SourceArbiter(list(params.get("command_sources", ["trajectory"])),
                                                 self.get_namespace())
            self.callers = CallerRules.from_mapping(params.get("callers", {}), self.get_namespace())
        except ValueError as error:
            raise SystemExit(f"can_bridge: invalid parameters: {error}") from error
        self._arbiter_lock = threading.Lock()
        self._sender_lookup = SenderLookup(self._refresh_sources)  # (a sender the graph does not name yet)
        self._answers_per_publisher: dict[str, tuple[int, int]] = {}  # publisher -> (second, answers in it)
        self._last_refusal = -math.inf
        self.stream_source = ""  # the command source whose trajectory was accepted last
        self.model = Par4Model.from_parameters(params)
        # The bus side (SYNC, PDOs, safety, simulated drives) in a process of its own (bus_process.py).
        try:
            BridgeConfig.from_parameters(params)
            self.gripper_config = GripperOutputConfig.from_parameters(params.get("gripper_output"))
        except ConfigError as error:
            raise SystemExit(f"can_bridge: invalid parameters: {error}") from error
        self.gripper_result = "none received"
        self.master = BusClient(params, par4_params=params, node_timeout=params.get("node_timeout", 3.0))
        self.master.wait_started()
        self.sims = self.master.sims
        self.get_logger().info(f"{'simulated' if self.sims else 'real'} drives on {params['interface']}:"
                               f"{params['channel']}, {self.master.note}; bus process {self.master.pid}: "
                               + "; ".join(self.master.realtime))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.rejected_trajectories = 0
        self._intake_problem_logged = False
        self.last_trajectory_result = "none received"
        self._last_joint_tick = -1  # the SYNC the newest joint_states published answers
        self._joint_due = -math.inf  # bus clock: when the next joint_states sample is due (publish_rate)
        self._joint_spacing = 1.0 / params["publish_rate"]
        self._drive_states_lock = threading.Lock()

        services = MutuallyExclusiveCallbackGroup()  # enable blocks until the drives are enabled
        timers = ReentrantCallbackGroup()
        # History for half a second of joint_states (and as much of the rest): a reliable subscriber that
        # falls behind for a moment (a recorder on a loaded machine, a busy executor) still gets every
        # sample instead of losing what a depth of 10 (50 ms at 200 Hz) would overwrite.
        depth = STATE_HISTORY_DEPTH
        self.joint_states_pub = self.create_publisher(JointState, "joint_states", depth)
        self.drive_states_pub = self.create_publisher(DriveState, "drive_states", depth)
        # With each joint_states: the plan-clock time of that measurement (stamp minus the stream's delay
        # at its SYNC), so an analysis puts every sample on the plan's clock exactly, pauses included.
        self.playback_time_pub = self.create_publisher(TimeReference, "playback_time", depth)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # One answer per trajectory read (a refused one plays nothing: its sender aborts instead of waiting
        # for the end of a plan the drives do not follow); reliable, as the trajectories themselves.
        self.trajectory_results_pub = self.create_publisher(
            TrajectoryResult, "joint_trajectory_results", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        # Taken with each message's publisher GID: only the command sources move the robot.
        # One at a time, in the order they came: each replaces what would start at or after its own start, so
        # a stream's pieces handled out of order drop one another. Taken by a DirectLoop of its own (one
        # thread, arrival order), not the executor: the executor's wake-ups per message (wait set rebuilt,
        # task, worker thread) and its other callbacks holding the interpreter put 2-4 ms between a
        # trajectory's arrival and its submission to the bus (LAT5); without rclpy's wait-set binding, a
        # mutually exclusive group of the executor.
        trajectory_group = DirectLoopGroup() if direct_loop_available() else MutuallyExclusiveCallbackGroup()
        # (the sender checked before the message is read: a foreign trajectory costs no deserialisation)
        self._trajectory_sub = IdentifiedSubscription(self, JointTrajectory, "joint_trajectory", self._on_trajectory,
                                                      10, callback_group=trajectory_group, admit=self._source_of,
                                                      refused=self._answer_refused_trajectory)
        # Gripper switches: only from the command sources, scheduled on the bus process's clock (gripper.py).
        self._gripper_sub = IdentifiedSubscription(self, GripperCommand, "gripper_command", self._on_gripper_command,
                                                   100, callback_group=ReentrantCallbackGroup(),
                                                   admit=lambda info: self._source_of(info, "gripper_command"))
        # (not self._services: that is rclpy.Node's own list, which its executors serve as plain services)
        self._trigger_services = [IdentifiedService(self, Trigger, name, self._trigger(name, handler), callback_group=services)
                          for name, handler in (("enable", self.master.enable), ("disable", self.master.disable),
                                                ("halt", self.master.halt), ("reset_fault", self.master.reset_fault),
                                                ("home", self.master.home), ("calibrate", self.master.calibrate))]
        self.get_logger().info(f"command sources: {', '.join(self.arbiter.allowed)}; "
                               + "; ".join(f"{name} callable by {self.callers.describe(name)}" for name in GUARDED_SERVICES))
        self.create_timer(SOURCE_REFRESH_PERIOD, self._refresh_sources, callback_group=timers)
        # joint_states from a thread of their own, not an executor timer: each publication asks the bus
        # process (a round trip of a few ms), which at 200 Hz would hold an executor thread most of the
        # time and delay the services, the trajectory subscription and every other callback.
        self._joint_states_stop = threading.Event()
        self._joint_states_thread = threading.Thread(target=self._joint_states_loop, name="joint-states",
                                                     daemon=True)
        # Each state timer in a group of its own: a bus process that does not answer holds one executor
        # thread per timer, never all of them (drive_states at 50 Hz would take every thread and starve
        # the diagnostics that are to say so).
        self.create_timer(1.0 / params["drive_state_rate"], self._publish_drive_states,
                          callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(1.0 / params["diagnostics_rate"], self._publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup())
        # With the bus process real-time (realtime_priority), the intake of trajectories is too, at the lowest
        # real-time priority: above every normal process of the machine (on a loaded machine their turns put
        # 5-10 ms between a trajectory's arrival and its submission: LAT5), below every thread of the bus
        # process (only where the bus process got SCHED_FIFO and its other threads are above 1:
        # trajectory_intake_priority). It runs only when a message comes, for as long as that message takes
        # to read and submit.
        intake_priority, why_normal = trajectory_intake_priority(params["realtime_priority"], self.master.realtime_fifo)
        self._trajectory_loop = (DirectLoop(self, group=trajectory_group, realtime_priority=intake_priority).start()
                                 if isinstance(trajectory_group, DirectLoopGroup) else None)
        if self._trajectory_loop is not None and intake_priority:
            self.get_logger().info(f"joint_trajectory taken by a thread of its own: {self._trajectory_loop.scheduling}")
        elif self._trajectory_loop is not None and why_normal:
            self._trajectory_loop.scheduling = f"normal scheduling ({why_normal})"
            self.get_logger().info(f"joint_trajectory taken by a thread of its own at normal priority: {why_normal}")

        try:
            self.master.open()  # (and the simulated drives' power-on)
        except Exception as error:  # OSError, can.CanError, a backend's ImportError: no bus, no bridge
            self._stop_trajectory_loop()
            self.master.close()
            raise StartupError(bus_open_error(params["interface"], params["channel"], error),
                               EXIT_HARDWARE_ERROR) from error
        self._joint_states_thread.start()
        try:
            self.master.boot()
            self.get_logger().info("drives booted and configured; waiting for `enable`")
        except BootError as error:
            self.get_logger().error(f"boot failed: {error} (call reset_fault to retry)")
        self._publish_diagnostics()

    # -- parameters -----------------------------------------------------------------------------
    def _current_parameters(self, changes=None) -> dict[str, Any]:
        flat = {}
        for name in self._names:
            value = self.get_parameter(name).value
            flat[name] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
        for parameter in changes or ():
            value = parameter.value
            flat[parameter.name] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
        params = unflatten(flat)
        # ROS double arrays: integer-valued lists (node ids, resolutions, directions) back to int.
        if "node_ids" in params:
            params["node_ids"] = [int(v) if float(v).is_integer() else v for v in params["node_ids"]]
        return params

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        try:
            params = self._current_parameters(parameters)
            config = BridgeConfig.from_parameters(params)
            JointScaling.from_parameters(params.get("drives", {}))
            model = Par4Model.from_parameters(params)
        except (ConfigError, ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        del config, model  # checked here; the bus process builds its own (and the feed-forward models)
        try:
            ok, reason = self.master.reconfigure(params)
        except BusProcessGone as error:
            ok, reason = False, str(error)
        return SetParametersResult(successful=ok, reason=reason)

    # -- command source -------------------------------------------------------------------------
    def _refresh_sources(self) -> None:
        """Take the graph's publishers of joint_trajectory and gripper_command (periodically, and for a
        GID not seen yet)."""
        notes = []
        for subscription, arbiter in ((self._trajectory_sub, self.arbiter),
                                      (getattr(self, "_gripper_sub", None), self.gripper_arbiter)):
            if subscription is None:
                continue
            try:
                infos = self.get_publishers_info_by_topic(subscription.topic_name)
            except Exception:  # noqa: BLE001 - the context is going down
                return
            endpoints = [Endpoint(node_fqn(i.node_name, i.node_namespace), normalize_gid(i.endpoint_gid))
                         for i in infos]
            with self._arbiter_lock:
                notes += [f"{note} ({subscription.topic_name})" for note in arbiter.update(endpoints)]
        for note in notes:
            self.get_logger().info(f"command source: {note}")

    def _source_of(self, info: dict, topic: str = "joint_trajectory") -> str | None:
        """The command source that sent a message (its node), None if it is none: refused."""
        arbiter = self.arbiter if topic == "joint_trajectory" else self.gripper_arbiter
        gid = info.get("publisher_gid") if isinstance(info, dict) else None
        if gid is None:
            self.get_logger().error(f"{topic} refused: no publisher GID with the message", throttle_duration_sec=10.0)
            return None
        gid = normalize_gid(gid)

        def names(g: bytes) -> bool:
            with self._arbiter_lock:
                return arbiter.names(g)

        def listed_unnamed(g: bytes) -> bool:
            with self._arbiter_lock:
                return arbiter.listed_unnamed(g)
        self._sender_lookup.settle(gid, names, listed_unnamed, self._may_wait_for_the_graph)
        with self._arbiter_lock:
            decision = arbiter.decide(gid)
        if decision.accepted:
            return decision.publisher
        self._last_refusal = time.monotonic()
        info["refusal"] = decision
        if topic == "joint_trajectory":
            self.last_trajectory_result = f"REFUSED: from {decision.publisher}"
        else:
            self.gripper_result = f"REFUSED: from {decision.publisher}"
        if decision.first_from_publisher:
            self.get_logger().warning(f"{topic} from {decision.publisher} refused: {decision.reason} "
                                      "(further ones from it are counted in /diagnostics, not logged)")
        return None

    def _may_wait_for_the_graph(self) -> bool:
        """Whether a message's intake may wait for the graph to name its sender: not while a stream plays
        (SenderLookup)."""
        try:
            return not self.master.player.continuing(time.monotonic())
        except BusProcessGone:
            return False

    def _answer_refused_trajectory(self, data: bytes, info: dict) -> None:
        """A trajectory refused for its sender is answered as a read one is (joint_trajectory_results),
        from its header alone: its sender learns at once why nothing moves. `source`: its node where the
        graph names it and it is not a source's name, else the publisher as refused ('unnamed publisher
        <gid>', '/ns/trajectory (<gid>)' for an impostor), so that no sender takes the answer for its own
        piece's but the one refused. At most ANSWERS_PER_SECOND per publisher (a flood is not echoed)."""
        decision = info.get("refusal")
        if decision is None:
            return
        second = int(time.monotonic())
        window, count = self._answers_per_publisher.get(decision.publisher, (second, 0))
        count = count + 1 if window == second else 1
        self._answers_per_publisher[decision.publisher] = (second, count)
        if count > ANSWERS_PER_SECOND:
            return
        try:
            sec, nanosec, frame_id, points = joint_trajectory_header(data)
        except FastPathError:  # big-endian or malformed: no stamp to answer with
            return
        result = TrajectoryResult(source=decision.node or decision.publisher, points=points,
                                  error_code=error_code(Code.NOT_A_SOURCE, f"from {decision.publisher}: {decision.reason}"))
        result.header.stamp.sec, result.header.stamp.nanosec, result.header.frame_id = sec, nanosec, frame_id
        self.trajectory_results_pub.publish(result)

    # -- gripper --------------------------------------------------------------------------------
    def _on_gripper_command(self, message: GripperCommand, info: dict) -> None:
        """A gripper switch from a command source: checked here (stamp, delay, a configured output), then
        scheduled by the bus process at the SYNC of its stamp (plus the stream's playback delay)."""
        source = info["admitted"]  # (_source_of, before the message was read)
        what = f"gripper_command ({'grip' if message.grip else 'release'} {message.part_id!r})"
        stamp = message.header.stamp
        error = command_error(stamp.sec, stamp.nanosec, message.delay)
        if error is None and not self.gripper_config.enabled:
            error = "no gripper output configured (gripper_output.joint: -1): nothing sent to the drives"
        if error is None:
            due = None
            if stamp.sec or stamp.nanosec:
                # As a trajectory's stamp: both clocks read together map it onto the bus's monotonic clock.
                ros, at = self._clock_pair()
                due = at + (Time.from_msg(stamp) - ros).nanoseconds * 1e-9
            try:
                ok, text = self.master.submit_gripper_switch(due, bool(message.grip), message.part_id, source)
            except BusProcessGone as gone:
                ok, text = False, str(gone)
            if not ok:
                error = text
        if error is not None:
            self.gripper_result = f"REFUSED: {error}"
            if not self.gripper_config.enabled:  # every command of a job alike: once in a while
                self.get_logger().warning(f"{what} refused: {error}", throttle_duration_sec=10.0)
            else:
                self.get_logger().warning(f"{what} refused: {error}")
            return
        self.gripper_result = f"ACCEPTED: {text}"
        self.get_logger().debug(f"{what}: {text}")

    # -- trajectories ---------------------------------------------------------------------------
    def _on_trajectory(self, message: JointTrajectory, info: dict) -> None:
        arrival = time.monotonic()
        # Who sent it was checked first (_source_of, before the message was read): a foreign trajectory was
        # refused before it could touch the stream playing.
        source = info["admitted"]
        streaming = None  # whether a stream played on arrival: the bus process says with the submission
        try:
            code, text, streaming = self._submit(message, arrival, source)
        except BusProcessGone as error:
            code, text = Code.DRIVE_FAULT, str(error)
        except Exception as error:  # never let a message take the node down
            code, text = Code.INVALID_INPUT, f"trajectory could not be read: {error!r}"
        if streaming is None:  # not submitted (unreadable, empty): asked on its own
            try:
                streaming = self.master.player.continuing(arrival)
            except BusProcessGone as error:
                code, text, streaming = Code.DRIVE_FAULT, str(error), False
        code, text = self._unwanted_stream(message, streaming, code, text)
        if code == Code.SUCCESS:
            self.stream_source = source  # accepted last (drive_states say whose plays: the bus process knows)
        if code != Code.SUCCESS:
            self.rejected_trajectories += 1
            self.get_logger().warning(f"joint_trajectory rejected ({Code(code).name}): {text}")
        elif text:
            self.get_logger().warning(f"joint_trajectory: {text}")
        self.last_trajectory_result = f"{Code(code).name}: {text}" if text or code != Code.SUCCESS else "SUCCESS"
        result = TrajectoryResult(source=source, points=len(message.points), error_code=error_code(code, text))
        result.header = message.header
        self.trajectory_results_pub.publish(result)

    def _unwanted_stream(self, message: JointTrajectory, streaming: bool, code: Code, text: str) -> tuple[Code, str]:
        """The stream playing is no longer wanted when its sender's replacement is refused (a stop that
        starts elsewhere than the paused stream stands) or when the sender sends an empty trajectory:
        quick stop, never play on (playback.py, issue 16)."""
        if not streaming or not (code != Code.SUCCESS or not message.points):
            return code, text
        self.master.halt()
        reason = "empty trajectory" if not message.points else "its replacement was refused"
        self.get_logger().error(f"quick stop: the trajectory playing is no longer wanted ({reason})")
        return code, (text + "; " if text else "") + "quick stop (the stream it was to replace is no longer wanted)"

    def _submit(self, message: JointTrajectory, arrival: float, source: str = "") -> tuple[Code, str, bool | None]:
        """(code, text, whether a stream played on arrival: None if the trajectory was not submitted)."""
        names = list(message.joint_names)
        expected = list(self.model.joint_names)
        if sorted(names) != sorted(expected) or len(set(names)) != len(names):
            return Code.INVALID_INPUT, f"joint_names {names} must be {expected} in any order", None
        order = [names.index(name) for name in expected]
        points = message.points
        if not points:  # ros2_control's convention: stop (a quick stop while a stream plays, see above)
            return Code.SUCCESS, "empty trajectory: stop", None
        n = len(names)

        def column(field):
            rows = [list(getattr(p, field)) for p in points]
            lengths = {len(r) for r in rows}
            if lengths == {0}:
                return None
            if lengths != {n}:
                raise ValueError(f"every point needs {n} {field} (or none), got lengths {sorted(lengths)}")
            return np.array(rows, dtype=float)[:, order]

        try:
            positions = column("positions")
            velocities, accelerations = column("velocities"), column("accelerations")
        except ValueError as error:
            return Code.INVALID_INPUT, str(error), None
        if positions is None:
            return Code.INVALID_INPUT, "points carry no positions", None
        times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in points])
        stamp = Time.from_msg(message.header.stamp)
        start = None
        if stamp.nanoseconds != 0:
            # Both clocks read together: the stamp (ROS time) maps onto the bridge's monotonic clock
            # exactly, however long the message took to arrive and parse.
            start = time.monotonic() + (stamp - self.get_clock().now()).nanoseconds * 1e-9
        return self.master.submit_in_stream(times, positions, velocities, accelerations,
                                            start_time=start, received_time=arrival, source=source)

    # -- services -------------------------------------------------------------------------------
    def _trigger(self, name, handler):
        service_name = self.resolve_service_name(name)

        def callback(request, response, header=None):  # header: IdentifiedService gives it
            caller, who = identify(self, service_name, header)
            if not self.callers.allows(name, caller):
                response.success = False
                response.message = (f"{name} refused: {who} may not call it (callers.{name}: "
                                    f"{self.callers.describe(name)})")
                self.get_logger().warning(response.message)
                return response
            try:
                ok, message = handler()
            except Exception as error:  # a service must answer, whatever happened
                ok, message = False, f"{name} failed: {one_line(error)}"  # not its repr: BusProcessGone('...')
            response.success, response.message = bool(ok), message
            if ok and name == "enable":
                # enable returns once every drive reports OPERATION_ENABLED; say so on drive_states before
                # answering, so a goal sent on the answer finds the trajectory node informed (issue 16).
                self._publish_drive_states()
            if ok:
                self.get_logger().info(f"{name} (called by {who}): {message}")
            else:
                self.get_logger().warning(f"{name} (called by {who}): {message}")
            return response
        return callback

    # -- publishing -----------------------------------------------------------------------------
    def _clock_pair(self) -> tuple[Time, float]:
        """(ROS time, master-clock time) read back to back (a pair split by a thread switch or a stall is
        read again, up to three times; the tightest is taken)."""
        clock, best = self.master.clock, None
        for _ in range(3):
            before = clock()
            ros = self.get_clock().now()
            after = clock()
            if best is None or after - before < best[0]:
                best = (after - before, ros, 0.5 * (before + after))
            if after - before < 50e-6:
                break
        return best[1], best[2]

    def _ros_time_at(self, when: float) -> Time:
        """The node's ROS time at master-clock time `when`: the offset of the two clocks, read back to
        back (a pair split by a thread switch or a stall is read again), applied to `when`. Read
        anew each time, so ROS clock steps and rate corrections carry over at once."""
        ros, at = self._clock_pair()
        # (not before the clock's zero: a sim clock that has not started yet)
        return Time(nanoseconds=max(0, ros.nanoseconds + int(round((when - at) * 1e9))), clock_type=ros.clock_type)

    def _joint_states_loop(self) -> None:
        """Publish at publish_rate on a steady schedule (a late round restarts it, never a burst of calls:
        measurements_since brings the samples missed meanwhile)."""
        period = self._joint_spacing
        next_time = time.monotonic()
        while not self._joint_states_stop.is_set():
            next_time += period
            delay = next_time - time.monotonic()
            if delay < -period:
                next_time, delay = time.monotonic(), 0.0
            if self._joint_states_stop.wait(max(delay, 0.0)):
                return
            try:
                self._publish_joint_states()
            except Exception as error:  # noqa: BLE001 - a publication that fails (shutdown) ends nothing else
                if self._joint_states_stop.is_set() or not self.context.ok():
                    return
                self.get_logger().error(f"joint_states: {error!r}", throttle_duration_sec=5.0)

    def _publish_joint_states(self) -> None:
        # Every complete set of the drives' answers to one SYNC since the last message, at publish_rate,
        # each stamped with its SYNC's time: a call that comes late (this process stalled, a busy
        # executor) publishes the samples it missed instead of leaving a gap in joint_states.
        # Called by the joint-states thread alone: stamps go out in order.
        try:
            measurements, self._joint_due = self.master.measurements_since(
                self._last_joint_tick, self._joint_due, self._joint_spacing)
        except BusProcessGone as error:
            return self._bus_gone(error)
        for measured in measurements:  # none: nothing measured since the last message (no TPDOs yet)
            self._publish_measurement(measured)

    def _publish_measurement(self, measured) -> None:
        message = JointState()
        message.header.stamp = self._ros_time_at(measured.time).to_msg()
        message.name = list(self.master.joint_names)
        message.position = [float(v) for v in measured.position]
        message.velocity = [float(v) for v in measured.velocity]
        message.effort = [float(v) for v in measured.torque]
        if all(math.isfinite(v) for v in message.position):
            self.joint_states_pub.publish(message)
            self._last_joint_tick = measured.tick
            reference = TimeReference(source="can_bridge plan clock")
            reference.header.stamp = message.header.stamp
            stamp_ns = message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
            reference.time_ref = Time(nanoseconds=max(0, stamp_ns - int(round(measured.playback_delay * 1e9)))).to_msg()
            self.playback_time_pub.publish(reference)

    def _bus_gone(self, error: BusProcessGone) -> None:
        """The bus process ended or does not answer: said once in a while (diagnostics say it too)."""
        if self.master.closing:
            return  # shutting down: the timers' last calls find it closed
        self.get_logger().error(f"{error}: no joint states, no drive control", throttle_duration_sec=5.0)

    def _publish_drive_states(self) -> None:
        # Snapshot and publication together, one call at a time: a timer's snapshot taken before an
        # enable completed must not go out after the enable's own (fresh) one, or a subscriber keeps
        # a disabled drive as the latest news until the next period.
        with self._drive_states_lock:
            self._publish_drive_states_now()

    def _publish_drive_states_now(self) -> None:
        if self.master.silent_for() > SILENCE_REPORTED:
            return  # nothing new to say about the drives; /diagnostics says why
        try:
            snapshot = self.master.snapshot()
        except BusProcessGone as error:
            return self._bus_gone(error)
        self._log_new_faults(snapshot["faults"])
        now = self.get_clock().now().to_msg()
        for k, (drive, alive) in enumerate(zip(snapshot["drives"], snapshot["heartbeat_ok"])):
            message = DriveState()
            # When its values were measured (never measured yet: now).
            message.header.stamp = self._ros_time_at(drive.sample_time).to_msg() if math.isfinite(drive.sample_time) else now
            message.joint_name = drive.joint_name
            message.node_id = drive.node_id
            message.state = int(drive.state)
            message.state_name = drive.state.name
            message.statusword = drive.statusword & 0xFFFF
            message.mode_of_operation = max(-128, min(127, int(drive.mode_display)))
            message.nmt_state = drive.nmt_state
            message.heartbeat_ok = bool(alive and drive.last_heartbeat is not None)
            message.last_emcy_code = drive.last_emcy_code & 0xFFFF
            message.last_emcy_text = drive.last_emcy_text
            message.position = float(drive.position)
            message.velocity = float(drive.velocity)
            message.torque = float(drive.torque)
            message.following_error = float(drive.following_error)
            message.playback_delay = float(snapshot["stream_delay"])
            message.trajectory_source = snapshot["playing_source"]
            self.drive_states_pub.publish(message)

    def _log_new_faults(self, faults: list[str]) -> None:
        """One error line per fault the bus latches (a quick stop the bus process decided on its own, such
        as the ROS node silent, showed only in diagnostics and at the next refused enable)."""
        for fault in faults:
            if fault not in self._faults_logged:
                self.get_logger().error(f"fault latched: {fault} (the drives quick-stop; reset_fault clears it)")
        self._faults_logged = list(faults)

    def _publish_diagnostics(self) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        # /diagnostics is global: names carry the node's fully qualified name (as diagnostic_updater
        # prefixes its node's name) and hardware ids the robot's, so two robots never read alike.
        where = StatusNames(self.get_fully_qualified_name().lstrip("/"),
                            f"{self.master.config.interface}:{self.master.config.channel}")
        silent = self.master.silent_for()
        try:
            if silent > SILENCE_REPORTED:  # not asked again: said now, not after another request's time-out
                raise BusProcessGone(f"bus process {self.master.pid} has not answered for {silent:.1f} s (stopped "
                                     f"or starved; the drives stop on the loss of its heartbeat, 0x1016)")
            snapshot = self.master.snapshot(timeout=SILENCE_REPORTED)
        except BusProcessGone as error:
            array.status = [bus_gone_status(where, str(error)), self._command_source_status(where)]
            self.diagnostics_pub.publish(array)
            return self._bus_gone(error)
        array.status = drive_statuses(where, snapshot)
        array.status.append(bus_status(where, snapshot, self.master.config.sync_period, self.last_trajectory_result,
                                       self.gripper_result))
        array.status.append(self._command_source_status(where))
        self.diagnostics_pub.publish(array)

    def _intake_problem(self) -> str:
        """Why no trajectory is taken any more ("" while the intake runs, or the node closes): the thread
        that takes joint_trajectory ended on an error. Said in /diagnostics while it lasts, logged once."""
        loop = getattr(self, "_trajectory_loop", None)
        why = loop.ended_unasked() if loop is not None and not self.master.closing else ""
        if not why:
            return ""
        problem = f"trajectory intake stopped ({why}): no trajectory is taken; restart the node"
        if not self._intake_problem_logged:
            self._intake_problem_logged = True
            self.get_logger().error(problem)
        return problem

    def _command_source_status(self, where: StatusNames) -> DiagnosticStatus:
        intake_problem = self._intake_problem()
        with self._arbiter_lock:
            summary = self.arbiter.summary()
            gripper = self.gripper_arbiter.summary()
        recent = time.monotonic() - self._last_refusal < FOREIGN_WARN_WINDOW
        return command_source_status(where, summary, gripper, intake_problem, recent)

    def _stop_trajectory_loop(self) -> None:
        if getattr(self, "_trajectory_loop", None) is not None:
            self._trajectory_loop.stop()  # no trajectory taken once the bus closes, nor under a destroyed handle

    def close(self) -> None:
        """Quick stop and disable the drives, close the bus (run_node calls this on shutdown)."""
        self._stop_trajectory_loop()
        self._joint_states_stop.set()
        if self._joint_states_thread.is_alive() and self._joint_states_thread is not threading.current_thread():
            self._joint_states_thread.join(timeout=2.0)
        try:
            stats = self.master.stats
            stalls = list(stats.stalls)
            # printed, not logged: the rclpy context may already be gone at shutdown
            print(f"[can_bridge] SYNC summary: {stats.ticks} ticks, {stats.missed_periods} missed periods, "
                  f"p99 lateness {self.master.lateness_percentile(99) * 1e3:.3f} ms, longest stall "
                  f"{max(stalls, default=0.0) * 1e3:.1f} ms, playback delay {stats.playback_delay * 1e3:.0f} ms, "
                  f"{stats.clamped_setpoints} clamped setpoints", flush=True)
        except BusProcessGone as error:
            print(f"[can_bridge] no SYNC summary: {error}", flush=True)
        self.master.close()

    def destroy_node(self) -> None:
        self._stop_trajectory_loop()
        # The waitable subscription and services are not among the entities rclpy destroys itself.
        for entity in [self._trajectory_sub, self._gripper_sub, *self._trigger_services]:
            entity.destroy()
        super().destroy_node()


def main(args=None):
    return run_node(CanBridgeNode, args)


if __name__ == "__main__":
    import sys
    sys.exit(main())

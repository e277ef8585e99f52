"""can_bridge: the only node on the CAN bus. Four CANopen CiA 402 drives in cyclic synchronous position
mode (simulated on python-can's virtual bus by default), driven by par4_ros.drives.DriveMaster.

Subscribes joint_trajectory (trajectory_msgs/JointTrajectory) and plays it on its own clock; publishes
joint_states, playback_time (sensor_msgs/TimeReference: each joint_states' plan-clock time), drive_states
(par4_msgs/DriveState, one per drive), /diagnostics (one status per drive and
one for the bus); joint_states (each a complete set of the drives' answers to one SYNC, published when
there is a newer one) and drive_states are stamped with the measurement time, that SYNC's, on the
node's ROS clock; services enable, disable, halt (quick stop), reset_fault (std_srvs/Trigger). The
drives are never enabled without `enable`.
"""
from __future__ import annotations

import math
import os
import threading
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.time import Time
from sensor_msgs.msg import JointState, TimeReference
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from par4_msgs.msg import DriveState

from ..codes import Code
from ..config import ConfigError, flatten, load_parameters, unflatten
from ..drives import factory
from ..drives.master import BootError, BridgeConfig, Mode
from ..drives.units import JointScaling
from ..model import Par4Model
from .common import declare_config_parameters, run_node

# Changing these needs a new bus/boot: read-only while the node runs.
STATIC = ("simulate", "interface", "channel", "bitrate", "node_ids", "sync_period", "busy_wait", "realtime_priority",
          "boot_timeout", "sdo_timeout", "heartbeat_period", "publish_rate", "drive_state_rate",
          "diagnostics_rate", "joint_names", "base_frame", "tool_frame")
STATIC_PREFIXES = ("drives.", "sim.", "geometry.", "dynamics.")
NODE_RANGES = {"publish_rate": (1.0, 1000.0), "drive_state_rate": (0.5, 100.0), "diagnostics_rate": (0.1, 10.0)}
NODE_DEFAULTS = {"publish_rate": 200.0, "drive_state_rate": 10.0, "diagnostics_rate": 2.0}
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
}


class CanBridgeNode(Node):
    def __init__(self, **kwargs):
        super().__init__("can_bridge", **kwargs)
        defaults: dict[str, Any] = {}
        defaults.update(load_parameters(name="par4.yaml"))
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
            self.declare_parameter(name, value, ParameterDescriptor(
                name=name, description=DESCRIPTIONS.get(name, ""), read_only=name in read_only))
        self._names = list(flatten(defaults))
        params = self._current_parameters()
        self.model = Par4Model.from_parameters(params)
        self.master, self.sims, note = factory.build(params, self.model, par4_params=params)
        self.get_logger().info(f"{'simulated' if self.sims else 'real'} drives on {params['interface']}:"
                               f"{params['channel']}, {note}")
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.rejected_trajectories = 0
        self.last_trajectory_result = "none received"
        self._last_joint_tick = -1  # the SYNC the newest joint_states published answers
        self._joint_states_lock = threading.Lock()

        services = MutuallyExclusiveCallbackGroup()  # enable blocks until the drives are enabled
        timers = ReentrantCallbackGroup()
        self.joint_states_pub = self.create_publisher(JointState, "joint_states", 10)
        self.drive_states_pub = self.create_publisher(DriveState, "drive_states", 10)
        # With each joint_states: the plan-clock time of that measurement (stamp minus the stream's delay
        # at its SYNC), so an analysis puts every sample on the plan's clock exactly, pauses included.
        self.playback_time_pub = self.create_publisher(TimeReference, "playback_time", 10)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(JointTrajectory, "joint_trajectory", self._on_trajectory, 10,
                                 callback_group=ReentrantCallbackGroup())
        for name, handler in (("enable", self.master.enable), ("disable", self.master.disable),
                              ("halt", self.master.halt), ("reset_fault", self.master.reset_fault)):
            self.create_service(Trigger, name, self._trigger(name, handler), callback_group=services)
        self.create_timer(1.0 / params["publish_rate"], self._publish_joint_states, callback_group=timers)
        self.create_timer(1.0 / params["drive_state_rate"], self._publish_drive_states, callback_group=timers)
        self.create_timer(1.0 / params["diagnostics_rate"], self._publish_diagnostics, callback_group=timers)

        if self.sims is not None:
            self.sims.start()
        self.master.open()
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
        torque_model, trajectory_model = self.master.torque_model, self.master.trajectory_torque_model
        if config.feedforward != self.master.config.feedforward:
            motors, _ = factory.motor_models(params.get("sim", {}), params)
            torque_model = factory.feedforward_model(config, motors)
            trajectory_model = None
            if config.feedforward == "full":
                try:
                    trajectory_model = factory.DynamicsTorqueModel(model, params, torque_model)
                except Exception as error:  # the dynamics core missing or misconfigured
                    return SetParametersResult(successful=False, reason=f"feedforward full unavailable: {error}")
        with self.master.lock:
            self.master.torque_model, self.master.trajectory_torque_model = torque_model, trajectory_model
            self.master.config = config
            self.master.limits = model.limits
        return SetParametersResult(successful=True)

    # -- trajectories ---------------------------------------------------------------------------
    def _on_trajectory(self, message: JointTrajectory) -> None:
        arrival = time.monotonic()
        try:
            code, text = self._submit(message, arrival)
        except Exception as error:  # never let a message take the node down
            code, text = Code.INVALID_INPUT, f"trajectory could not be read: {error!r}"
        if code != Code.SUCCESS:
            self.rejected_trajectories += 1
            self.get_logger().warning(f"joint_trajectory rejected ({Code(code).name}): {text}")
        elif text:
            self.get_logger().warning(f"joint_trajectory: {text}")
        self.last_trajectory_result = f"{Code(code).name}: {text}" if text or code != Code.SUCCESS else "SUCCESS"

    def _submit(self, message: JointTrajectory, arrival: float) -> tuple[Code, str]:
        names = list(message.joint_names)
        expected = list(self.model.joint_names)
        if sorted(names) != sorted(expected) or len(set(names)) != len(names):
            return Code.INVALID_INPUT, f"joint_names {names} must be {expected} in any order"
        order = [names.index(name) for name in expected]
        points = message.points
        if not points:
            return Code.INVALID_INPUT, "no points"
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
            return Code.INVALID_INPUT, str(error)
        if positions is None:
            return Code.INVALID_INPUT, "points carry no positions"
        times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in points])
        stamp = Time.from_msg(message.header.stamp)
        start = None
        if stamp.nanoseconds != 0:
            # Both clocks read together: the stamp (ROS time) maps onto the bridge's monotonic clock
            # exactly, however long the message took to arrive and parse.
            start = time.monotonic() + (stamp - self.get_clock().now()).nanoseconds * 1e-9
        return self.master.submit_trajectory(times, positions, velocities, accelerations,
                                             start_time=start, received_time=arrival)

    # -- services -------------------------------------------------------------------------------
    def _trigger(self, name, handler):
        def callback(request, response):
            try:
                ok, message = handler()
            except Exception as error:  # a service must answer, whatever happened
                ok, message = False, f"{name} failed: {error!r}"
            response.success, response.message = bool(ok), message
            if ok:
                self.get_logger().info(f"{name}: {message}")
            else:
                self.get_logger().warning(f"{name}: {message}")
            return response
        return callback

    # -- publishing -----------------------------------------------------------------------------
    def _ros_time_at(self, when: float) -> Time:
        """The node's ROS time at master-clock time `when`: the offset of the two clocks, read back to
        back (a pair split by a thread switch or a stall is read again), applied to `when`. Read
        anew each time, so ROS clock steps and rate corrections carry over at once."""
        clock, best = self.master.clock, None
        for _ in range(3):
            before = clock()
            ros = self.get_clock().now()
            after = clock()
            if best is None or after - before < best[0]:
                best = (after - before, ros, 0.5 * (before + after))
            if after - before < 50e-6:
                break
        _, ros, at = best
        # (not before the clock's zero: a sim clock that has not started yet)
        return Time(nanoseconds=max(0, ros.nanoseconds + int(round((when - at) * 1e9))), clock_type=ros.clock_type)

    def _publish_joint_states(self) -> None:
        # The newest complete set of the drives' answers to one SYNC, stamped with that SYNC's time.
        # One call at a time (the timers' group is reentrant): stamps must go out in order.
        with self._joint_states_lock:
            measured = self.master.measurement
            if measured is None or measured.tick <= self._last_joint_tick:
                return  # nothing measured since the last message (no TPDOs, or not yet)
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

    def _publish_drive_states(self) -> None:
        snapshot = self.master.snapshot()
        now = self.get_clock().now().to_msg()
        for drive, alive in zip(snapshot["drives"], snapshot["heartbeat_ok"]):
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
            message.playback_delay = float(self.master.player.stream_delay)
            self.drive_states_pub.publish(message)

    def _publish_diagnostics(self) -> None:
        snapshot = self.master.snapshot()
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        faults = snapshot["faults"]
        for drive, alive in zip(snapshot["drives"], snapshot["heartbeat_ok"]):
            status = DiagnosticStatus(name=f"can_bridge: drive {drive.node_id} ({drive.joint_name})",
                                      hardware_id=f"canopen node {drive.node_id}")
            own = [f for f in faults if f.startswith(f"drive {drive.node_id} ")]
            if own or drive.state.name in ("FAULT", "FAULT_REACTION_ACTIVE"):
                status.level, status.message = DiagnosticStatus.ERROR, "; ".join(own) or drive.state.name
            elif not snapshot["booted"]:
                status.level, status.message = DiagnosticStatus.ERROR, snapshot["boot_error"] or "not booted"
            elif drive.state.name != "OPERATION_ENABLED":
                status.level, status.message = DiagnosticStatus.OK, f"{drive.state.name} (not enabled)"
            else:
                status.level, status.message = DiagnosticStatus.OK, "OPERATION_ENABLED"
            status.values = [KeyValue(key=k, value=str(v)) for k, v in (
                ("state", drive.state.name), ("statusword", f"0x{drive.statusword:04X}"), ("nmt", drive.nmt_state),
                ("heartbeat_ok", alive), ("position_rad", f"{drive.position:.6f}"),
                ("torque_nm", f"{drive.torque:.3f}"), ("following_error_rad", f"{drive.following_error:.6f}"),
                ("last_emcy", drive.last_emcy_text or "none"), ("tpdos", drive.tpdo_count))]
            array.status.append(status)
        bus = DiagnosticStatus(name="can_bridge: bus", hardware_id=f"{self.master.config.interface}:{self.master.config.channel}")
        if faults:
            bus.level, bus.message = DiagnosticStatus.ERROR, "quick stop: " + "; ".join(faults)
        elif not snapshot["booted"]:
            bus.level, bus.message = DiagnosticStatus.ERROR, f"boot failed: {snapshot['boot_error']}"
        elif snapshot["mode"] == Mode.QUICK_STOP:
            bus.level, bus.message = DiagnosticStatus.WARN, "halted (quick stop): call enable"
        elif not snapshot["enabled"]:
            bus.level, bus.message = DiagnosticStatus.OK, "drives disabled: call enable"
        else:
            bus.level, bus.message = DiagnosticStatus.OK, "streaming" + (" a trajectory" if snapshot["playing"] else ", holding")
        p99 = self.master.lateness_percentile(99)
        bus.values = [KeyValue(key=k, value=str(v)) for k, v in (
            ("sync_period_s", self.master.config.sync_period), ("ticks", snapshot["ticks"]),
            ("missed_periods", snapshot["missed"]), ("late_p99_ms", f"{p99 * 1e3:.3f}" if math.isfinite(p99) else "n/a"),
            ("unknown_frames", snapshot["unknown_frames"]), ("malformed_frames", snapshot["malformed_frames"]),
            ("send_failures", snapshot["send_failures"]), ("clamped_setpoints", snapshot["clamped"]),
            ("trajectories_accepted", snapshot["accepted"]), ("trajectories_rejected", snapshot["rejected"] + 0),
            ("trajectories_late", snapshot["late"]), ("last_trajectory", self.last_trajectory_result),
            ("last_event", snapshot["events"][-1][1] if snapshot["events"] else ""))]
        array.status.append(bus)
        self.diagnostics_pub.publish(array)

    def close(self) -> None:
        """Quick stop and disable the drives, close the bus (run_node calls this on shutdown)."""
        stats = self.master.stats
        stalls = list(stats.stalls)
        # printed, not logged: the rclpy context may already be gone at shutdown
        print(f"[can_bridge] SYNC summary: {stats.ticks} ticks, {stats.missed_periods} missed periods, "
              f"p99 lateness {self.master.lateness_percentile(99) * 1e3:.3f} ms, longest stall "
              f"{max(stalls, default=0.0) * 1e3:.1f} ms, playback delay {stats.playback_delay * 1e3:.0f} ms, "
              f"{stats.clamped_setpoints} clamped setpoints", flush=True)
        self.master.close()
        if self.sims is not None:
            self.sims.stop()


def main(args=None):
    return run_node(CanBridgeNode, args)


if __name__ == "__main__":
    import sys
    sys.exit(main())

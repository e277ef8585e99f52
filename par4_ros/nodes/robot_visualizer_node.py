"""Node `robot_visualizer`: the Par4 as RViz, Foxglove and robot_state_publisher see it.

Publishes (relative names):
- `robot_description` (std_msgs/String, reliable, transient local, as robot_state_publisher does): the
  URDF of par4_ros.description, built from the geometry parameters (config/par4.yaml).
- `robot_joint_states` (sensor_msgs/JointState): every `joint_states` message completed with the passive
  joint angles from the FK, all URDF joint names, the measurement's stamp: what a robot_state_publisher
  remapped to it (`joint_states:=robot_joint_states`) turns into tf.
- `robot_markers` (visualization_msgs/MarkerArray): the mechanism and the tool trail at `marker_rate`
  (of measured time), frame base_frame, the measurement's stamp.
- `scene_markers` (visualization_msgs/MarkerArray, transient local): the planned path (FK of each
  `joint_trajectory`), the configured cycle's clearance height and, with `workspace_layer`, the
  workspace coloured by its internal-singularity margin. Each message holds every scene layer.

The robot model's parameters are read-only, as on every node (common.MODEL_PREFIXES); the
display parameters (config/visualizer.yaml) and the cycle shown (cycle.*, as in trajectory.yaml) can
be set at run time. `robot_visualizer --urdf-out FILE` (or `-` for stdout) writes the URDF of the
parameters given (`--ros-args ...`) and exits.
"""
from __future__ import annotations

import array
import math
import sys
from typing import Any

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from ..codes import Code
from ..config import ConfigError, load_parameters
from ..description import Par4Description
from ..kinematics import Par4Kinematics
from ..marker_cdr import encode_marker_array
from ..markers import (CLEARANCE, PLANNED_PATH, WORKSPACE, MarkerGeometry, MarkerSpec, TrailBuffer,
                       workspace_layer)
from ..model import Par4Model
from ..passive_joints import PassiveJoints
from .common import (MODEL_PREFIXES, StartupError, declare_config_parameters, joints_from_state,
                     nested_parameters, run_node)

NODE_NAME = "robot_visualizer"
CYCLE_KEYS = ("center", "length", "direction", "clearance_height")
RANGES = {
    "marker_rate": (0.1, 1000.0),
    "trail_duration": (0.0, 600.0),
    "max_path_points": (2, 1_000_000),
    "workspace_resolution": (3, 81),
    "cycle.length": (0.0, 10.0),
    "cycle.direction": (-2 * math.pi, 2 * math.pi),
    "cycle.clearance_height": (0.0, 1.0),
}
DESCRIPTIONS = {
    "marker_rate": "Hz of measured time between robot_markers messages",
    "trail_duration": "s of the measured tool point's trail (0: no trail)",
    "max_path_points": "points of the planned path marker at most (longer plans are subsampled)",
    "clearance_layer": "draw the configured cycle's clearance height in scene_markers",
    "workspace_layer": "draw the workspace in scene_markers, coloured by the internal-singularity margin",
    "workspace_resolution": "grid points per axis (x, y, z) of the workspace layer",
    "cycle.center": "m, the drawn cycle's midpoint between the end points (as trajectory's cycle.center)",
    "cycle.length": "m, the drawn cycle's distance between the end points",
    "cycle.direction": "rad from x, the drawn cycle's direction in the xy plane",
    "cycle.clearance_height": "m above the end points: the drawn clearance height",
}
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATE_DEPTH = 100  # joint_states kept in and out (0.5 s at 200 Hz)


def _visualizer_defaults() -> dict[str, Any]:
    params = dict(load_parameters(name="visualizer.yaml"))
    cycle = load_parameters(name="trajectory.yaml").get("cycle", {})
    params["cycle"] = {key: cycle[key] for key in CYCLE_KEYS if key in cycle}
    return params


class RobotVisualizer(Node):
    """outputs=False builds the model and the URDF from the parameters only (no topics: --urdf-out)."""

    def __init__(self, outputs: bool = True, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        file_params = load_parameters()
        # The robot model, read-only as on every node (common.MODEL_PREFIXES).
        model_params = {key: file_params[key] for key in ("joint_names", "base_frame", "tool_frame",
                                                          "geometry", "limits", "dynamics") if key in file_params}
        declare_config_parameters(self, model_params)
        self._defaults = _visualizer_defaults()
        declare_config_parameters(self, self._defaults, ranges=RANGES, descriptions=DESCRIPTIONS)
        try:
            self.model = Par4Model.from_parameters(nested_parameters(self, MODEL_PREFIXES))
            settings = self._settings({})
        except (ConfigError, ValueError) as error:
            raise StartupError(f"invalid parameters: {error}") from error
        self.kin = Par4Kinematics(self.model)
        self.kin._fit()  # build the FK start fit now, not on the first message
        torque_limits = nested_parameters(self, ("dynamics.",)).get("dynamics", {}).get("torque_limits")
        self.description = Par4Description(self.model, torque_limits=torque_limits)
        self.passive = PassiveJoints(self.kin)
        self.geometry = MarkerGeometry(self.model)
        self.urdf = self.description.urdf()
        self._joint_names = list(self.description.joint_names)
        self._settings_now = settings
        self._trail = TrailBuffer(2)
        self._resize_trail(settings)
        self._last_X = None
        self._last_marker_ns: int | None = None
        self._path: np.ndarray | None = None
        self._workspace: MarkerSpec | None = None
        self.received = 0
        self.skipped = 0
        if outputs:
            self._create_topics()

    def _create_topics(self) -> None:
        # Latched topics are also republished when a subscriber matches, so a volatile subscriber that
        # appears later (a recorder subscribed before this node existed, `ros2 topic echo`) gets them too.
        self._description_pub = self.create_publisher(
            String, "robot_description", LATCHED,
            event_callbacks=PublisherEventCallbacks(matched=self._on_description_matched))
        self._scene_pub = self.create_publisher(
            MarkerArray, "scene_markers", LATCHED,
            event_callbacks=PublisherEventCallbacks(matched=self._on_scene_matched))
        # Every joint_states is completed and republished: half a second of them (the bridge's 200 Hz) is kept
        # on both sides for a moment when this node's executor falls behind (sensor data's depth of 5 lost
        # some under load), as the trajectory node keeps them. Best effort in, so any publisher matches.
        self._joints_pub = self.create_publisher(JointState, "robot_joint_states", QoSProfile(depth=STATE_DEPTH))
        self._markers_pub = self.create_publisher(MarkerArray, "robot_markers", QoSProfile(depth=10))
        self.create_subscription(JointState, "joint_states", self._on_joint_states,
                                 QoSProfile(depth=STATE_DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT,
                                            durability=qos_profile_sensor_data.durability))
        self.create_subscription(JointTrajectory, "joint_trajectory", self._on_trajectory,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self._description_pub.publish(String(data=self.urdf))
        self._publish_scene()
        self.get_logger().info(f"{NODE_NAME} ready: robot_description ({len(self._joint_names)} joints), "
                               "joint_states -> robot_joint_states, robot_markers; joint_trajectory -> scene_markers")

    # ------------------------------------------------------------------------------ parameters
    def _settings(self, updates: dict[str, Any]) -> dict[str, Any]:
        """The display settings with `updates` applied, validated as a whole (ConfigError if not)."""
        flat_names = _flat_names(self._defaults)
        values = {name: self.get_parameter(name).value for name in flat_names}
        values.update({name: value for name, value in updates.items() if name in values})
        center = values["cycle.center"]
        if center is None or len(center) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                                         for v in center):
            raise ConfigError(f"cycle.center: expected 3 finite numbers (m), got {center}")
        for name in ("marker_rate", "trail_duration", "cycle.length", "cycle.direction", "cycle.clearance_height"):
            if not math.isfinite(float(values[name])):
                raise ConfigError(f"{name}: must be finite, got {values[name]}")
        return values

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        updates = {p.name: p.value for p in parameters}
        try:
            self._settings(updates)
        except (ConfigError, TypeError, ValueError) as error:
            return SetParametersResult(successful=False, reason=f"rejected: {error}")
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, parameters) -> None:
        settings = self._settings({})
        self._settings_now = settings
        self._resize_trail(settings)
        names = {p.name for p in parameters}
        if "workspace_layer" in names or "workspace_resolution" in names:
            self._workspace = None
        self._publish_scene()

    def _resize_trail(self, settings: dict[str, Any]) -> None:
        points = int(math.ceil(float(settings["trail_duration"]) * float(settings["marker_rate"]))) + 1
        self._trail = TrailBuffer(max(points, 2))
        self._trail_enabled = float(settings["trail_duration"]) > 0

    # ------------------------------------------------------------------------------ latched topics
    def _on_description_matched(self, info) -> None:
        if info.current_count_change > 0:
            self._description_pub.publish(String(data=self.urdf))

    def _on_scene_matched(self, info) -> None:
        if info.current_count_change > 0:
            self._publish_scene()

    def _publish_scene(self) -> None:
        settings = self._settings_now
        specs = []
        if self._path is not None and len(self._path) >= 2:
            specs.append(self.geometry.path(self._path))
        else:
            specs.append(MarkerGeometry.delete(PLANNED_PATH))
        if settings["clearance_layer"]:
            specs.append(self.geometry.clearance(settings["cycle.center"], float(settings["cycle.length"]),
                                                 float(settings["cycle.direction"]),
                                                 float(settings["cycle.clearance_height"])))
        else:
            specs.append(MarkerGeometry.delete(CLEARANCE))
        if settings["workspace_layer"]:
            if self._workspace is None:
                self._workspace = workspace_layer(self.kin, self.geometry,
                                                  resolution=int(settings["workspace_resolution"]))
                self.get_logger().info(f"workspace layer: {len(self._workspace.points)} reachable grid points")
            specs.append(self._workspace)
        else:
            specs.append(MarkerGeometry.delete(WORKSPACE))
        self._scene_pub.publish(encode_marker_array(specs, self.model.base_frame))

    # ------------------------------------------------------------------------------ messages
    def _on_joint_states(self, msg: JointState) -> None:
        self.received += 1
        q, reason = joints_from_state(msg.name, msg.position, self.model.joint_names)
        if q is None:
            self.skipped += 1
            self.get_logger().warn(f"joint_states skipped: {reason}", throttle_duration_sec=5.0)
            return
        fk = self.kin.forward(np.array(q), X_guess=self._last_X)
        if int(fk.code) not in (Code.SUCCESS, Code.SINGULAR, Code.JOINT_LIMITS) or not np.isfinite(fk.X).all():
            self.skipped += 1
            self._last_X = None
            self.get_logger().warn(f"joint_states skipped: no pose for q = {np.round(q, 4).tolist()} "
                                   f"({Code(int(fk.code)).name})", throttle_duration_sec=5.0)
            return
        self._last_X = fk.X
        out = JointState(name=self._joint_names)
        out.header.stamp = msg.header.stamp
        out.header.frame_id = msg.header.frame_id
        out.position = array.array("d", self.passive.positions_one(q, fk.X.tolist()))
        self._joints_pub.publish(out)

        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        period_ns = int(1e9 / float(self._settings_now["marker_rate"]))
        last = self._last_marker_ns
        if last is not None and 0 <= stamp_ns - last < period_ns:
            return
        self._last_marker_ns = stamp_ns
        if last is not None and stamp_ns < last:  # time went back (a bag replayed, a sim restarted)
            self._trail.clear()
        specs = self.geometry.mechanism(self.passive.state(np.array(q), fk.X))
        if self._trail_enabled:
            self._trail.append(fk.X[:3])
            specs.append(self.geometry.trail(self._trail.points()))
        self._markers_pub.publish(encode_marker_array(specs, self.model.base_frame, stamp_ns))

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        q = []
        names, joint_names = list(msg.joint_names), self.model.joint_names
        for point in msg.points:
            values, reason = joints_from_state(names, point.positions, joint_names)
            if values is None:
                self.get_logger().warn(f"joint_trajectory skipped: {reason}", throttle_duration_sec=5.0)
                return
            q.append(values)
        if len(q) < 2:
            return
        q = np.array(q)
        limit = int(self._settings_now["max_path_points"])
        if len(q) > limit:
            q = q[np.unique(np.linspace(0, len(q) - 1, limit).round().astype(int))]
        fk = self.kin.forward(q)
        path = fk.X[np.isfinite(fk.X).all(axis=1), :3]
        if len(path) < 2:
            self.get_logger().warn("joint_trajectory: no pose for its points; planned path not drawn",
                                   throttle_duration_sec=5.0)
            return
        self._path = path
        self._publish_scene()


def _flat_names(params: dict[str, Any]) -> list[str]:
    from ..config import flatten

    return list(flatten(params))


def write_urdf(path: str, args: list[str] | None) -> int:
    """Build the node from the parameters given, write its URDF to path ('-': stdout), exit."""
    import rclpy

    rclpy.init(args=args)
    try:
        node = RobotVisualizer(outputs=False, start_parameter_services=False)
        try:
            if path == "-":
                sys.stdout.write(node.urdf)
                sys.stdout.flush()
            else:
                with open(path, "w", encoding="utf-8") as stream:
                    stream.write(node.urdf)
                print(f"{NODE_NAME}: wrote {path} ({len(node.urdf)} bytes, {len(node._joint_names)} joints)",
                      file=sys.stderr)
        finally:
            node.destroy_node()
    except StartupError as error:
        print(f"{NODE_NAME}: {error.message}", file=sys.stderr)
        return error.exit_code
    except OSError as error:
        print(f"{NODE_NAME}: cannot write {path}: {error}", file=sys.stderr)
        return 2
    finally:
        rclpy.try_shutdown()
    return 0


def main(args: list[str] | None = None) -> int:
    argv = list(sys.argv if args is None else args)
    if "--urdf-out" in argv[1:argv.index("--ros-args") if "--ros-args" in argv else len(argv)]:
        at = argv.index("--urdf-out")
        if at + 1 >= len(argv) or argv[at + 1] == "--ros-args":
            print(f"{NODE_NAME}: --urdf-out needs a file name (or - for stdout)", file=sys.stderr)
            return 2
        path = argv[at + 1]
        return write_urdf(path, argv[:at] + argv[at + 2:])
    # Services (parameters), subscriptions and QoS event handlers only, no timers: a DirectLoop serves it.
    return run_node(RobotVisualizer, argv, executor="direct")


if __name__ == "__main__":
    sys.exit(main())

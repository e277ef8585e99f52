"""Node `kinematics`: IK/FK services, pose analysis and the TCP pose of the measured joints.

Services (relative names): solve_ik, solve_fk (par4_msgs/SolveIK, SolveFK), solve_ik_batch,
solve_fk_batch (flat arrays), analyze_pose. Subscribes joint_states (sensor_msgs/JointState),
publishes tcp_pose (geometry_msgs/PoseStamped, frame par4_base, the JointState's stamp).
Parameters: geometry.*, limits.*, dynamics.* of config/par4.yaml (plus joint_names, base_frame,
tool_frame), read-only: the model is validated as a whole at start-up and is the same on every node
(common.MODEL_PREFIXES); pose_input.* (the tolerances of incoming quaternions, par4_ros.poses) can
change at run time.

The five services live on a companion node `<name>_services` (same namespace, no parameters of its own),
served by a DirectLoop in a thread of its own: a request waits on a set of services only, not behind the
parameter services and joint_states of the main node. The main node is served by a second DirectLoop:
neither pays an executor's per-message work (at 500 Hz joint_states that was a third of a core here).
"""
from __future__ import annotations

import array
import math
import sys
import threading
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState

from par4_msgs.srv import AnalyzePose, SolveFK, SolveFKBatch, SolveIK, SolveIKBatch

from ..codes import Code
from ..poses import frame_problem
from ..config import ConfigError, load_parameters
from ..dynamics import DynamicParameters
from ..kinematics import Par4Kinematics, describe
from ..model import Par4Model
from .common import (POSE_INPUT_DEFAULTS, SHARED_RANGES, StartupError, declare_config_parameters, error_code,
                     joints_from_state, nested_parameters, pose_rules, pose_to_x, run_node, update_pose_rules,
                     yaw_quaternion)

NODE_NAME = "kinematics"
MODEL_PREFIXES = ("geometry.", "limits.", "joint_names", "base_frame", "tool_frame")

# The model's ranges and descriptions are shared with the other nodes (common.SHARED_*); RANGES keeps
# the model's for the importers of this module.
# SolveIK/SolveFK bound their arrays (PoseStamped[<=10000]): a client's own message refuses more before
# anything is sent, where the node could only refuse after rclpy had turned it all into Python objects.
MESSAGE_POSES_BOUND = min(SolveIK.Request.SLOT_TYPES[0].maximum_size, SolveFK.Request.SLOT_TYPES[0].maximum_size)
RANGES = {
    **{name: limits for name, limits in SHARED_RANGES.items() if name.startswith(MODEL_PREFIXES)},
    "max_batch_poses": (1, 10_000_000),
    "max_message_poses": (1, MESSAGE_POSES_BOUND),
    "tcp_pose_warn_period": (0.0, 3600.0),
}
DESCRIPTIONS = {
    "max_batch_poses": "largest batch solve_ik_batch/solve_fk_batch accept (poses or joint sets)",
    "max_message_poses": "largest PoseStamped[]/JointState[] solve_ik/solve_fk accept, at most the interface's "
                         f"bound ({MESSAGE_POSES_BOUND}: a client's message refuses more before sending)",
    "tcp_pose_warn_period": "s between repeated warnings about bad joint_states",
}


# Requests wait in the service's DDS reader while one is served; rclpy's default keeps the last 10 and
# drops older ones silently: 8 clients with a few calls in flight each lost calls. 256 requests queue
# (answered in arrival order); beyond that a flood loses its own oldest calls, bounded in memory.
SERVICE_QOS = QoSProfile(depth=256, reliability=ReliabilityPolicy.RELIABLE)

# AnalyzePose's tool motion: (|linear| per axis, |angular.z|); far beyond any Par4 (3.8 m/s, 13 G), and
# small enough that no product of the analysis overflows.
TOOL_VELOCITY_RANGE = (100.0, 1e4)          # m/s, rad/s
TOOL_ACCELERATION_RANGE = (1e5, 1e7)        # m/s^2, rad/s^2


def _doubles(values: np.ndarray) -> array.array:
    """A float64[] field value: array.array skips rclpy's per-element checks (ms for thousands)."""
    return array.array("d", np.ascontiguousarray(values, dtype=np.float64).tobytes())


def _int32s(values: np.ndarray) -> array.array:
    return array.array("i", np.ascontiguousarray(values, dtype=np.int32).tobytes())


class KinematicsNode(Node):
    def __init__(self, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        file_params = load_parameters()
        # The model (read-only, common.MODEL_PREFIXES), its dynamics (analyze_pose's torques) and the
        # pose rules, as every node that takes poses declares them.
        model_params = {key: file_params[key] for key in ("joint_names", "base_frame", "tool_frame",
                                                          "geometry", "limits", "dynamics", "pose_input")
                        if key in file_params}
        model_params["pose_input"] = {**POSE_INPUT_DEFAULTS, **model_params.get("pose_input", {})}
        model_params["max_batch_poses"] = 1_000_000
        model_params["max_message_poses"] = 10_000
        model_params["tcp_pose_warn_period"] = 5.0
        declare_config_parameters(self, model_params, ranges=RANGES, descriptions=DESCRIPTIONS)
        self._lock = threading.Lock()
        self._dynamics = None
        self._dynamics_error = ""
        self._last_pose = None
        # The parameters may come from a params file or the command line: validate them as a whole.
        try:
            self._dynamics_params = nested_parameters(self, ("dynamics.",))
            DynamicParameters.from_parameters(self._dynamics_params)  # refused now, not at the first request
            self._rules = pose_rules(self)
            self._install(Par4Model.from_parameters(nested_parameters(self, MODEL_PREFIXES)))
        except (ConfigError, ValueError) as error:
            raise StartupError(f"invalid parameters: {error}") from error
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.service_node = self._create_service_node()
        self.service_nodes = (self.service_node,)  # run_node serves each with a DirectLoop of its own
        for srv_type, name, callback in ((SolveIK, "solve_ik", self._solve_ik),
                                         (SolveFK, "solve_fk", self._solve_fk),
                                         (SolveIKBatch, "solve_ik_batch", self._solve_ik_batch),
                                         (SolveFKBatch, "solve_fk_batch", self._solve_fk_batch),
                                         (AnalyzePose, "analyze_pose", self._analyze_pose)):
            self.service_node.create_service(srv_type, name, callback, qos_profile=SERVICE_QOS)
        self._tcp_pub = self.create_publisher(PoseStamped, "tcp_pose", QoSProfile(depth=10))
        self.create_subscription(JointState, "joint_states", self._on_joint_states, qos_profile_sensor_data,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info("kinematics ready (solve_ik, solve_fk, solve_ik_batch, solve_fk_batch, "
                               "analyze_pose; joint_states -> tcp_pose)")

    def _create_service_node(self) -> Node:
        """The companion node of the services: named after this node (whatever remapping gave it) and in
        its namespace; local remaps pin both, since a process-wide `__node:=` would rename it too."""
        name, namespace = f"{self.get_name()}_services", self.get_namespace()
        return Node(name, namespace=namespace, context=self.context, start_parameter_services=False,
                    cli_args=["--ros-args", "-r", f"__node:={name}", "-r", f"__ns:={namespace}"])

    def destroy_node(self) -> None:
        self.service_node.destroy_node()
        super().destroy_node()

    # ------------------------------------------------------------------------------ parameters
    def _install(self, model: Par4Model) -> None:
        kin = Par4Kinematics(model)
        kin._fit()  # build the FK start fit now, not on the first request
        with self._lock:
            self.model, self.kin = model, kin
            self._dynamics, self._dynamics_error = None, ""
            self._last_pose = None

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """The model is read-only (rclpy refuses changes before this runs); the pose rules are checked."""
        self._rules, refused, _ = update_pose_rules(self._rules, {p.name: p.value for p in parameters})
        return SetParametersResult(successful=not refused, reason=refused)

    def _max_batch(self) -> int:
        return int(self.get_parameter("max_batch_poses").value)

    def _too_many(self, count: int, what: str, parameter: str = "max_message_poses"):
        """The one code that refuses a whole request over its size limit (checked before any work), or None."""
        limit = int(self.get_parameter(parameter).value)
        if count <= limit:
            return None
        return error_code(Code.INVALID_INPUT, f"{count} {what} exceed {parameter} ({limit}): request refused as a whole")

    # ------------------------------------------------------------------------------ pose parsing
    def _pose_to_x(self, pose_stamped: PoseStamped, model: Par4Model):
        """(x, y, z, phi) of a PoseStamped, or (None, code, message)."""
        problem = frame_problem(pose_stamped.header.frame_id, model.base_frame)
        if problem:
            return None, Code.FRAME, problem
        return pose_to_x(pose_stamped.pose.position, pose_stamped.pose.orientation, self._rules)

    def _joints_from_state(self, state: JointState, model: Par4Model):
        """q in chain order from a JointState (names empty or any order of the joint names)."""
        return joints_from_state(state.name, state.position, model.joint_names)

    @staticmethod
    def _ik_message(kin: Par4Kinematics, X, q, code: int, margin: float) -> str:
        if code == Code.SUCCESS:
            return ""
        if code == Code.OUT_OF_ROTATION_RANGE:
            return f"|yaw| = {abs(X[3]):.6g} rad beyond the plate range {kin.max_yaw:.6g} rad"
        if code == Code.JOINT_LIMITS:
            bad = [f"q_{i} = {v:.4g}" for i, v in enumerate(q) if not kin.q_min <= v <= kin.q_max]
            return f"joint limits [{kin.q_min:.4g}, {kin.q_max:.4g}] rad exceeded: {', '.join(bad)}"
        if code == Code.SINGULAR:
            return (f"singular: internal-singularity margin {margin:.4g} (threshold {kin.margin_threshold:.4g}) "
                    f"or J_x/J_q condition above {kin.condition_max:.4g}")
        return describe(code)

    # ------------------------------------------------------------------------------ services
    def _solve_ik(self, request, response):
        with self._lock:
            model, kin = self.model, self.kin
        poses = request.poses
        if len(poses) == 1:  # the common call: plain floats end to end, no numpy or batch set-up
            return self._solve_one_ik(poses[0], response, model, kin)
        refused = self._too_many(len(poses), "poses")
        if refused is not None:  # one code, no solutions: an answer as small as the refusal
            response.codes = [refused]
            return response
        poses = list(poses)
        rows, slots, codes = [], [], [None] * len(poses)
        for k, pose in enumerate(poses):
            X, code, message = self._pose_to_x(pose, model)
            if X is None:
                codes[k] = error_code(code, message)
            else:
                rows.append(X)
                slots.append(k)
        solutions = [JointState(name=list(model.joint_names)) for _ in poses]
        if rows:
            X = np.array(rows, dtype=float)
            if len(rows) == 1:  # the scalar path: a single pose costs microseconds, not a batch set-up
                one = kin.inverse(X[0])
                q_rows, code_rows, margin_rows = one.q[None], one.code[None], one.margin[None]
            else:
                ik = kin.inverse(X)
                q_rows, code_rows, margin_rows = ik.q, ik.code, ik.margin
            for row, k in enumerate(slots):
                code = int(code_rows[row])
                codes[k] = error_code(code, self._ik_message(kin, X[row], q_rows[row], code, float(margin_rows[row])))
                if code == Code.SUCCESS:
                    solutions[k].position = q_rows[row].tolist()
        for k, pose in enumerate(poses):
            solutions[k].header.stamp = pose.header.stamp
        response.solutions = solutions
        response.codes = codes
        return response

    def _solve_one_ik(self, pose: PoseStamped, response, model: Par4Model, kin: Par4Kinematics):
        solution = JointState(name=list(model.joint_names))
        solution.header.stamp = pose.header.stamp
        X, code, message = self._pose_to_x(pose, model)
        if X is not None:
            q, code, margin = kin.inverse_one(*X)
            message = self._ik_message(kin, X, q, code, margin)
            if code == Code.SUCCESS:
                solution.position = q
        response.solutions = [solution]
        response.codes = [error_code(code, message)]
        return response

    def _solve_fk(self, request, response):
        with self._lock:
            model, kin = self.model, self.kin
        refused = self._too_many(len(request.joint_states), "joint sets")
        if refused is not None:
            response.codes = [refused]
            return response
        states = list(request.joint_states)
        poses = [PoseStamped() for _ in states]
        codes = [None] * len(states)
        rows, slots = [], []
        for k, state in enumerate(states):
            q, message = self._joints_from_state(state, model)
            if q is None:
                codes[k] = error_code(Code.INVALID_INPUT, message)
            else:
                rows.append(q)
                slots.append(k)
        if rows:
            q = np.array(rows, dtype=float)
            fk = kin.forward(q) if len(rows) > 1 else kin.forward(q[0])
            X = np.atleast_2d(fk.X)
            fk_codes = np.atleast_1d(fk.code)
            for row, k in enumerate(slots):
                code = int(fk_codes[row])
                message = describe(code)
                if code == Code.JOINT_LIMITS:
                    message = self._ik_message(kin, X[row], q[row], code, math.nan)
                codes[k] = error_code(code, message)
                self._fill_pose(poses[k], X[row], states[k].header.stamp, model)
        for k, state in enumerate(states):
            if codes[k].val == Code.INVALID_INPUT:
                self._fill_pose(poses[k], [math.nan] * 4, state.header.stamp, model)
        response.poses = poses
        response.codes = codes
        return response

    @staticmethod
    def _fill_pose(pose: PoseStamped, X, stamp, model: Par4Model) -> None:
        pose.header.frame_id = model.base_frame
        pose.header.stamp = stamp
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in X[:3])
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = yaw_quaternion(float(X[3])) if math.isfinite(X[3]) else (math.nan,) * 4

    def _solve_ik_batch(self, request, response):
        q, codes, status = self._solve_batch(request.poses, "poses", "poses", lambda kin, x: kin.inverse(x), "q")
        response.joint_positions, response.codes, response.status = q, codes, status
        return response

    def _solve_fk_batch(self, request, response):
        X, codes, status = self._solve_batch(request.joint_positions, "joint_positions", "joint sets",
                                             lambda kin, q: kin.forward(q), "X")
        response.poses, response.codes, response.status = X, codes, status
        return response

    def _solve_batch(self, values, field: str, what: str, solve, output: str):
        """Flat 4-per-item array -> (flat solutions, NaN where not solved; codes; overall status)."""
        with self._lock:
            kin = self.kin
        size = len(values)  # checked before any copy or work
        if size % 4:
            return (array.array("d"), array.array("i"),
                    error_code(Code.INVALID_INPUT, f"{field} has length {size}, not a multiple of 4"))
        n = size // 4
        refused = self._too_many(n, what, "max_batch_poses")
        if refused is not None:
            return array.array("d"), array.array("i"), refused
        flat = np.asarray(values, dtype=float)
        result = solve(kin, flat.reshape(n, 4))
        solved = np.where((result.code == Code.SUCCESS)[:, None], getattr(result, output), np.nan)
        return _doubles(solved), _int32s(result.code), self._batch_status(result.code, what)

    @staticmethod
    def _batch_status(codes: np.ndarray, what: str):
        failed = np.flatnonzero(codes != Code.SUCCESS)
        if failed.size == 0:
            return error_code(Code.SUCCESS)
        first = int(failed[0])
        code = int(codes[first])
        return error_code(code, f"{failed.size} of {codes.size} {what} not solved "
                                f"(first: index {first}, {Code(code).name})")

    def _analyze_pose(self, request, response):
        with self._lock:
            model, kin = self.model, self.kin
        response.internal_singularity_threshold = kin.margin_threshold
        joints = list(request.joint_positions)
        if joints:
            if len(joints) != 4:
                response.code = error_code(Code.INVALID_INPUT, f"joint_positions: expected 4 values, got {len(joints)}")
                return response
            if not all(math.isfinite(v) for v in joints):
                response.code = error_code(Code.INVALID_INPUT, "joint_positions contain NaN or infinity")
                return response
            analysis = kin.analyze(q=np.array(joints))
        else:
            X, code, message = self._pose_to_x(request.pose, model)
            if X is None:
                response.code = error_code(code, message)
                return response
            analysis = kin.analyze(X=np.array(X))
        tv, ta = request.tool_velocity, request.tool_acceleration
        Xd = np.array([tv.linear.x, tv.linear.y, tv.linear.z, tv.angular.z])
        Xdd = np.array([ta.linear.x, ta.linear.y, ta.linear.z, ta.angular.z])
        twist_values = [tv.angular.x, tv.angular.y, ta.angular.x, ta.angular.y]
        if not (np.isfinite(Xd).all() and np.isfinite(Xdd).all() and all(math.isfinite(v) for v in twist_values)):
            response.code = error_code(Code.INVALID_INPUT, "tool_velocity/tool_acceleration contain NaN or infinity")
            return response
        if any(abs(v) > 0 for v in twist_values):
            response.code = error_code(Code.TILTED_ORIENTATION,
                                       "tool_velocity/tool_acceleration rotate about x or y; a Par4 only yaws")
            return response
        for name, values, (linear, angular) in (("tool_velocity", Xd, TOOL_VELOCITY_RANGE),
                                                ("tool_acceleration", Xdd, TOOL_ACCELERATION_RANGE)):
            if np.max(np.abs(values[:3])) > linear or abs(values[3]) > angular:
                response.code = error_code(Code.INVALID_INPUT, f"{name}: beyond any robot's range (|linear| <= "
                                           f"{linear:g}, |angular.z| <= {angular:g}), got {values.tolist()}")
                return response
        code, message = analysis.code, self._ik_message(kin, analysis.X, analysis.q, analysis.code, analysis.margin)
        if not (np.isfinite(analysis.X).all() and np.isfinite(analysis.q).all()):
            response.code = error_code(code, message)
            return response
        p = response.pose
        p.position.x, p.position.y, p.position.z = (float(v) for v in analysis.X[:3])
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = yaw_quaternion(float(analysis.X[3]))
        response.joint_positions = analysis.q.tolist()
        response.jacobian_x = analysis.jacobian_x.ravel().tolist()
        response.jacobian_q = analysis.jacobian_q.tolist()
        response.jacobian = analysis.jacobian.ravel().tolist()
        response.condition_jx = analysis.condition_jx
        response.condition_jq = analysis.condition_jq
        response.condition_jacobian = analysis.condition_jacobian
        response.internal_singularity_margin = analysis.margin
        response.usable = analysis.usable
        if analysis.usable:
            response.joint_velocities = kin.joint_velocities(analysis.X, analysis.q, Xd).tolist()
            response.joint_accelerations = kin.joint_accelerations(analysis.X, analysis.q, Xd, Xdd).tolist()
        if request.compute_dynamics:
            code, message = self._fill_dynamics(response, analysis, Xd, Xdd, code, message)
        outputs = [response.joint_velocities, response.joint_accelerations, response.joint_torques,
                   response.contributions, response.jacobian, response.jacobian_x]
        if code == Code.SUCCESS and not all(math.isfinite(v) for values in outputs for v in values):
            code, message = Code.SINGULAR, "the analysis gave non-finite values at this pose and motion"
        response.code = error_code(code, message)
        return response

    def _fill_dynamics(self, response, analysis, Xd, Xdd, code, message):
        dynamics, error = self._get_dynamics()
        if dynamics is None:
            return Code.INVALID_INPUT, f"compute_dynamics requested but the dynamic model is unavailable: {error}"
        if not analysis.usable:
            return code, (message + "; " if message else "") + "no torques at a singular pose"
        try:
            breakdown = dynamics.torques(analysis.X[None], Xd[None], Xdd[None])
        except Exception as exc:  # the node must answer whatever the dynamics raises
            return Code.INVALID_INPUT, f"dynamic model failed: {exc}"
        total = np.asarray(breakdown.total)[0]
        if not np.isfinite(total).all():
            return (int(np.asarray(breakdown.code)[0]) if hasattr(breakdown, "code") else Code.SINGULAR,
                    "dynamic model gave no torques for this pose")
        response.joint_torques = total.tolist()
        names = list(breakdown.contributions)
        response.contribution_names = names
        response.contributions = [float(v) for name in names for v in np.asarray(breakdown.contributions[name])[0]]
        limits = np.asarray(dynamics.torque_limits, dtype=float)
        over = np.flatnonzero(np.abs(total) > limits)
        if over.size and code == Code.SUCCESS:
            worst = int(over[np.argmax(np.abs(total[over]) / limits[over])])
            return Code.TORQUE_LIMITS, (f"motor {worst} needs {total[worst]:.4g} N m, limit {limits[worst]:.4g} N m")
        return code, message

    def _get_dynamics(self):
        with self._lock:
            if self._dynamics is None and not self._dynamics_error:
                try:
                    from ..dynamics import Par4Dynamics

                    self._dynamics = Par4Dynamics(self.model, DynamicParameters.from_parameters(self._dynamics_params),
                                                  kinematics=self.kin)
                except Exception as exc:  # missing module or bad dynamics section: say so, keep serving
                    self._dynamics_error = f"{type(exc).__name__}: {exc}"
            return self._dynamics, self._dynamics_error

    # ------------------------------------------------------------------------------ tcp_pose
    def _on_joint_states(self, msg: JointState) -> None:
        with self._lock:
            model, kin, last = self.model, self.kin, self._last_pose
        period = float(self.get_parameter("tcp_pose_warn_period").value)
        q, message = self._joints_from_state(msg, model)
        if q is None:
            self.get_logger().warn(f"joint_states skipped: {message}", throttle_duration_sec=period)
            return
        fk = kin.forward(np.array(q), X_guess=last)
        if not np.isfinite(fk.X).all():
            self.get_logger().warn(f"joint_states skipped: no pose for q = {np.round(q, 4).tolist()} "
                                   f"({Code(int(fk.code)).name})", throttle_duration_sec=period)
            with self._lock:
                self._last_pose = None
            return
        with self._lock:
            if self.kin is kin:
                self._last_pose = fk.X
        pose = PoseStamped()
        self._fill_pose(pose, fk.X, msg.header.stamp, model)
        self._tcp_pub.publish(pose)


def main(args=None) -> int:
    # Both nodes served by DirectLoops: services, joint_states and parameter services only, no timers.
    return run_node(KinematicsNode, args, executor="direct")


if __name__ == "__main__":
    sys.exit(main())

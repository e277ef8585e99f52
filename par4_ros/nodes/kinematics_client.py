"""Blocking calls to a kinematics node from your own Python software, without an executor.

    from par4_ros.nodes.kinematics_client import KinematicsClient

    with KinematicsClient(namespace="/cell_1") as kinematics:    # after rclpy.init()
        kinematics.wait_for_services(timeout=5.0)
        q, code, message = kinematics.solve_ik_one(0.1, 0.05, -0.9, 0.3)
        Q, codes = kinematics.solve_ik_batch(poses)              # (N, 4) x, y, z, yaw -> (N, 4), (N,)

The client owns a small node of its own (no parameter services) and waits on its service clients
with a wait set of its own, as the node's DirectLoop does on the other side: no executor rebuilds a
wait set or runs a task per call. Do not add `client.node` to an executor: the executor would take the
responses. Calls from several threads are served one at a time.

Every answer of a service goes to every client of that service; each client drops the answers to the
others (rmw_fastrtps and Cyclone DDS, ros2/rclcpp#2397). So a client's response history also fills
with the others' answers, and a client whose thread is held up between sending and taking (a busy
process, the GIL) while more answers than its history depth go to others finds its own pushed out:
with rclpy's default depth 10 and 8 clients in one process, 1 to 3 calls in 800 were never answered
(the node had taken each request and sent its answer). This client keeps a deeper history
(RESPONSE_HISTORY_DEPTH) and counts what it takes (rmw takes one answer at a time, and gives nothing
back for another client's); once it has taken a history's worth of others' answers since it sent
without finding its own, its answer may have been pushed out, and only then it re-sends the request.
The services compute answers from the request alone (no state changes), so a re-sent request is
safe; whichever answer comes first is returned, a later one dropped. `resends` counts them.
"""
from __future__ import annotations

import itertools
import math
import os
import threading
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.context import Context
from rclpy.guard_condition import GuardCondition
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_services_default

from par4_msgs.srv import AnalyzePose, SolveFK, SolveFKBatch, SolveIK, SolveIKBatch

from ..kinematics import _as_batch as as_batch
from .common import yaw_quaternion
from .direct_loop import _WAIT_SET, direct_loop_available

_NAMES = itertools.count()

# Answers to other clients this client's history holds before its own is pushed out (rclpy's default
# is 10). Deeper means fewer re-sends, at the cost of memory while it is idle: up to this many
# answers of each service (36 kB for a 1000-pose batch).
RESPONSE_HISTORY_DEPTH = 32
_CLIENT_QOS = QoSProfile(history=qos_profile_services_default.history, depth=RESPONSE_HISTORY_DEPTH,
                         reliability=qos_profile_services_default.reliability,
                         durability=qos_profile_services_default.durability)


class ServiceTimeout(TimeoutError):
    """The service did not answer within the timeout (no server, or it is busy or gone)."""


class KinematicsClient:
    def __init__(self, namespace: str = "", context: Context | None = None, timeout: float = 1.0,
                 base_frame: str = "par4_base"):
        if not direct_loop_available():
            raise RuntimeError("this rclpy has no wait-set binding; call the services with a normal rclpy client")
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout}")
        self.timeout = timeout
        self.base_frame = base_frame
        self.node = Node(f"par4_kinematics_client_{os.getpid()}_{next(_NAMES)}", namespace=namespace or "/",
                         context=context, start_parameter_services=False)
        # by request type: call() finds the service of a request in one lookup
        self._clients = {srv_type.Request: self.node.create_client(srv_type, name, qos_profile=_CLIENT_QOS)
                         for srv_type, name in (
            (SolveIK, "solve_ik"), (SolveFK, "solve_fk"), (SolveIKBatch, "solve_ik_batch"),
            (SolveFKBatch, "solve_fk_batch"), (AnalyzePose, "analyze_pose"))}
        self._wake = GuardCondition(None, None, context=self.node.context)
        self._wait_set = _WAIT_SET(0, 1, 0, 1, 0, 0, self.node.context.handle)
        self._lock = threading.Lock()
        self._closed = False
        self.resends = 0  # requests sent again because their answer may have been pushed out

    # ------------------------------------------------------------------------------ life cycle
    def wait_for_services(self, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        return all(client.wait_for_service(timeout_sec=max(0.0, deadline - time.monotonic()))
                   for client in self._clients.values())

    def close(self) -> None:
        """Ends a call in progress (it raises) and releases the node."""
        if self._closed:
            return
        self._closed = True
        self._wake.trigger()
        with self._lock:
            self.node.destroy_node()
            self._wake.destroy()

    def __enter__(self) -> "KinematicsClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------ calls
    def call(self, request, timeout: float | None = None):
        """Send one request of any of the five services and wait for its response."""
        client = self._clients.get(type(request))
        if client is None:
            raise TypeError(f"not a request of the kinematics services: {type(request).__name__}")
        check_bounds(request)
        timeout = self.timeout if timeout is None else timeout
        with self._lock:
            if self._closed:
                raise RuntimeError("client closed")
            with client.handle, self._wake.handle:
                return self._send_and_wait(client, request, timeout)

    def _send_and_wait(self, client, request, timeout: float):
        response_type = client.srv_type.Response
        context = self.node.context
        for _ in range(RESPONSE_HISTORY_DEPTH):  # the history holds no more: empty after as many takes
            client.handle.take_response(response_type)  # (1 us each; none is this call's answer)
        sequences = {client.handle.send_request(request)}
        others_since_sent = 0
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ServiceTimeout(f"{client.srv_name}: no answer within {timeout:g} s")
            if self._wait(client, remaining):
                # One answer taken: this call's, or another's (rmw drops those and gives nothing back)
                header, response = client.handle.take_response(response_type)
                if header is not None and header.request_id.sequence_number in sequences:
                    return response
                others_since_sent += 1
                if others_since_sent >= RESPONSE_HISTORY_DEPTH:
                    # A history's worth of answers came in after ours could have: ours may have been pushed out.
                    sequences.add(client.handle.send_request(request))
                    others_since_sent = 0
                    self.resends += 1
            if self._closed or not context.ok():
                raise RuntimeError("client closed while waiting")

    def _wait(self, client, timeout: float) -> bool:
        """Wait up to timeout s; True if an answer (this call's or another client's) is there to take."""
        self._wait_set.clear_entities()
        self._wait_set.add_client(client.handle)
        self._wait_set.add_guard_condition(self._wake.handle)
        self._wait_set.wait(int(timeout * 1e9))
        return bool(self._wait_set.get_ready_entities("client"))

    def solve_ik(self, poses: list[PoseStamped], timeout: float | None = None) -> SolveIK.Response:
        return self.call(SolveIK.Request(poses=list(poses)), timeout)

    def solve_ik_one(self, x: float, y: float, z: float, yaw: float,
                     timeout: float | None = None) -> tuple[np.ndarray, int, str]:
        """q (4,) rad (NaN unless the code is SUCCESS), the ErrorCode value and its message."""
        pose = PoseStamped()
        pose.header.frame_id = self.base_frame
        p, o = pose.pose.position, pose.pose.orientation
        p.x, p.y, p.z = float(x), float(y), float(z)
        o.x, o.y, o.z, o.w = yaw_quaternion(float(yaw))
        response = self.solve_ik([pose], timeout)
        code = response.codes[0]
        q = np.array(response.solutions[0].position, dtype=float)
        return (q if q.size == 4 else np.full(4, np.nan)), int(code.val), code.message

    def solve_ik_batch(self, X, timeout: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) x, y, z, yaw -> q (N, 4) (NaN where not solved) and the codes (N,).
        Raises ValueError with the node's message if it rejected the whole request."""
        flat = _rows_of_four(X, "X")
        response = self.call(SolveIKBatch.Request(poses=flat.tolist()), timeout)
        return self._batch_result(response.joint_positions, response.codes, response.status, flat.size)

    def solve_fk_batch(self, Q, timeout: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) joint sets -> poses (N, 4) x, y, z, yaw (NaN where not solved) and the codes (N,)."""
        flat = _rows_of_four(Q, "Q")
        response = self.call(SolveFKBatch.Request(joint_positions=flat.tolist()), timeout)
        return self._batch_result(response.poses, response.codes, response.status, flat.size)

    @staticmethod
    def _batch_result(values, codes, status, size: int):
        codes = np.asarray(codes, dtype=np.int32)
        if codes.size * 4 != size:  # the node refused the request as a whole (length, batch size)
            raise ValueError(status.message or "request rejected")
        return np.asarray(values, dtype=float).reshape(-1, 4), codes


def check_bounds(request) -> None:
    """ValueError naming the field and the bound where a request holds more than its interface allows
    (SolveIK's PoseStamped[<=10000]): rclpy's own refusal, at serialisation, says only "Failed to
    serialize ROS message"."""
    for name, slot in zip(request.get_fields_and_field_types(), request.SLOT_TYPES):
        bound = getattr(slot, "maximum_size", None)
        if isinstance(bound, int) and len(getattr(request, name)) > bound:
            raise ValueError(f"{type(request).__name__}.{name}: {len(getattr(request, name))} elements exceed "
                             f"the interface's bound of {bound} (the *_batch services take up to 1e6 poses)")


def _rows_of_four(values, name: str) -> np.ndarray:
    """(N, 4) or (4,) as a flat float64 array; any other shape is refused here (flattened, an (N, 3)
    array could pass for poses of four)."""
    rows, _ = as_batch(values, name)
    return np.ascontiguousarray(rows).reshape(-1)

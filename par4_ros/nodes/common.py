"""What every par4_ros node shares: config-declared parameters, error codes, a clean main loop."""
from __future__ import annotations

import math
import os
import sys
import threading
from typing import Any, Callable, Iterable, Mapping

# The simulated robot's default: discovery stays on this host unless the user widened it.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import rclpy  # noqa: E402
from rcl_interfaces.msg import (  # noqa: E402
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
)
from rclpy.executors import (  # noqa: E402
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.node import Node  # noqa: E402

from par4_msgs.msg import ErrorCode  # noqa: E402

from ..codes import Code  # noqa: E402
from ..config import flatten, unflatten  # noqa: E402
from .direct_loop import DirectLoop  # noqa: E402


def declare_config_parameters(node: Node, params: Mapping[str, Any],
                              ranges: Mapping[str, tuple[float, float]] | None = None,
                              descriptions: Mapping[str, str] | None = None,
                              read_only: Iterable[str] = ()) -> None:
    """Declare every flattened key of a nested config mapping, default = the config value.

    ranges[name] = (lo, hi) becomes a FloatingPointRange (or IntegerRange for int defaults), which
    rclpy enforces on every later set; descriptions[name] documents the parameter for `ros2 param describe`.
    """
    ranges = ranges or {}
    descriptions = descriptions or {}
    read_only = set(read_only)
    for name, value in flatten(params).items():
        if (isinstance(value, list) and any(isinstance(v, float) for v in value)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            value = [float(v) for v in value]  # [0, 0.07, 0] is a double array; [1, 2, 3, 4] stays integer
        descriptor = ParameterDescriptor(name=name, description=descriptions.get(name, ""),
                                         read_only=name in read_only)
        if name in ranges:
            lo, hi = ranges[name]
            if isinstance(value, int) and not isinstance(value, bool):
                descriptor.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                                      step=0.0)]
        node.declare_parameter(name, value, descriptor)


def nested_parameters(node: Node, prefixes: Iterable[str] = ()) -> dict[str, Any]:
    """Current values of the node's parameters under the given prefixes, as a nested mapping."""
    prefixes = tuple(prefixes)
    flat = {}
    for name, parameter in node._parameters.items():  # noqa: SLF001 (no public list-all getter in rclpy)
        if name == "use_sim_time" or (prefixes and not name.startswith(prefixes)):
            continue
        value = parameter.value
        flat[name] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
    return unflatten(flat)


# A quaternion counts as unit, and as a pure yaw, within these tolerances.
UNIT_TOLERANCE = 1e-6
TILT_TOLERANCE = 1e-6


def pose_to_x(position, orientation) -> tuple[tuple[float, float, float, float] | None, Code, str]:
    """(x, y, z, yaw) of a position and quaternion, or (None, code, message) for NaN/inf, a non-unit
    quaternion, or one that tilts the tool (a Par4 only yaws about z)."""
    x, y, z = position.x, position.y, position.z
    qx, qy, qz, qw = orientation.x, orientation.y, orientation.z, orientation.w
    # Written out, not as generators: a single IK request spends a good part of its time here.
    if not math.isfinite(x + y + z + qx + qy + qz + qw):  # NaN or inf in any term (or an overflowing sum)
        if not all(math.isfinite(v) for v in (x, y, z, qx, qy, qz, qw)):
            return None, Code.INVALID_INPUT, "pose contains NaN or infinity"
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        return None, Code.INVALID_INPUT, f"orientation quaternion is not unit (norm {norm:.9g})"
    if math.hypot(qx, qy) > TILT_TOLERANCE:
        return None, Code.TILTED_ORIENTATION, ("orientation tilts the tool (quaternion x, y = "
                                               f"{qx:.3g}, {qy:.3g}); a Par4 only yaws about z")
    return (x, y, z, 2.0 * math.atan2(qz, qw)), Code.SUCCESS, ""


def yaw_quaternion(phi: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by phi about z."""
    return 0.0, 0.0, math.sin(phi / 2), math.cos(phi / 2)


def error_code(code: int, message: str = "") -> ErrorCode:
    """A par4_msgs/ErrorCode from a core Code (or its int value)."""
    return ErrorCode(val=int(code), message=message)


def success(message: str = "") -> ErrorCode:
    return error_code(Code.SUCCESS, message)


def make_executor(kind: str = "multi", num_threads: int = 4):
    """'multi' (callbacks in parallel), 'single', or 'direct' (None: run_node serves the node with a
    DirectLoop instead of an executor).

    rclpy 7.1's experimental EventsExecutor was tried and hung in a service round trip, so it is not offered.
    """
    if kind == "direct":
        return None
    if kind == "single":
        return SingleThreadedExecutor()
    return MultiThreadedExecutor(num_threads=num_threads)


def run_node(node_factory: Callable[[], Node], args: list[str] | None = None, executor: str = "multi",
             num_threads: int = 4) -> int:
    """rclpy.init, build the node, spin it; SIGINT and SIGTERM end it cleanly with exit code 0.

    rclpy.init installs handlers for both signals (SignalHandlerOptions.ALL): they shut the context
    down, which ends spin(), and the node's close() then releases its resources. Nodes listed in the
    node's `service_nodes` are each served by a DirectLoop in a thread of its own. executor="direct"
    serves the node itself with a DirectLoop too (for nodes with services, subscriptions and QoS
    event handlers only), and this thread just waits for the shutdown.
    """
    rclpy.init(args=sys.argv if args is None else args)
    node = None
    executor = make_executor(executor, num_threads)
    loops: list[DirectLoop] = []
    try:
        node = node_factory()
        for extra in getattr(node, "service_nodes", ()):
            loops.append(DirectLoop(extra).start())  # one by one: each started one is stopped below
        if executor is None:
            loops.append(DirectLoop(node).start())
            _wait_for_shutdown(node.context)
        else:
            executor.add_node(node)
            _spin_until_shutdown(executor, reraise=True)
    except KeyboardInterrupt:  # during the node's construction
        pass
    except Exception:
        if rclpy.ok():
            raise
        # SIGINT/SIGTERM shut the context down while the node was starting (rclpy then refuses new
        # entities): a stop, not a crash
    finally:
        close = getattr(node, "close", None)
        if callable(close):
            close()  # nodes that own resources (bus, bag) release them before the context goes
        for loop in loops:
            loop.stop()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _wait_for_shutdown(context) -> None:
    """Block until the context shuts down (rclpy's SIGINT/SIGTERM handlers do that)."""
    stopped = threading.Event()
    context.on_shutdown(stopped.set)
    try:
        while not stopped.wait(0.5) and context.ok():
            pass
    except KeyboardInterrupt:
        pass


def _spin_until_shutdown(executor, reraise: bool = False) -> None:
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # A signal can shut the context down while the executor takes a message; that is a stop, not a crash.
        if rclpy.ok() and reraise:
            raise
